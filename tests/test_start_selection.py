"""The multi-start's choice among its starts, apart from any solver path.

The real-solver test (tests/test_multistart.py) asserts what holds for any pair of optima; which lap
is kept when the starts land in different optima is asserted here, with each start's homotopy replaced
by a stand-in that returns a known lap time, so the result cannot depend on a machine's floating-point
path.
"""

from __future__ import annotations

import types

import pytest

from fe_strategy.ocp import policy
from fe_strategy.ocp.solution import SolveStage, SolveStats, start_spread_s

SUCCESS, FAILED = "Solve_Succeeded", "Maximum_Iterations_Exceeded"


class _Transcription:
    variant = "full"

    def overlap_free(self, xopt) -> bool:
        return True


def _problem(lines, coarse=None, intervals=40, full_stage_starts=0):
    return types.SimpleNamespace(options=types.SimpleNamespace(cold_starts=tuple(lines),
                                                               full_stage_starts=full_stage_starts),
                                 mesh=types.SimpleNamespace(intervals=intervals),
                                 coarse_problem=lambda: coarse, transcription=lambda variant: _Transcription())


@pytest.fixture
def outcomes(monkeypatch):
    """Each start line's (ipopt status, lap time); the stand-in homotopy returns them."""
    table: dict[str, tuple[str, float]] = {}

    def homotopy(problem, conditions, stages, line):
        status, lap = table[line]
        record = SolveStage(stage="full", start=line, ipopt_status=status)
        stages.append(record)
        return _Transcription(), {"line": line, "lap": lap}, None, record

    monkeypatch.setattr(policy, "_homotopy", homotopy)
    monkeypatch.setattr(policy, "lap_time_s", lambda problem, tr, xopt, conditions: xopt["lap"])
    return table


@pytest.mark.parametrize("order", [("a", "b", "c"), ("c", "b", "a"), ("b", "c", "a")])
def test_the_fastest_converged_start_is_kept_whatever_the_order(outcomes, order):
    outcomes.update({"a": (SUCCESS, 40.0), "b": (SUCCESS, 39.5), "c": (FAILED, 30.0)})
    starts: list[dict] = []
    _, xopt, _, record = policy._multistart(_problem(order), None, [], starts)
    # The failed start is faster on paper but not a result: the fastest converged one is kept.
    assert xopt["line"] == "b" and record.start == "b"
    assert [s["line"] for s in starts] == list(order)
    by_line = {s["line"]: s for s in starts}
    assert by_line["c"]["lap_time_s"] is None and by_line["c"]["status"] == "failed"
    assert by_line["a"]["lap_time_s"] == 40.0 and by_line["b"]["lap_time_s"] == 39.5
    assert all(s["intervals"] == 40 for s in starts)


def test_without_a_converged_start_the_last_is_returned_as_failed(outcomes):
    outcomes.update({"a": (FAILED, 40.0), "b": (FAILED, 39.0)})
    starts: list[dict] = []
    _, xopt, _, record = policy._multistart(_problem(("a", "b")), None, [], starts)
    assert xopt["line"] == "b" and record.ipopt_status == FAILED
    assert all(s["lap_time_s"] is None for s in starts)


@pytest.fixture
def refinement(outcomes, monkeypatch):
    """The refinement's outcome (ipopt status) and the lines the cold solve asked for on the fine mesh."""
    calls: dict = {"refine": [], "fine_homotopy": [], "status": SUCCESS}

    def refine(problem, coarse, tr, xopt, conditions, stages, line):
        calls["refine"].append(line)
        return _Transcription(), {"line": line, "lap": 0.0, "mesh": "fine"}, None, \
            SolveStage(stage="full-refine", start=line, ipopt_status=calls["status"])

    homotopy = policy._homotopy

    def fine_aware_homotopy(problem, conditions, stages, line):
        if problem.mesh.intervals == 120:
            calls["fine_homotopy"].append(line)
        return homotopy(problem, conditions, stages, line)

    monkeypatch.setattr(policy, "_refine", refine)
    monkeypatch.setattr(policy, "_homotopy", fine_aware_homotopy)
    return calls


def test_a_cold_solve_runs_its_starts_on_the_coarse_mesh_and_refines_the_fastest(outcomes, refinement):
    outcomes.update({"a": (SUCCESS, 40.0), "b": (SUCCESS, 39.5)})
    coarse = _problem(("a", "b"), intervals=40)
    starts: list[dict] = []
    _, xopt, _, record = policy._cold(_problem(("a", "b"), coarse=coarse, intervals=120), None, [], starts)
    assert refinement["refine"] == ["b"] and refinement["fine_homotopy"] == []
    assert xopt["mesh"] == "fine" and record.stage == "full-refine"
    assert [(s["line"], s["intervals"]) for s in starts] == [("a", 40), ("b", 40)]


def test_a_failed_refinement_falls_back_to_the_homotopy_on_the_mesh_from_the_best_start(outcomes, refinement):
    outcomes.update({"a": (SUCCESS, 40.0), "b": (SUCCESS, 39.5)})
    refinement["status"] = FAILED
    coarse = _problem(("a", "b"), intervals=40)
    _, xopt, _, _ = policy._cold(_problem(("a", "b"), coarse=coarse, intervals=120), None, [], [])
    assert refinement["refine"] == ["b"] and refinement["fine_homotopy"] == ["b"]
    assert xopt["line"] == "b" and "mesh" not in xopt


@pytest.fixture
def two_stages(monkeypatch):
    """Each start line's guess-stage (status, lap) and 7-DOF (status, lap); the stand-ins return them and
    record which lines ran the 7-DOF stage."""
    table: dict = {"guess": {}, "full": {}, "ran_full": []}

    def guess_stage(problem, conditions, stages, line, qs):
        status, lap = table["guess"][line]
        record = SolveStage(stage="quasi_static", start=line, ipopt_status=status)
        stages.append(record)
        return {"line": line, "lap": lap, "stage": "guess"}, record, None

    def full_stage(problem, conditions, stages, line, qs, x_qs):
        table["ran_full"].append(line)
        status, lap = table["full"][line]
        record = SolveStage(stage="full", start=line, ipopt_status=status)
        stages.append(record)
        return _Transcription(), {"line": line, "lap": lap, "stage": "full"}, None, record

    monkeypatch.setattr(policy, "_guess_stage", guess_stage)
    monkeypatch.setattr(policy, "_full_stage", full_stage)
    monkeypatch.setattr(policy, "lap_time_s", lambda problem, tr, xopt, conditions: xopt["lap"])
    return table


@pytest.mark.parametrize("order", [("a", "b", "c"), ("c", "a", "b")])
def test_ranked_starts_run_the_7dof_stage_from_the_fastest_guess_stage_laps_only(two_stages, order):
    # c's guess stage is the fastest, a's the slowest; their 7-DOF laps rank otherwise (b fastest).
    two_stages["guess"].update({"a": (SUCCESS, 41.0), "b": (SUCCESS, 40.6), "c": (SUCCESS, 40.5)})
    two_stages["full"].update({"a": (SUCCESS, 39.0), "b": (SUCCESS, 39.8), "c": (SUCCESS, 39.9)})
    starts: list[dict] = []
    _, xopt, _, record = policy._multistart(_problem(order, full_stage_starts=2), None, [], starts)
    # k = 2: c and b, in the order of their guess laps; a is never run on the 7-DOF car, even though its
    # 7-DOF lap would have been the fastest (that is the option's bargain).
    assert two_stages["ran_full"] == ["c", "b"]
    assert xopt["line"] == "b" and xopt["stage"] == "full" and record.start == "b"
    by_line = {s["line"]: s for s in starts}
    assert [s["line"] for s in starts] == list(order)
    assert by_line["a"]["refined"] is False and by_line["a"]["lap_time_s"] is None
    assert by_line["a"]["guess_lap_time_s"] == 41.0
    assert by_line["b"]["refined"] and by_line["b"]["lap_time_s"] == 39.8
    assert by_line["c"]["lap_time_s"] == 39.9
    # The spreads a results file reports: the refined starts' 7-DOF laps, and every start's guess lap.
    assert start_spread_s(starts) == pytest.approx(39.9 - 39.8)
    assert start_spread_s(starts, "guess_lap_time_s") == pytest.approx(41.0 - 40.5)


def test_one_refined_start_has_no_7dof_spread_but_a_guess_lap_spread(two_stages):
    two_stages["guess"].update({"a": (SUCCESS, 40.6), "b": (SUCCESS, 40.5)})
    two_stages["full"].update({"a": (SUCCESS, 39.0), "b": (SUCCESS, 39.8)})
    starts: list[dict] = []
    policy._multistart(_problem(("a", "b"), full_stage_starts=1), None, [], starts)
    stats = SolveStats(status="optimal", ipopt_status=SUCCESS, message="", iterations=0, solve_time_s=0.0,
                       time_in_functions_s=0.0, time_in_solver_s=0.0, n_variables=0, n_constraints=0,
                       starts=starts)
    assert stats.start_spread_s is None
    assert stats.guess_spread_s == pytest.approx(0.1)


def test_a_failed_7dof_stage_hands_its_place_to_the_next_start(two_stages):
    # The fastest guess lap's 7-DOF stage fails; a failed guess stage ranks after every converged one.
    two_stages["guess"].update({"a": (FAILED, 30.0), "b": (SUCCESS, 40.5), "c": (SUCCESS, 40.6)})
    two_stages["full"].update({"a": (SUCCESS, 39.0), "b": (FAILED, 39.5), "c": (SUCCESS, 39.9)})
    starts: list[dict] = []
    _, xopt, _, _ = policy._multistart(_problem(("a", "b", "c"), full_stage_starts=1), None, [], starts)
    assert two_stages["ran_full"] == ["b", "c"]
    assert xopt["line"] == "c"
    by_line = {s["line"]: s for s in starts}
    assert by_line["b"]["status"] == "failed" and by_line["b"]["lap_time_s"] is None and by_line["b"]["refined"]
    assert by_line["a"]["guess_lap_time_s"] is None and not by_line["a"]["refined"]


def test_with_no_converged_7dof_lap_every_start_is_tried_and_the_last_returned(two_stages):
    two_stages["guess"].update({"a": (SUCCESS, 40.5), "b": (SUCCESS, 40.6)})
    two_stages["full"].update({"a": (FAILED, 39.0), "b": (FAILED, 39.5)})
    _, xopt, _, record = policy._multistart(_problem(("a", "b"), full_stage_starts=1), None, [], [])
    assert two_stages["ran_full"] == ["a", "b"]
    assert xopt["line"] == "b" and record.ipopt_status == FAILED
