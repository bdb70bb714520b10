"""hhcal reports: a calibrated lens against its known truth (SPEC 7) and the bench report.

    align.py    frame alignment of two lenses (rotation / rigid)
    stats.py    ray errors, residual statistics, binning, parameter errors, held-out poses, curves
    write.py    the CSV / JSON tables and figures of one comparison
    compare.py  one result against its truth (Comparison, compare) and `hhcal compare`
    report.py   the synthetic-bench report (summary.json, Table 1, report.md)
    plots.py    the figures
"""
from common.errors import HhcalError


class CompareError(HhcalError):
    """Inputs that cannot be compared (different sensors, nothing in common, bad tables)."""
