# hhcal: every target creates or reuses the project's own virtual environment (.venv).
SHELL := /bin/bash
PY := .venv/bin/python
STAMP := .venv/.hhcal-installed

.PHONY: setup test synth-bench nikkor-bench bench-models bench-render bench-detect bench-calib ablation ablation-ci clean

setup: $(STAMP)

# System package: Dr.Jit's LLVM backend needs libLLVM >= 17 (SPEC 10: 15/16 abort on min/max).
# Installed only when missing; needs root (CI and these machines run as root).
$(STAMP): pyproject.toml
	@bash .ci/system-deps.sh
	@test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	@touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q tests

synth-bench: $(STAMP)
	.venv/bin/hhcal bench

# issue 15: the traced Fisheye-Nikkor 6 mm as the truth (scenes/nikkor6.toml; needs ../shared):
# ocam orders 4-8, kb, AME, axial on the symmetric lens and 5 tolerance draws, rendered, then on
# exact projections with 0.3 px Gaussian noise (about 12 minutes on 2 cores: 10 rendered, 2.5 noise)
nikkor-bench: $(STAMP)
	$(PY) -m benchmarks.bench_nikkor --out reports/out/nikkor6
	$(PY) -m benchmarks.bench_nikkor --out reports/out/nikkor6-noise --corners truth --noise-px 0.3

bench-models: $(STAMP)
	$(PY) -m benchmarks.bench_models

bench-render: $(STAMP)
	$(PY) -m benchmarks.bench_render

bench-detect: $(STAMP)
	$(PY) -m benchmarks.bench_detect

bench-calib: $(STAMP)
	$(PY) -m benchmarks.bench_calib

ablation: $(STAMP)
	.venv/bin/hhcal ablate --sweep scenes/ablation_default.toml --out reports/out/ablation

ablation-ci: $(STAMP)
	.venv/bin/hhcal ablate --sweep scenes/ablation_ci.toml --out reports/out/ablation_ci

clean:
	rm -rf .venv reports/out .cache
