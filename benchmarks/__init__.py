"""Benchmarks: they measure speed and accuracy and print tables (ratios against a baseline run in
the same process); tests assert. Run as `python -m benchmarks.<name>` or through `make bench-*`."""
