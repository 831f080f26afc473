"""Diagnostics and benchmarks, run from the repository root as `python -m tools.NAME`.  They import
the pipeline modules, never each other, and nothing in the pipeline imports them."""
