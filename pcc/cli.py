"""The ``pcc`` command line.

Each module in :mod:`pcc.commands` (commands) and :mod:`benchmarks` (``pcc bench`` targets)
contributes sub-commands through a function ``register(subparsers, bench_subparsers)``; this file
only discovers and dispatches them. A ``ValueError`` raised by a command (bad input found by the
library), an ``OSError`` (a file that cannot be read or written, a cluster that cannot be
reached) and a usage error found by argparse are printed as one line ``pcc: <message>`` with
exit status 2; an interrupt (Ctrl-C) as ``pcc: interrupted`` with exit
status 130 (the shell's 128 + SIGINT), after the command has shut down what it started.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

import benchmarks
from pcc import commands


class UsageError(ValueError):
    """Bad command-line syntax or value, found by argparse."""


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is raised (and reported in one line by :func:`main`)."""

    def error(self, message: str):
        command = self.prog.removeprefix("pcc").strip()  # "" for pcc itself
        raise UsageError(f"{command}: {message}" if command else message)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="pcc",
        description="Probabilistic collision constraints: probability methods, environments, "
        "the chance-constrained MPC safety filter, experiments and training.",
    )
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    bench = subparsers.add_parser("bench", help="speed benchmarks (medians/p95, ratios)")
    bench_subparsers = bench.add_subparsers(dest="bench_command", required=True, metavar="TARGET")
    for package in (commands, benchmarks):
        for info in sorted(pkgutil.iter_modules(package.__path__), key=lambda m: m.name):
            module = importlib.import_module(f"{package.__name__}.{info.name}")
            module.register(subparsers, bench_subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        result = args.func(args)
    except (ValueError, OSError) as error:
        print(f"pcc: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("pcc: interrupted", file=sys.stderr)
        return 130
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
