"""hhcal calib."""
