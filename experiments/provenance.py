"""Where a result came from: the machine, the versions and the git commit."""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path
from typing import Any


def machine() -> dict[str, Any]:
    """CPU model and count, versions, the git commit and the BLASFEO that HPIPM runs on
    (``PCC_BLASFEO``; it changes the numbers at round-off level), nothing else of the
    environment."""
    import casadi
    import numpy

    from safety_filter import blasfeo

    cpu = platform.processor() or platform.machine()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        names = [line.split(":", 1)[1].strip() for line in cpuinfo.read_text().splitlines()
                 if line.startswith("model name")]
        cpu = names[0] if names else cpu
    commit = _git("rev-parse", "--short", "HEAD") or "unknown"
    if _git("status", "--porcelain", "--untracked-files=no"):
        commit += " + uncommitted changes"
    return {"cpu": cpu, "cpus": os.cpu_count(), "python": platform.python_version(),
            "casadi": casadi.__version__, "numpy": numpy.__version__,
            "blasfeo": blasfeo.in_use(), "commit": commit}


def _git(*args: str) -> str | None:
    """Output of a git command in this package's checkout, or ``None`` without git."""
    try:
        return subprocess.run(["git", *args], capture_output=True, text=True, check=True,
                              cwd=Path(__file__).parent).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
