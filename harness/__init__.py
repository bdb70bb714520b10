"""hhcal harness."""
