"""The benchmark and experiment suite of oodd-logs (not installed with the package).

Run its scripts as modules from the repository root, e.g. ``python -m benchmarks.speed.scan_speed``;
``benchmarks/README.md`` lists them.
"""
