"""Command-line options generated once, shared by every ``pcc`` command.

* :func:`add_filter_options` adds one ``--<field>`` option per
  :class:`safety_filter.config.FilterConfig` field (type from its annotation, ``help`` and
  ``choices`` from its ``metadata``, default ``None`` = not given); :func:`filter_config` applies
  the given ones to a base config. A new ``FilterConfig`` field is thus an option of every
  command that runs the filter without a CLI edit.
* :func:`add_env_option` adds the repeatable ``--env KEY=VALUE`` (any
  :class:`pcc_envs.config.EnvConfig` field; the value is parsed as JSON, else kept a string);
  :func:`env_options` reads it.
* :func:`add_parallel_options` adds ``--workers`` and ``--ray-address``; :func:`executor` builds
  the :class:`experiments.parallel.Executor` from them.
* :func:`output_file` and :func:`output_directory` are the argparse types of the paths a
  command writes: a path that cannot be written is a usage error before the command runs,
  not a failure at the end of a long run.
* :func:`print_json` prints strict JSON (``null`` for non-finite numbers).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import types
import typing
from pathlib import Path
from typing import Any

from agents.run import dumps
from safety_filter.config import FilterConfig

MODELS = ("unicycle", "quadrotor")
"""``pcc_envs.models.MODEL_NAMES``, repeated so that ``pcc --help`` does not import CasADi
(``tests/test_cli_errors.py`` checks they agree)."""
SCENARIOS = ("random", "swap", "crossing")
"""``pcc_envs.config.SCENARIO_NAMES`` (same reason)."""


def output_file(text: str) -> Path:
    """A file the command writes (created with its missing parent directories)."""
    return _writable(text, directory=False)


def output_directory(text: str) -> Path:
    """A directory the command writes into (created with its missing parents)."""
    return _writable(text, directory=True)


def _writable(text: str, directory: bool) -> Path:
    """``Path(text)`` if it can be written: it is not of the other kind (a directory where a
    file is meant, or the reverse) and its nearest existing ancestor is a writable directory;
    else argparse's error (``pcc: <command>: argument --out: ...``)."""
    path = Path(text)
    if path.exists() and path.is_dir() != directory:
        raise argparse.ArgumentTypeError(
            f"{text} is {'not ' if directory else ''}a directory")
    existing = next(p for p in (path.absolute(), *path.absolute().parents) if p.exists())
    if existing != path.absolute() and not existing.is_dir():
        raise argparse.ArgumentTypeError(f"cannot create {text}: {existing} is a file")
    where = existing if existing.is_dir() else existing.parent
    if not os.access(where, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"cannot write {text}: {where} is not writable")
    return path


def _option_type(annotation: Any) -> Any:
    """``int`` for ``int | None`` and so on; the argparse ``type`` of a field."""
    if isinstance(annotation, types.UnionType) or typing.get_origin(annotation) is typing.Union:
        (annotation,) = [a for a in typing.get_args(annotation) if a is not type(None)]
    return annotation


def add_filter_options(parser: argparse.ArgumentParser, exclude: tuple[str, ...] = (),
                       defaults: FilterConfig | None = None) -> None:
    """One ``--<field-with-dashes>`` per :class:`FilterConfig` field not in ``exclude``;
    ``defaults`` (shown in the help) is the config the command starts from."""
    defaults = defaults or FilterConfig()
    hints = typing.get_type_hints(FilterConfig)
    group = parser.add_argument_group(
        "safety filter / MPC options (safety_filter.config.FilterConfig)")
    for f in dataclasses.fields(FilterConfig):
        if f.name in exclude:
            continue
        default = getattr(defaults, f.name)
        group.add_argument(
            f"--{f.name.replace('_', '-')}", dest=f.name, type=_option_type(hints[f.name]),
            choices=f.metadata.get("choices"), default=None,
            help=f"{f.metadata.get('help', f.name)} (default {default})")


def filter_config(args: argparse.Namespace, base: FilterConfig | None = None) -> FilterConfig:
    """``base`` (default: the defaults) with every filter option given on the command line."""
    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(FilterConfig)
             if getattr(args, f.name, None) is not None}
    return (base or FilterConfig()).replace(**given)


def filter_options_given(args: argparse.Namespace) -> bool:
    """Whether any filter option was given."""
    return any(getattr(args, f.name, None) is not None for f in dataclasses.fields(FilterConfig))


def add_env_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--env", action="append", default=[], metavar="KEY=VALUE",
                        help="set any pcc_envs.config.EnvConfig field, e.g. --env n_obstacles=6 "
                        "--env measurement_noise_scale=4 (value parsed as JSON, else a string; "
                        "repeatable)")


def env_options(args: argparse.Namespace) -> dict[str, Any]:
    """The ``--env KEY=VALUE`` options as a dict (``ValueError`` on a malformed one)."""
    options: dict[str, Any] = {}
    for item in getattr(args, "env", None) or []:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--env: expected KEY=VALUE, got {item!r}")
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        options[key.strip().replace("-", "_")] = value
    return options


def add_parallel_options(parser: argparse.ArgumentParser, what: str = "episodes") -> None:
    """``--workers`` and ``--ray-address``; ``what`` names what is spread (help text)."""
    parser.add_argument("--workers", type=int, default=1,
                        help=f"{what} run at once; > 1 runs them on a local Ray with that many "
                        "CPUs (needs pip install -e '.[distributed]'; default 1: in this "
                        "process)")
    parser.add_argument("--ray-address", metavar="ADDR",
                        help=f"run the {what} on this running Ray cluster (e.g. auto, or "
                        "ray://HOST:10001; see docs/scaling.md)")


def executor(args: argparse.Namespace, progress: bool = True) -> Any:
    """The :class:`experiments.parallel.Executor` of ``--workers`` / ``--ray-address``."""
    from experiments.parallel import Executor

    return Executor(args.workers, args.ray_address,
                    progress=progress and not getattr(args, "no_progress", False))


def print_json(value: Any) -> None:
    print(dumps(value, indent=2))


def positive(name: str, value: int) -> int:
    """``value`` if it is a positive integer, else a ``ValueError`` naming the option."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value}")
    return value


def progress(iterable: Any, total: int, description: str) -> Any:
    """tqdm progress on stderr (silent when stderr is not a terminal)."""
    import sys

    from tqdm import tqdm

    return tqdm(iterable, total=total, desc=description, file=sys.stderr, leave=False,
                disable=None)
