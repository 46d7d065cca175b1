"""Benchmarks, demos and (later) the paper's experiments. Run from the repository root:
``python -m experiments.<name>``."""
