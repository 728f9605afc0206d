"""Speed benchmarks behind ``pcc bench``: medians and p95 against a baseline in the same process.

Each module defines ``register(subparsers, bench_subparsers)`` and adds its ``bench`` target;
heavy imports stay inside the functions so that ``pcc --help`` stays fast.
"""
