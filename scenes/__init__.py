"""hhcal scenes."""
