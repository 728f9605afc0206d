"""CasADi's HPIPM on a BLASFEO built for this CPU: opt-in, with ``PCC_BLASFEO``.

CasADi's wheel ships HPIPM linked against BLASFEO built for BLASFEO's generic target (plain C
kernels, no SIMD), and HPIPM's factorisations in those kernels are most of the quadrotor QP.
BLASFEO built for the machine (``TARGET=X64_INTEL_HASWELL`` or another of BLASFEO's targets)
runs the same algorithms with vector kernels. Setting ``PCC_BLASFEO`` to such a shared library
(a path; empty or unset means CasADi's own) makes every HPIPM solve of the process use it.

How: CasADi's HPIPM plugin finds ``libhpipm.so`` and ``libblasfeo.so.0`` by name, and the
dynamic loader reuses a library of that name that is already loaded. So before the first HPIPM
problem is built, :func:`in_use` copies CasADi's ``libhpipm.so`` and the given library
(as ``libblasfeo.so.0``) into ``$PCC_CACHE_DIR/blasfeo/<key>`` and loads them globally, with
every symbol resolved at once; the plugin then binds to them. This only works before CasADi
has loaded its own BLASFEO in the process, which is checked.

What is checked, each failure a ``ValueError`` naming ``PCC_BLASFEO`` (the CLI prints it as
``pcc: ...``): the file exists and loads (right architecture, an ELF shared object); it exports
every BLASFEO symbol CasADi's HPIPM calls; CasADi's own HPIPM or BLASFEO is not loaded yet;
and HPIPM solves a small equality-constrained OCP QP to within ``_CHECK_TOL`` of its exact
solution (a library with another BLASFEO ABI fails here instead of returning wrong plans).
What cannot be checked: a library built for instructions this CPU lacks stops the process with
``SIGILL`` at its first call; build it for the machine it runs on.

The numbers differ from CasADi's BLASFEO at round-off level (other kernels, other summation
order); the quadrotor's closed-loop plans amplify such differences, so seeded episodes are
reproducible for a given library, not across libraries. Linux only.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import sys
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

from pcc_envs import codegen

ENV_VAR = "PCC_BLASFEO"
_HPIPM = "libhpipm.so"
_BLASFEO = "libblasfeo.so.0"
_CHECK_TOL = 1e-8
_in_use: str | None = None  # "casadi" or the path of the given library, once decided


def configured() -> Path | None:
    """The library ``PCC_BLASFEO`` names (resolved), or ``None`` for CasADi's own."""
    value = os.environ.get(ENV_VAR, "").strip()
    if not value:
        return None
    path = Path(value).expanduser().resolve()
    if not path.is_file():
        raise ValueError(f"{ENV_VAR}: no such file: {value}")
    return path


def in_use() -> str:
    """Which BLASFEO this process's HPIPM runs on: ``"casadi"`` (the one CasADi ships) or the
    path of the library of ``PCC_BLASFEO``. The first call decides, and loads that library
    (before CasADi loads its HPIPM plugin, so :mod:`safety_filter.mpc` calls it before it
    builds an HPIPM solver); later calls return the first call's answer."""
    global _in_use
    if _in_use is None:
        path = configured()
        if path is None:
            _in_use = "casadi"
        else:
            _load(path)
            _in_use = str(path)
    return _in_use


def _casadi_dir() -> Path:
    return Path(ca.__file__).resolve().parent


def _loaded(path: Path) -> bool:
    """Whether the shared library at ``path`` is loaded in this process."""
    try:
        ctypes.CDLL(str(path), mode=os.RTLD_NOLOAD)
    except OSError:
        return False
    return True


def _load(path: Path) -> None:
    if not sys.platform.startswith("linux"):
        raise ValueError(f"{ENV_VAR} is supported on Linux only")
    casadi_dir = _casadi_dir()
    if _loaded(casadi_dir / _HPIPM) or _loaded(casadi_dir / _BLASFEO):
        raise ValueError(
            f"{ENV_VAR}: CasADi's own HPIPM or BLASFEO is already loaded in this process, so "
            f"{path} can no longer replace it; set {ENV_VAR} before the process builds an HPIPM "
            f"solver")
    overlay = _overlay(path, casadi_dir / _HPIPM)
    try:
        ctypes.CDLL(str(overlay / _BLASFEO), mode=os.RTLD_NOW | os.RTLD_GLOBAL)
    except OSError as error:
        raise ValueError(f"{ENV_VAR}: {path} does not load as a shared library: {error}") from None
    try:
        ctypes.CDLL(str(overlay / _HPIPM), mode=os.RTLD_NOW | os.RTLD_GLOBAL)
    except OSError as error:
        raise ValueError(
            f"{ENV_VAR}: {path} lacks BLASFEO functions that CasADi's HPIPM calls: {error}"
        ) from None
    if _loaded(casadi_dir / _BLASFEO):
        raise ValueError(f"{ENV_VAR}: CasADi's own BLASFEO was loaded instead of {path}")
    error = _check_error()
    if not error <= _CHECK_TOL:
        raise ValueError(
            f"{ENV_VAR}: HPIPM with {path} misses the exact solution of a test QP by {error:.3g} "
            f"(tolerance {_CHECK_TOL:g}): the library is not compatible with CasADi's HPIPM")


def _overlay(path: Path, hpipm: Path) -> Path:
    """The directory holding copies of CasADi's HPIPM and the given BLASFEO under the names the
    plugin looks for; made once per (CasADi version, both files' identities) and reused."""
    ident = [ca.__version__]
    for file in (hpipm, path):
        stat = file.stat()
        ident += [str(file), str(stat.st_size), str(stat.st_mtime_ns)]
    key = hashlib.sha256("\0".join(ident).encode()).hexdigest()[:16]
    root = codegen.cache_dir().parent / "blasfeo"
    target = root / key
    if (target / _HPIPM).is_file() and (target / _BLASFEO).is_file():
        return target
    try:
        root.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{key}-", dir=root))
        shutil.copyfile(hpipm, staging / _HPIPM)
        shutil.copyfile(path, staging / _BLASFEO)
    except OSError as error:
        raise ValueError(f"{ENV_VAR}: cannot place the libraries in {root}: {error}") from None
    try:
        staging.rename(target)  # atomic; another process may have made it meanwhile
    except OSError:
        shutil.rmtree(staging, ignore_errors=True)
    return target


def _check_error() -> float:
    """Largest deviation of HPIPM's solution of a fixed OCP QP (``N = 3`` stages, 2 states,
    1 input, fixed initial state, no inequalities) from its exact solution by a dense KKT
    solve: a check that BLASFEO computes what HPIPM expects of it."""
    n, nx, nu = 3, 2, 1
    a, b = np.array([[1.0, 0.1], [0.0, 1.0]]), np.array([[0.005], [0.1]])
    x0 = np.array([1.0, -0.5])
    n_w = (n + 1) * nx + n * nu
    h = np.diag(np.arange(1, n_w + 1, dtype=float) / n_w + 1.0)
    g = np.linspace(-1.0, 1.0, n_w)
    stage = nx + nu
    rows = []  # A x_k + B u_k - x_{k+1} = 0, stage-ordered (HPIPM's gap rows)
    for k in range(n):
        row = np.zeros((nx, n_w))
        row[:, k * stage : k * stage + nx] = a
        row[:, k * stage + nx : (k + 1) * stage] = b
        row[:, (k + 1) * stage : (k + 1) * stage + nx] = -np.eye(nx)
        rows.append(row)
    eq = np.vstack(rows)
    fix = np.zeros((nx, n_w))
    fix[:, :nx] = np.eye(nx)
    constraints = np.vstack([eq, fix])
    rhs = np.concatenate([np.zeros(n * nx), x0])
    kkt = np.block([[h, constraints.T], [constraints, np.zeros((len(rhs), len(rhs)))]])
    exact = np.linalg.solve(kkt, np.concatenate([-g, rhs]))[:n_w]
    lbx, ubx = np.full(n_w, -np.inf), np.full(n_w, np.inf)
    lbx[:nx] = ubx[:nx] = x0
    h_dm, a_dm = ca.sparsify(ca.DM(h)), ca.sparsify(ca.DM(eq))  # HPIPM needs the stage blocks
    qp = ca.conic("pcc_blasfeo_check", "hpipm", {"h": h_dm.sparsity(), "a": a_dm.sparsity()},
                  {"N": n, "nx": [nx] * (n + 1), "nu": [nu] * n + [0], "ng": [0] * (n + 1),
                   "inf": 1e4, "error_on_fail": False, "print_problem": False,
                   "print_time": False, "hpipm": {"mode": "speed", "iter_max": 50}})
    solution = qp(h=h_dm, g=g, a=a_dm, lba=0.0, uba=0.0, lbx=lbx, ubx=ubx)
    return float(np.max(np.abs(np.array(solution["x"]).ravel() - exact)))
