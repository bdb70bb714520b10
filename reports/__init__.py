"""hhcal reports."""
