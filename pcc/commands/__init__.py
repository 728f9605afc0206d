"""Sub-commands of the ``pcc`` CLI; each module defines ``register(subparsers, bench_subparsers)``.

Modules must keep heavy imports (torch, CasADi solvers) inside the command functions so that
``pcc --help`` stays fast.
"""
