"""One compiled NLP serves every circuit: the circuit is an NLP parameter, not part of the generated code.

A fresh compile cache; the Marrakesh problem compiles its two NLPs (quasi-static guess stage and the
7-DOF car); a cold solve on another circuit with the same car and mesh size then compiles nothing, and
its lap is an optimum of that circuit's NLP built uncompiled and evaluated by CasADi's virtual machine
(an independent evaluation of the circuit's parameters): started there, that NLP converges at once to the
same lap.  (A cold solve of each would not do: the two evaluate in a different floating-point order, and
the cold homotopy's path, hence its local optimum, depends on it.)
"""

from __future__ import annotations

import pytest

from fe_strategy.data.cars import load_car
from fe_strategy.data.track import load_track
from fe_strategy.ocp import codegen
from fe_strategy.ocp.conditions import LapConditions
from fe_strategy.ocp.ipopt import SolverOptions
from fe_strategy.ocp.mesh import Mesh
from fe_strategy.ocp.problem import LapProblem

pytestmark = pytest.mark.slow

MESH = Mesh(intervals=16)          # small: the test is about what compiles, not about accuracy
ONE_START = SolverOptions(cold_starts=("racing_line",))
# A primal-dual start at the optimum of the same NLP re-verifies it in a handful of iterations (measured
# 6 on 2026-12-16; the cold full stage from the guess takes 119 here).
WARM_AT_OPTIMUM_ITERATIONS = 25


@pytest.mark.skipif(not codegen.enabled(), reason="needs gcc (compiled NLPs)")
def test_a_second_circuit_compiles_nothing_and_solves_its_own_lap(tmp_path, monkeypatch):
    monkeypatch.setenv("FE_STRATEGY_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(codegen, "COMPILED", [])
    car = load_car("gen2")
    first = LapProblem(load_track("marrakesh"), car, MESH, options=ONE_START)
    first.transcription("quasi_static")
    first.transcription("full")
    assert len(codegen.COMPILED) == 2          # both NLPs of the first circuit compiled into the empty cache

    second = LapProblem(load_track("test_circuit"), car, MESH, options=ONE_START)
    lap = second.solve(LapConditions(power_mode="race"))
    assert len(codegen.COMPILED) == 2, "a circuit never seen before compiled an NLP"
    assert lap.stats.status == "optimal"

    uncompiled = LapProblem(load_track("test_circuit"), car, MESH,
                            options=SolverOptions(cold_starts=("racing_line",), codegen=False))
    reference = uncompiled.solve(LapConditions(power_mode="race"), warm_start=lap)
    assert reference.stats.status == "optimal" and reference.stats.warm_started
    # Marrakesh is 74 s and test_circuit 40 s a lap: the optimum of a library carrying the first circuit
    # would be neither feasible nor optimal here.
    assert reference.stats.iterations <= WARM_AT_OPTIMUM_ITERATIONS
    assert lap.lap_time_s == pytest.approx(reference.lap_time_s, rel=1e-6)
