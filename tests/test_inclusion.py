"""Feasibility inclusion: after a study, no case is slower than a case of tighter limits.

With the path-dependent fake (FE_FAKE_LOCAL_OPTIMA: a warm chain drifts slower step by step, as the real
OCP's chains drift into their local optimum; FE_FAKE_FEASIBLE_START: a solve started at a lap that meets
its limits ends no slower than that lap, as a local solver does), a sweep run from the top cap down
leaves its first chain slower than the next chain's cold head; the rule re-solves those laps.
"""

from __future__ import annotations

import numpy as np
import pytest

from fe_strategy.study import store
from fe_strategy.study.inclusion import INCLUSION_REL_TOL, is_tighter, violations
from fe_strategy.study.runner import run_study

CAPS = "0.8, 0.75, 0.7, 0.65, 0.6, 0.55, 0.5"    # solved from the top down: the first chain drifts


@pytest.fixture
def drifting(fake_problem, monkeypatch):
    monkeypatch.setenv("FE_FAKE_LOCAL_OPTIMA", "1")
    monkeypatch.setenv("FE_FAKE_STEP_SLOWDOWN", "0.02")
    monkeypatch.setenv("FE_FAKE_FEASIBLE_START", "1")
    return fake_problem


def _laps(path) -> list[tuple[float, float]]:
    return sorted((s.spec["energy_cap_kwh"], s.lap_time_s) for s in store.read_summaries(path))


def _rises(laps) -> bool:
    """Whether some looser cap has a slower lap than a tighter one."""
    times = [t for _, t in laps]
    return any(loose > tight * (1 + INCLUSION_REL_TOL) for tight, loose in zip(times, times[1:], strict=False))


def test_is_tighter_compares_limits_only():
    base = {"power_mode": "race", "power_limit_kw": 200.0, "energy_cap_kwh": 1.6, "delta_t_cap_k": None, "soc0": 1.0}
    assert is_tighter({**base, "energy_cap_kwh": 1.4}, base)
    assert is_tighter({**base, "delta_t_cap_k": 1.0}, base)             # a cap against none
    assert is_tighter({**base, "power_limit_kw": 150.0, "power_mode": None}, base)
    assert not is_tighter(base, base)                                     # nothing tighter
    assert not is_tighter({**base, "energy_cap_kwh": 1.8}, base)          # looser
    assert not is_tighter({**base, "energy_cap_kwh": 1.4, "soc0": 0.5}, base)   # another SOC: no inclusion
    assert not is_tighter({**base, "energy_cap_kwh": 1.4, "delta_t_cap_k": 2.0}, {**base, "delta_t_cap_k": 1.0})


def test_violations_pair_each_slow_case_with_its_fastest_tighter_case():
    f = {"energy_cap_kwh": 1.0}
    cases = [("a", "p", {**f, "energy_cap_kwh": 1.6}, 80.0), ("b", "p", {**f, "energy_cap_kwh": 1.4}, 79.0),
             ("c", "p", {**f, "energy_cap_kwh": 1.2}, 78.5), ("d", "q", {**f, "energy_cap_kwh": 1.0}, 70.0)]
    # a is slower than b and c (tighter, same problem): paired with the fastest, c; b with c; d is of
    # another problem and pairs with none.
    assert violations(cases) == [("a", "c"), ("b", "c")]


def test_without_the_rule_the_drifting_sweep_rises_and_with_it_every_lap_falls_with_energy(drifting, write_study,
                                                                                              tmp_path):
    study = write_study(f"[grid]\nenergy_cap_kwh = [{CAPS}]\n", name="drift")
    bare = run_study(study, tmp_path / "bare.h5", chain_cases=4, polish=False, inclusion=False)
    assert _rises(_laps(bare.path)) and not bare.included       # the fake's drift makes a bump
    ruled = run_study(study, tmp_path / "ruled.h5", chain_cases=4, polish=False)
    laps = _laps(ruled.path)
    assert not _rises(laps) and ruled.included
    # Every replaced case says where its lap came from and how much it gained.
    by_id = {s.case_id: s for s in ruled.summaries}
    for cid in ruled.included:
        (record, *_) = [r for r in by_id[cid].resolves if r["kind"] == "inclusion"]
        assert record["after_s"] < record["before_s"] and record["from"] in by_id
        assert is_tighter(by_id[record["from"]].case_fields(), by_id[cid].case_fields())
        assert by_id[cid].lap_time_s == pytest.approx(record["after_s"])
    # The replaced laps are faster than the bare run's; the others are untouched.
    before = dict(_laps(bare.path))
    for cap, lap in laps:
        assert lap <= before[cap]


def test_the_inclusion_rule_starts_from_the_polished_laps(drifting, write_study, tmp_path, monkeypatch):
    """The boundary polish runs before the inclusion rule: the rule must compare against (and keep) the
    polished laps, else a re-solve slower than a polished lap but faster than its chain lap would replace it
    (a case keeps the fastest of its solves)."""
    import fe_strategy.study.runner as runner

    seen = {}
    rule = runner._enforce_inclusion

    def spy(backend, best, *args):
        seen.update({cid: lap for cid, (lap, _) in best.items()})
        return rule(backend, best, *args)

    monkeypatch.setattr(runner, "_enforce_inclusion", spy)
    study = write_study(f"[grid]\nenergy_cap_kwh = [{CAPS}]\n", name="drift")
    run = run_study(study, tmp_path / "both.h5", chain_cases=4)
    assert run.polished
    by_id = {s.case_id: s for s in run.summaries}
    for cid in run.polished:
        (record,) = [r for r in by_id[cid].resolves if r["kind"] == "polish"]
        assert seen[cid] == pytest.approx(record["after_s"], rel=1e-12) and record["after_s"] < record["before_s"]
    assert all(seen[s.case_id] == pytest.approx(s.lap_time_s, rel=1e-12) for s in run.summaries)


def test_serial_two_workers_dask_and_a_resumed_run_agree_exactly(drifting, write_study, tmp_path):
    import distributed

    from fe_strategy.study.parallel import DaskBackend

    study = write_study(f"[grid]\nenergy_cap_kwh = [{CAPS}]\n", name="agree")
    serial = run_study(study, tmp_path / "serial.h5", chain_cases=4)
    two = run_study(study, tmp_path / "two.h5", chain_cases=4, workers=2)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cl:
        backend = DaskBackend(cl.scheduler_address)
        backend.connect()
        try:
            dask = run_study(study, tmp_path / "dask.h5", chain_cases=4, backend=backend)
        finally:
            backend.close()
    # Interrupted after three solves, then resumed: the rule runs over the stored cases too.
    drifting.calls.clear()
    drifting.interrupt_at = 3
    with pytest.raises(KeyboardInterrupt):
        run_study(study, tmp_path / "resumed.h5", chain_cases=4)
    drifting.interrupt_at = None
    resumed = run_study(study, tmp_path / "resumed.h5", chain_cases=4)
    assert resumed.reused
    ref = _laps(serial.path)
    assert not _rises(ref)
    for run in (two, dask):
        np.testing.assert_array_equal(_laps(run.path), ref)
        assert sorted(run.included) == sorted(serial.included)
    assert not _rises(_laps(resumed.path))


def _single_start_problem(track, car, mesh, phases):
    # One cold start (the racing line), so the chains drift as they did before the multi-start: the case of
    # issue 15, where a chain run down from 0.8 kWh reaches 0.5 kWh about 1 s slower than a cold start nearby.
    from fe_strategy.ocp.ipopt import SolverOptions
    from fe_strategy.ocp.problem import LapProblem

    return LapProblem(track, car, mesh, phases, SolverOptions(cold_starts=("racing_line",)))


@pytest.mark.slow
def test_a_real_sweep_in_a_bad_chain_order_ends_monotone(write_study, tmp_path):
    """The real lap OCP on test_circuit (40 intervals): the first chain runs down from 0.8 kWh and drifts
    into a slow optimum at 0.5 kWh, slower than the next chain's cold 0.495 kWh lap; the rule re-solves it
    from that lap, and every lap then falls as the cap rises."""
    caps = "0.8, 0.7, 0.6, 0.5, 0.495, 0.49, 0.485, 0.48"   # two chains of four: [0.8 .. 0.5], [0.495 .. 0.48]
    study = write_study(f'[defaults]\npower_mode = "race"\n[grid]\nenergy_cap_kwh = [{caps}]\n', name="bad_order",
                        intervals=40)
    run = run_study(study, tmp_path / "bad.h5", chain_cases=4, polish=False, problem_factory=_single_start_problem)
    assert all(s.ok for s in run.summaries)
    laps = _laps(run.path)
    assert not _rises(laps), laps
    # The chain's 0.5 kWh lap was slower than the tighter 0.495 kWh lap, and the rule replaced it from there.
    by_id = {s.case_id: s for s in run.summaries}
    assert "e0.5" in run.included
    (record,) = [r for r in by_id["e0.5"].resolves if r["kind"] == "inclusion"]
    assert record["before_s"] > by_id[record["from"]].lap_time_s > record["after_s"]
    assert by_id[record["from"]].spec["energy_cap_kwh"] < 0.5
