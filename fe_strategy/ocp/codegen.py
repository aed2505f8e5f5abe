"""Compiled NLP functions with an on-disk cache.

CasADi generates C for the NLP's functions (objective, constraints, their Jacobian and the Hessian
of the Lagrangian; the node model is a loop over the mapped function, so the code does not grow
with the mesh), gcc compiles it once, and IPOPT loads the library.  The cache key is a hash of the
generated source, so a changed model, car or mesh size compiles anew and nothing stale is loaded.  The
circuit is an NLP parameter, not part of the code: a circuit never seen before compiles nothing when its
(car, mesh size, degree) is cached.  gcc runs in the background (``start_library``): an NLP is built at
once and waits for its library only when first solved, so the 7-DOF NLP compiles on the other core while
the guess stage solves (docs/decisions.md, "Compiling in the background").

Set ``FE_STRATEGY_CODEGEN=0`` to evaluate with CasADi's virtual machine instead (no compiler needed);
the cache lives in ``$FE_STRATEGY_CACHE`` or ``~/.cache/fe-strategy``.
"""

from __future__ import annotations

import atexit
import hashlib
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import casadi as ca

COMPILE_FLAGS = ("-O1", "-fPIC", "-shared")
#: The libraries this process compiled or is compiling (cache misses), in order: what the compile-count
#: test counts.
COMPILED: list[Path] = []


def enabled() -> bool:
    return os.environ.get("FE_STRATEGY_CODEGEN", "1") != "0" and shutil.which("gcc") is not None


def cache_dir() -> Path:
    root = os.environ.get("FE_STRATEGY_CACHE")
    path = Path(root) if root else Path.home() / ".cache" / "fe-strategy"
    path.mkdir(parents=True, exist_ok=True)
    return path


class PendingLibrary:
    """A compiled library that may still be compiling: gcc runs in the background while the caller goes on
    (e.g. the guess stage solves while the 7-DOF NLP compiles on the other core); ``path()`` waits for it."""

    def __init__(self, target: Path, process: subprocess.Popen | None = None, workdir: Path | None = None):
        self.target, self._process, self._workdir = target, process, workdir
        self.wait_s = 0.0            # how long path() waited for gcc

    @property
    def ready(self) -> bool:
        return self._process is None

    def path(self) -> Path:
        """The library's path, once gcc has finished (raises CalledProcessError if it failed)."""
        if self._process is None:
            return self.target
        t0 = time.perf_counter()
        try:
            _, stderr = self._process.communicate()
            if self._process.returncode != 0:
                raise subprocess.CalledProcessError(self._process.returncode, self._process.args, stderr=stderr)
            # Rename into place: a concurrent or interrupted compile never leaves a half-written library.
            tmp_target = self.target.with_suffix(f".{os.getpid()}.tmp")
            shutil.copyfile(self._workdir / self.target.name, tmp_target)
            os.replace(tmp_target, self.target)
        finally:
            _PENDING.pop(self.target, None)
            shutil.rmtree(self._workdir, ignore_errors=True)
            self._process = None
            self.wait_s = time.perf_counter() - t0
        return self.target


#: Compiles under way in this process, by target: a second NLP with the same code waits for the first.
_PENDING: dict[Path, PendingLibrary] = {}


@atexit.register
def _finish_pending() -> None:
    """Compiles still running at exit are finished into the cache (a failed one is dropped)."""
    for pending in list(_PENDING.values()):
        try:
            pending.path()
        except (OSError, subprocess.CalledProcessError):
            pass


def start_library(solver: ca.Function, name: str) -> PendingLibrary:
    """The library of ``solver``'s functions: from the cache, or compiling in the background."""
    workdir = Path(tempfile.mkdtemp(prefix="fe-strategy-cc-"))
    cwd = os.getcwd()
    os.chdir(workdir)
    try:
        solver.generate_dependencies(f"{name}.c")
    finally:
        os.chdir(cwd)
    src = workdir / f"{name}.c"
    code = src.read_bytes()
    key = hashlib.sha256(code + " ".join(COMPILE_FLAGS).encode() + ca.__version__.encode()).hexdigest()[:20]
    target = cache_dir() / f"{name}_{key}.so"
    if target.exists() or target in _PENDING:
        shutil.rmtree(workdir, ignore_errors=True)
        return _PENDING.get(target) or PendingLibrary(target)
    process = subprocess.Popen(["gcc", *COMPILE_FLAGS, str(src), "-o", str(workdir / target.name), "-lm"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    COMPILED.append(target)
    pending = _PENDING[target] = PendingLibrary(target, process, workdir)
    return pending
