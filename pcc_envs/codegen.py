"""CasADi functions compiled to C once, cached on disk, with the interpreted function as fallback.

:func:`build` generates C code for a CasADi function and compiles it with the system C compiler
into a shared library in a disk cache; :meth:`Build.poll` loads it with ``casadi.external``
once it exists. A library is built once per function (problem shape) and machine and reused by
every later process. The cache key hashes the CasADi version, the compiler command, the
platform, the function's name, instruction count and sparsity patterns, and the exact bits of
its outputs at fixed pseudo-random inputs (a fingerprint of what it computes that is much
cheaper than its serialisation).

Compilation runs in a separate compiler process by default: the caller keeps using the
interpreted function until the library is ready. The compiled code runs the same instruction
sequence as CasADi's interpreter, compiled without floating-point contraction or reassociation,
so it returns the same numbers (every freshly loaded library is checked against the
interpreted function on other pseudo-random inputs before it is used, and discarded if it
differs by more than rounding).

Environment:

* ``PCC_CODEGEN``: ``1`` (default) builds in the background; ``sync`` builds before returning
  (deterministic timing, e.g. for benchmarks); ``0`` disables compilation.
* ``PCC_CACHE_DIR``: the cache directory (default ``$XDG_CACHE_HOME/pcc`` or
  ``~/.cache/pcc``); libraries live in its ``codegen`` sub-directory.
* ``CC``: the C compiler (default ``gcc``, else ``cc``).

At most one compiler process runs per cache directory at a time (the others wait their turn),
so building several shapes takes one core, not all of them.

Whenever something fails -- no compiler, a compiler error, a library that does not load or
does not match -- the interpreted function stays in use and :attr:`Build.reason` says why;
nothing here raises. Builds are safe under concurrency: a lock file makes one process compile
a given key while the others wait for its library (a stale lock is broken after the compile
timeout), and the compiler writes to a temporary file that is moved into place atomically.
"""

from __future__ import annotations

import hashlib
import os
import platform
import shlex
import shutil
import subprocess
import time
from pathlib import Path

import casadi as ca
import numpy as np

# -O1: the generated code is long straight-line arithmetic, for which -O2/-O3 add compile time
# and little speed. -ffp-contract=off keeps a*b+c as two roundings (no fused multiply-add), as
# in CasADi's interpreter. --no-undefined turns a missing symbol into a link error instead of
# a library that would abort the process when casadi.external loads it; -lm comes after the
# source (libraries before it do not resolve its symbols).
CFLAGS = ("-O1", "-ffp-contract=off", "-fPIC", "-shared", "-Wl,--no-undefined")
LIBS = ("-lm",)
COMPILE_TIMEOUT = 900.0  # s; also the age after which another process's lock counts as stale
_POLL_INTERVAL = 0.5  # s between checks for a library another process is building
_SLOT = "compiling.lock"  # one compiler process at a time per cache directory (per machine)
_CHECK_RTOL = 1e-9


def mode() -> str:
    """``"background"``, ``"sync"`` or ``"off"``, from ``PCC_CODEGEN``."""
    value = os.environ.get("PCC_CODEGEN", "1").strip().lower()
    if value in ("0", "false", "no", "off"):
        return "off"
    return "sync" if value in ("sync", "wait", "blocking") else "background"


def cache_dir() -> Path:
    """Directory of the compiled libraries."""
    root = os.environ.get("PCC_CACHE_DIR")
    if not root:
        xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        root = os.path.join(xdg, "pcc")
    return Path(root) / "codegen"


def compiler() -> str | None:
    """Path of the C compiler (``$CC``, else ``gcc``, else ``cc``), ``None`` if there is none."""
    candidates = [os.environ["CC"]] if os.environ.get("CC") else ["gcc", "cc"]
    for candidate in candidates:
        path = shutil.which(candidate)
        if path:
            return path
    return None


def _inputs(function: ca.Function, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.uniform(0.5, 1.5, function.nnz_in(i)) for i in range(function.n_in())]


def _evaluate(function: ca.Function, inputs: list[np.ndarray]) -> list[np.ndarray]:
    """Outputs (nonzeros) of ``function`` at dense-nonzero ``inputs``."""
    args = [ca.DM(function.sparsity_in(i), value) for i, value in enumerate(inputs)]
    outputs = function.call(args)
    return [np.asarray(ca.DM(out).nonzeros(), dtype=float) for out in outputs]


def library_key(function: ca.Function, compiler_path: str) -> str:
    """Cache key of ``function`` (see the module docstring)."""
    digest = hashlib.sha256()
    parts = [ca.__version__, compiler_path, " ".join(CFLAGS + LIBS), platform.machine(),
             platform.system(), function.name(), str(function.n_instructions())]
    parts += [function.sparsity_in(i).serialize() for i in range(function.n_in())]
    parts += [function.sparsity_out(i).serialize() for i in range(function.n_out())]
    for part in parts:
        digest.update(part.encode())
        digest.update(b"\0")
    for output in _evaluate(function, _inputs(function, 1)):
        digest.update(output.tobytes())
    return digest.hexdigest()[:24]


class Build:
    """The compiled library of one CasADi function, built by a compiler process.

    The compiler runs as its own process session, which also moves the library into place and
    removes its lock, so a build outlives the Python process that started it (the next process
    finds it in the cache).

    Attributes:
        function: the interpreted function.
        library: path of the (future) shared library, ``None`` if compilation is off or no
            compiler exists.
        reason: ``"pending"``, ``"built"`` (by this process), ``"cached"`` (found on disk),
            ``"off"``, or why it failed.
        build_seconds: wall time of this process's code generation and compilation.
    """

    def __init__(self, function: ca.Function, library: Path | None, reason: str):
        self.function = function
        self.library = library
        self.reason = reason
        self.build_seconds = 0.0
        self._compiled: ca.Function | None = None
        self._done = reason != "pending"
        self._process: subprocess.Popen | None = None
        self._started = 0.0
        self._log: Path | None = None
        self._next_poll = 0.0
        self._pid = os.getpid()

    @property
    def ready(self) -> bool:
        """Whether the compiled function is loaded (:meth:`poll` returned it)."""
        return self._compiled is not None

    def poll(self) -> ca.Function | None:
        """The compiled function if its library is available (loaded and checked on the first
        success), else ``None``. Cheap enough to call before every evaluation."""
        if self._compiled is not None or self._done:
            return self._compiled
        now = time.monotonic()
        if now < self._next_poll:
            return None
        self._next_poll = now + _POLL_INTERVAL
        if self._pid != os.getpid():  # a forked child: the compiler belongs to the parent
            self._pid, self._process = os.getpid(), None
        if self._process is not None:
            code = self._process.poll()
            if code is None:
                return None
            self.build_seconds = time.perf_counter() - self._started
            if code != 0 or not self.library.exists():
                return self._finish(None, f"compiler failed ({code}): {self._error()}")
        if not self.library.exists():
            if self._process is None and not _locked(self.library):
                self.start()  # nobody is building it (any more): build it here
            return None
        return self._load()

    def wait(self) -> ca.Function | None:
        """Block until the build is finished (or failed); the compiled function or ``None``."""
        while not self._done:
            if self._process is not None:
                self._process.wait()
            self._next_poll = 0.0
            if self.poll() is None and not self._done:
                time.sleep(_POLL_INTERVAL)
        return self._compiled

    def start(self) -> None:
        """Generate the C code (here: CasADi is not thread-safe) and start the compiler. If
        another process holds the lock, it is left to build; :meth:`poll` waits for it."""
        if self._done or self._process is not None or self.library.exists():
            return
        slot = self.library.with_name(_SLOT)
        if not _acquire(slot):
            return  # another compiler is running on this cache: poll starts this one later
        lock = Path(f"{self.library}.lock")
        if not _acquire(lock):
            _release(slot)
            return
        self._started = time.perf_counter()
        stem = f"tmp_{os.getpid()}_{self.library.stem}"  # the generator wants a C identifier
        source = self.library.with_name(f"{stem}.c")
        partial = self.library.with_name(f"{stem}.so.partial")
        self._log = self.library.with_name(f"{stem}.log")
        try:
            generator = ca.CodeGenerator(source.name, {"with_header": False})
            generator.add(self.function)
            generator.generate(f"{source.parent}{os.sep}")
            compile_ = shlex.join([compiler() or "cc", *CFLAGS, str(source), "-o", str(partial),
                                   *LIBS])
            # the script writes its pid into the locks (for _stale) and removes them at the end
            script = (f"echo $$ > {shlex.quote(str(lock))}; echo $$ > {shlex.quote(str(slot))}; "
                      f"{compile_} 2> {shlex.quote(str(self._log))} && "
                      f"mv -f {shlex.quote(str(partial))} {shlex.quote(str(self.library))}; "
                      f"code=$?; rm -f {shlex.quote(str(source))} {shlex.quote(str(partial))} "
                      f"{shlex.quote(str(lock))} {shlex.quote(str(slot))}; [ $code = 0 ] && rm -f "
                      f"{shlex.quote(str(self._log))}; exit $code")
            self._process = subprocess.Popen(
                ["sh", "-c", f"ulimit -t {int(COMPILE_TIMEOUT)}; {script}"],
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                start_new_session=True)
        except (OSError, RuntimeError) as error:
            source.unlink(missing_ok=True)
            _release(lock)
            _release(slot)
            self._finish(None, f"build failed to start: {error}")

    def _error(self) -> str:
        try:
            text = self._log.read_text().strip() if self._log else ""
            if self._log:
                self._log.unlink(missing_ok=True)
            return text[:300]
        except OSError:
            return ""

    def _load(self) -> ca.Function | None:
        try:
            external = ca.external(self.function.name(), str(self.library))
        except RuntimeError as error:
            return self._finish(None, f"loading failed: {error}")
        mismatch = _mismatch(self.function, external)
        if mismatch:
            return self._finish(None, mismatch)
        return self._finish(external, "built" if self._process is not None else "cached")

    def _finish(self, compiled: ca.Function | None, reason: str) -> ca.Function | None:
        self._compiled, self.reason, self._done = compiled, reason, True
        return compiled


def build(function: ca.Function, min_instructions: int = 0,
          instructions: int | None = None) -> Build:
    """Start compiling ``function`` (see the module docstring); :meth:`Build.poll` gives the
    compiled function when it is ready. With ``PCC_CODEGEN=sync`` it is ready (or failed) on
    return; with ``PCC_CODEGEN=0``, without a compiler, or for a function of fewer than
    ``min_instructions`` instructions (where interpreting costs less than compiling is worth)
    it never is. ``instructions``: the function's work, where ``n_instructions()`` does not
    count it (an MX function calling others in a loop counts one node per call)."""
    how = mode()
    if how == "off":
        return Build(function, None, "off")
    if (function.n_instructions() if instructions is None else instructions) < min_instructions:
        return Build(function, None, "small")
    cc = compiler()
    if cc is None:
        return Build(function, None, "no C compiler found")
    try:
        directory = cache_dir()
        directory.mkdir(parents=True, exist_ok=True)
        library = directory / f"{function.name()}_{library_key(function, cc)}.so"
    except (OSError, RuntimeError) as error:
        return Build(function, None, f"no cache: {error}")
    result = Build(function, library, "pending")
    if library.exists():
        result.poll()
        return result
    result.start()
    if how == "sync":
        result.wait()
    return result


def _acquire(lock: Path) -> bool:
    """Create ``lock`` exclusively (breaking a stale one); whether this process holds it."""
    for _ in range(2):
        try:
            os.close(os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
            return True
        except FileExistsError:
            if not _stale(lock):
                return False
            lock.unlink(missing_ok=True)
        except OSError:
            return False
    return False


def _release(lock: Path) -> None:
    lock.unlink(missing_ok=True)


def _stale(lock: Path) -> bool:
    """A lock whose compiler process is gone, or that is older than the compile timeout (an
    empty lock -- its process is starting -- counts as live for a minute)."""
    try:
        age = time.time() - lock.stat().st_mtime
        text = lock.read_text().strip()
    except OSError:
        return True
    if age > COMPILE_TIMEOUT:
        return True
    if not text:
        return age > 60.0
    try:
        os.kill(int(text), 0)
    except ProcessLookupError:
        return True
    except (ValueError, OSError):
        return False
    return False


def _locked(library: Path) -> bool:
    lock = Path(f"{library}.lock")
    return lock.exists() and not _stale(lock)


def _mismatch(function: ca.Function, external: ca.Function) -> str:
    """``""`` if ``external`` reproduces ``function`` on pseudo-random inputs, else why not."""
    try:
        same = (external.n_in() == function.n_in() and external.n_out() == function.n_out()
                and all(external.sparsity_in(i) == function.sparsity_in(i)
                        for i in range(function.n_in()))
                and all(external.sparsity_out(i) == function.sparsity_out(i)
                        for i in range(function.n_out())))
        if not same:
            return "compiled function has a different signature"
        inputs = _inputs(function, 2)
        for i, (want, got) in enumerate(zip(_evaluate(function, inputs),
                                            _evaluate(external, inputs), strict=True)):
            with np.errstate(invalid="ignore"):
                close = (want == got) | (np.abs(want - got) <= _CHECK_RTOL * (1 + np.abs(want)))
            if not np.all(close | (np.isnan(want) & np.isnan(got))):
                return f"compiled function differs from the interpreted one (output {i})"
    except RuntimeError as error:
        return f"check failed: {error}"
    return ""
