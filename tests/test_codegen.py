"""The compile cache's background compile: one gcc per code, the library only in place when whole.

A tiny NLP (min (x - 2)^2, closed form x = 2) stands in for the lap's, so the test is about the cache and
not about a solve: started twice while gcc runs, the same code compiles once; the library IPOPT loads
solves the NLP; a failed compile raises and leaves nothing in the cache.
"""

from __future__ import annotations

import subprocess

import casadi as ca
import pytest

from fe_strategy.ocp import codegen

pytestmark = pytest.mark.skipif(not codegen.enabled(), reason="needs gcc (compiled NLPs)")


def _tiny_nlp(offset: float = 2.0) -> ca.Function:
    x = ca.MX.sym("x")
    return ca.nlpsol("tiny", "ipopt", {"x": x, "f": (x - offset) ** 2},
                     {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes"})


@pytest.fixture()
def empty_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("FE_STRATEGY_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(codegen, "COMPILED", [])
    return tmp_path / "cache"


def test_the_same_code_started_twice_compiles_once_and_the_library_solves_the_nlp(empty_cache):
    first = codegen.start_library(_tiny_nlp(), "fe_tiny")
    second = codegen.start_library(_tiny_nlp(), "fe_tiny")
    assert len(codegen.COMPILED) == 1
    assert second is first or second.ready      # waiting on the same gcc, or it had already finished
    lib = first.path()
    assert lib.exists() and lib.parent == empty_cache and first.ready
    assert not any(p.suffix == ".tmp" for p in empty_cache.iterdir())
    solver = ca.nlpsol("tiny", "ipopt", str(lib), {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes"})
    assert float(solver(x0=0.0)["x"]) == pytest.approx(2.0, abs=1e-6)
    # Cached now: started again, nothing compiles.
    again = codegen.start_library(_tiny_nlp(), "fe_tiny")
    assert again.ready and again.path() == lib and len(codegen.COMPILED) == 1


def test_other_code_compiles_its_own_library(empty_cache):
    a = codegen.start_library(_tiny_nlp(2.0), "fe_tiny").path()
    b = codegen.start_library(_tiny_nlp(3.0), "fe_tiny").path()
    assert a != b and len(codegen.COMPILED) == 2


def test_a_failed_compile_raises_and_leaves_nothing_in_the_cache(empty_cache, monkeypatch):
    monkeypatch.setattr(codegen, "COMPILE_FLAGS", (*codegen.COMPILE_FLAGS, "-fno-such-flag-for-gcc"))
    pending = codegen.start_library(_tiny_nlp(), "fe_tiny")
    with pytest.raises(subprocess.CalledProcessError):
        pending.path()
    assert not any(empty_cache.glob("*.so")) and not any(empty_cache.glob("*.tmp"))
    assert pending.target not in codegen._PENDING
