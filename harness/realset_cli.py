"""hhcal report: the real-set report (issue 18); the code is harness.crossval_cli's."""
from harness.crossval_cli import add_report_arguments as add_arguments  # noqa: F401
from harness.crossval_cli import run_report as run  # noqa: F401
