"""Compiled NLP functions with an on-disk cache.

CasADi generates C for the NLP's functions (objective, constraints, their Jacobian and the Hessian
of the Lagrangian; the node model is a loop over the mapped function, so the code does not grow
with the mesh), gcc compiles it once, and IPOPT loads the library.  The cache key is a hash of the
generated source, so a changed model, car or mesh size compiles anew and nothing stale is loaded.  The
circuit is an NLP parameter, not part of the code: a circuit never seen before compiles nothing when its
(car, mesh size, degree) is cached.

Set ``FE_STRATEGY_CODEGEN=0`` to evaluate with CasADi's virtual machine instead (no compiler needed);
the cache lives in ``$FE_STRATEGY_CACHE`` or ``~/.cache/fe-strategy``.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca

COMPILE_FLAGS = ("-O1", "-fPIC", "-shared")
#: The libraries this process compiled (cache misses), in order: what the compile-count test counts.
COMPILED: list[Path] = []


def enabled() -> bool:
    return os.environ.get("FE_STRATEGY_CODEGEN", "1") != "0" and shutil.which("gcc") is not None


def cache_dir() -> Path:
    root = os.environ.get("FE_STRATEGY_CACHE")
    path = Path(root) if root else Path.home() / ".cache" / "fe-strategy"
    path.mkdir(parents=True, exist_ok=True)
    return path


def compiled_library(solver: ca.Function, name: str) -> Path:
    """Path of the compiled library of ``solver``'s functions, compiling it if not cached."""
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / f"{name}.c"
        cwd = os.getcwd()
        os.chdir(tmp)
        try:
            solver.generate_dependencies(src.name)
        finally:
            os.chdir(cwd)
        code = src.read_bytes()
        key = hashlib.sha256(code + " ".join(COMPILE_FLAGS).encode() + ca.__version__.encode()).hexdigest()[:20]
        target = cache_dir() / f"{name}_{key}.so"
        if target.exists():
            return target
        partial = Path(tmp) / f"{name}.so"
        subprocess.run(["gcc", *COMPILE_FLAGS, str(src), "-o", str(partial), "-lm"], check=True,
                       capture_output=True)
        # Rename into place: a concurrent or interrupted compile never leaves a half-written library.
        tmp_target = target.with_suffix(f".{os.getpid()}.tmp")
        shutil.copyfile(partial, tmp_target)
        os.replace(tmp_target, target)
        COMPILED.append(target)
        return target
