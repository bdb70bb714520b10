# hhcal: every target creates or reuses the project's own virtual environment (.venv).
SHELL := /bin/bash
PY := .venv/bin/python
STAMP := .venv/.hhcal-installed

.PHONY: setup test synth-bench nikkor-bench aperture-study bench-models bench-render bench-detect bench-charuco bench-xgrid bench-calib bench-study bench-aperture bench-colour ablation ablation-ci clean

setup: $(STAMP)

# System package: Dr.Jit's LLVM backend needs libLLVM >= 17 (SPEC 10: 15/16 abort on min/max).
# Installed only when missing; needs root (CI and these machines run as root).
$(STAMP): pyproject.toml
	@bash .ci/system-deps.sh
	@test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q --no-compile -e '.[test]'
	@touch $(STAMP)

# on both cores (pytest-xdist, issue 19): tests sharing a module fixture run in one worker (tests/conftest.py).
# Bytecode caching on for the run: with PYTHONDONTWRITEBYTECODE set (as on these machines) and the
# --no-compile install, every process (xdist, pool and Dask workers, subprocesses) compiled numpy,
# scipy, pandas and dask from source again; the first process now writes the .pyc files the others read.
test: $(STAMP)
	env -u PYTHONDONTWRITEBYTECODE $(PY) -m pytest -q -n 2 --dist loadgroup --no-loadscope-reorder tests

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

# issue 16: timings beside findChessboardCornersSB, then the random robustness sweep (random lenses and
# scenes nothing was tuned on; chessboards, then ChArUco boards)
bench-detect: $(STAMP)
	$(PY) -m benchmarks.bench_detect
	$(PY) -m benchmarks.bench_detect_random --seeds 0 1 2 3 4 5 6 7 8 9 10 11 --boards 8 --spp 16
	$(PY) -m benchmarks.bench_detect_random --kind charuco --seeds 0 1 2 3 4 5 --boards 4 --spp 16

bench-charuco: $(STAMP)
	$(PY) -m benchmarks.bench_charuco

# the X-junction finder on 20 random numpy-rendered cases, with and without it in FINDERS
bench-xgrid: $(STAMP)
	$(PY) -m benchmarks.xgrid_random --seeds 0-19 --xgrid --without-xgrid

bench-calib: $(STAMP)
	$(PY) -m benchmarks.bench_calib

# issue 19: the studies' stage seconds (render cached) beside findChessboardCornersSB alone
bench-study: $(STAMP)
	$(PY) -m benchmarks.bench_study --configs scenes/bench_default.toml scenes/pancam_60.toml

# issue 17: aperture against chief-ray sampling, seconds per image and corner noise against spp
bench-aperture: $(STAMP)
	$(PY) -m benchmarks.bench_aperture

# issue 17 part 4: the traced Nikkor's lateral colour (C, d, F) and seeded corners of an RGB render
bench-colour: $(STAMP)
	$(PY) -m benchmarks.bench_colour --rules --timing

# issue 17 part 3: the aperture-bias study on the traced Nikkor (scenes/nikkor_aperture.toml; needs
# ../shared); about 1 h on 2 cores (57 min at a load of 17-23)
aperture-study: $(STAMP)
	$(PY) -m benchmarks.bench_aperture_study --out reports/out/aperture --f-numbers 11 5.6 2.8 --blur-control 0.7 --refit-seeded

ablation: $(STAMP)
	.venv/bin/hhcal ablate --sweep scenes/ablation_default.toml --out reports/out/ablation

ablation-ci: $(STAMP)
	.venv/bin/hhcal ablate --sweep scenes/ablation_ci.toml --out reports/out/ablation_ci

clean:
	rm -rf .venv reports/out .cache
