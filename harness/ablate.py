"""Old module path of `hhcal ablate`: the sweeps live in harness.sweep (harness/sweep/__init__.py
documents the sweep file). Kept until harness/cli.py names harness.sweep.cli."""
from harness.sweep.cli import add_arguments, run  # noqa: F401
