"""The study runner: resume, hashes, failed cases, warm starts, NLP builds, parallel chains, one real solve."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import h5py
import pytest
from conftest import terminate_after_first_case

from fe_strategy.study import store as results
from fe_strategy.study.chains import CaseTask, independent_runs, plan_chains, solve_order
from fe_strategy.study.parallel import ProcessBackend, SerialBackend, WorkerLost
from fe_strategy.study.runner import run_study
from fe_strategy.study.warm_start import POWER_MISMATCH, case_distance, nearest_case

SWEEP = """\
[defaults]
t_ambient_c = 25.0
[[cases]]
id = "race"
power_mode = "race"
[[cases]]
id = "quali"
power_mode = "qualifying"
[grid]
energy_cap_kwh = [0.5, 0.6, 0.7]
"""


def test_resume_after_interruption_solves_only_the_rest(cli, fake_problem, write_study, tmp_path):
    study = write_study(SWEEP, name="resume")
    out = tmp_path / "resume.h5"
    fake_problem.interrupt_at = 3  # Ctrl-C during the third solve
    code, _, err = cli("solve", study, "--out", out)
    assert code == 130 and "interrupted" in err and "resume" in err and "Traceback" not in err
    assert len(results.read_summaries(out)) == 2
    assert len(fake_problem.calls) == 3
    fake_problem.interrupt_at = None
    fake_problem.calls.clear()
    code, stdout, err = cli("solve", study, "--out", out)
    assert code == 0, err
    assert len(fake_problem.calls) == 3  # five cases, two already stored
    assert "stored" in stdout
    fake_problem.calls.clear()
    assert cli("solve", study, "--out", out)[0] == 0
    assert fake_problem.calls == []  # nothing left to do
    assert [s.case_id for s in results.read_summaries(out)] == ["race", "quali", "e0.5", "e0.6", "e0.7"]


def test_resume_warm_starts_from_stored_solutions(fake_problem, write_study, tmp_path):
    study = write_study(SWEEP, name="warmresume")
    out = tmp_path / "warmresume.h5"
    fake_problem.interrupt_at = 2
    with pytest.raises(KeyboardInterrupt):
        run_study(study, out)
    fake_problem.interrupt_at = None
    fake_problem.calls.clear()
    run = run_study(study, out)
    assert run.reused == ["race"]
    # Every solve of the resumed run at the stored case's power limit started warm: the stored solution seeds
    # the chain; the qualifying case (another power limit) started cold.
    assert len(fake_problem.calls) == 4
    assert all((warm is None) == (cond.power_mode == "qualifying") for cond, warm in fake_problem.calls)
    stored = {s.case_id: s for s in run.summaries}
    assert stored["quali"].warm_start_from == "" and stored["e0.7"].warm_start_from == "race"


def test_changing_a_case_or_the_car_changes_the_hash_and_resolves(fake_problem, write_study, tmp_path):
    study = write_study(SWEEP, name="hash")
    out = tmp_path / "hash.h5"
    run_study(study, out)
    hashes = {s.case_id: s.spec_hash for s in results.read_summaries(out)}
    assert len(set(hashes.values())) == 5

    fake_problem.calls.clear()
    study.write_text(study.read_text().replace('power_mode = "qualifying"', 'power_mode = "qualifying"\nsoc0 = 0.9'))
    run = run_study(study, out)
    assert run.solved == ["quali"] and len(fake_problem.calls) == 1
    new = {s.case_id: s.spec_hash for s in results.read_summaries(out)}
    assert new["quali"] != hashes["quali"] and all(new[k] == hashes[k] for k in hashes if k != "quali")

    fake_problem.calls.clear()
    study.write_text(study.read_text() + "[car_overrides]\nmass_kg = 950.0\n")
    run = run_study(study, out)
    assert len(fake_problem.calls) == 5 and sorted(run.solved) == sorted(hashes)
    assert all(s.spec["car"]["mass_kg"] == 950.0 for s in run.summaries)

    fake_problem.calls.clear()
    run = run_study(study, out, force=True)
    assert len(fake_problem.calls) == 5 and run.reused == []
    # --force trusts nothing old, not even as a start: the first solve is cold (a stored solution of the same
    # case would be its nearest start), and every later one starts from another case solved before it in
    # this run, never from its own stored solution; the qualifying case, alone at its power limit, cold.
    solved = [dataclasses.asdict(c) for c, _ in fake_problem.calls]  # a start's conditions come as a dict
    starts = [w for _, w in fake_problem.calls]
    assert starts[0] is None
    for k, warm in enumerate(starts[1:], start=1):
        if solved[k]["power_mode"] == "qualifying":
            assert warm is None, k
        else:
            assert warm is not None and warm != solved[k] and warm in solved[:k], k
    stored = {s.case_id: s for s in run.summaries}
    order = run.solved
    assert stored[order[0]].warm_start_from == ""
    assert all(stored[cid].warm_start_from in (order[:k] if cid != "quali" else [""])
               for k, cid in enumerate(order) if k), order

    fake_problem.calls.clear()
    run_study(study, out, mesh_intervals=12)  # another mesh: other hashes, everything solved again
    assert len(fake_problem.calls) == 5


def test_mesh_override_default_output_name(fake_problem, write_study, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    study = write_study('[[cases]]\nid = "a"\n', name="quick")
    run = run_study(study, mesh_intervals=10)
    assert run.path == tmp_path.joinpath("results", "quick_k10.h5").relative_to(tmp_path)
    assert run.path.exists()
    assert run_study(study).path.name == "quick.h5"


def test_model_version_is_in_the_hash(fake_problem, write_study, tmp_path, monkeypatch):
    study = write_study('[[cases]]\nid = "a"\n', name="mv")
    out = tmp_path / "mv.h5"
    run_study(study, out)
    fake_problem.calls.clear()
    monkeypatch.setattr(results, "MODEL_VERSION", results.MODEL_VERSION + "-changed-physics")
    run = run_study(study, out)
    assert run.solved == ["a"] and len(fake_problem.calls) == 1


def test_failed_case_is_stored_and_exit_code_is_1(cli, fake_problem, write_study, tmp_path):
    body = SWEEP + '[[cases]]\nid = "too_fast"\nlap_time_max_s = 10.0\n[[cases]]\nid = "stuck"\nsoc0 = 0.3\n'
    study = write_study(body, name="fail")
    out = tmp_path / "fail.h5"
    fake_problem.fail_when = lambda c: ("failed", "IPOPT stopped at its iteration limit") if c.soc0 == 0.3 else None
    code, stdout, err = cli("solve", study, "--out", out)
    assert code == 1
    assert "too_fast" in err and "infeasible" in err and "Infeasible_Problem_Detected" in err
    assert "stuck" in err and "iteration limit" in err and "Traceback" not in err
    assert "infeasible" in stdout and "iteration limit" in stdout  # the table says which and why
    summaries = {s.case_id: s for s in results.read_summaries(out)}
    assert len(summaries) == 7
    assert summaries["too_fast"].status == "infeasible" and summaries["stuck"].status == "failed"
    assert all(summaries[k].status == "optimal" for k in ("race", "quali", "e0.5", "e0.6", "e0.7"))
    # A failed case keeps its trajectory but is never shown as a result.
    assert summaries["stuck"].has_trajectory
    rows = {r["case_id"]: r for r in json.loads(cli("show", out, "--json")[1])}
    assert rows["stuck"]["status"] == "failed" and rows["stuck"]["lap_time_s"] is None
    assert rows["stuck"]["energy_kwh"] is None and "iteration limit" in rows["stuck"]["message"]
    assert rows["race"]["lap_time_s"] is not None
    with h5py.File(out, "r") as f:
        assert f["cases/stuck"].attrs["status"] == "failed"
    # Failed cases are solved again on the next run; the others are not.
    fake_problem.calls.clear()
    fake_problem.fail_when = None
    code, _, _ = cli("solve", study, "--out", out)
    assert code == 1  # too_fast is still infeasible
    assert len(fake_problem.calls) == 2


def test_a_solve_that_raises_is_a_failed_case(cli, fake_problem, write_study, tmp_path):
    study = write_study(SWEEP, name="raise")
    out = tmp_path / "raise.h5"
    fake_problem.raise_when = lambda c: c.energy_cap_kwh == 0.6
    code, stdout, err = cli("solve", study, "--out", out)
    assert code == 1 and "Traceback" not in err
    s = results.read_summary(out, "e0.6")
    assert s.status == "failed" and "RuntimeError" in s.message and "synthetic solver crash" in s.message
    assert not s.has_trajectory
    assert sum(x.ok for x in results.read_summaries(out)) == 4


def test_ctrl_c_inside_ipopt_stops_the_run(fake_problem, write_study, tmp_path):
    """CasADi turns Ctrl-C inside IPOPT into User_Requested_Stop; the runner stops rather than storing it."""
    study = write_study(SWEEP, name="userstop")
    out = tmp_path / "userstop.h5"
    fake_problem.fail_when = lambda c: ("failed", "the solve was interrupted", "User_Requested_Stop") \
        if c.power_limit_kw == 250.0 else None
    with pytest.raises(KeyboardInterrupt):
        run_study(study, out)
    stored = {s.case_id: s.status for s in results.read_summaries(out)}
    assert "quali" not in stored and stored and set(stored.values()) == {"optimal"}


# `fe-strategy solve` in a subprocess, with FakeLapProblem (from conftest) as the problem; from the second
# solve on, the fake "runs in IPOPT" until a signal interrupts it, then returns what CasADi returns then.
SLOW_FAKE_SOLVE = """
import sys, time
sys.path.insert(0, {tests!r})
import conftest
import fe_strategy.study.runner as runner

class SlowFake(conftest.FakeLapProblem):
    def solve(self, conditions, warm_start=None, cold_fallback=True):
        if type(self).calls:
            try:
                time.sleep(300)
            except KeyboardInterrupt:
                type(self).fail_when = staticmethod(
                    lambda c: ("failed", "the solve was interrupted", "User_Requested_Stop"))
        return super().solve(conditions, warm_start, cold_fallback)

runner.PROBLEM_FACTORY = SlowFake
from fe_strategy.cli import main
main()
"""
CLI_SOLVE = "from fe_strategy.cli import main; main()"


def _assert_stopped_cleanly(code, err, sent, out, n_cases):
    assert sent, err
    assert code == 130, (code, err)
    lines = err.strip().splitlines()
    assert lines[-1] == (f"interrupted: the cases finished so far are stored in {out}; run the same command "
                         "again to resume"), err
    assert "Traceback" not in err
    stored = results.read_summaries(out)  # readable: every write is atomic
    assert 1 <= len(stored) < n_cases and all(s.ok for s in stored), stored
    return stored


def test_sigterm_stops_a_solve_like_ctrl_c(write_study, tmp_path):
    """SIGTERM during a solve inside IPOPT: the finished case is kept, the run says so and exits 130."""
    study = write_study(SWEEP, name="term")
    out = tmp_path / "term.h5"
    code, _, err, sent = terminate_after_first_case(
        SLOW_FAKE_SOLVE.format(tests=str(Path(__file__).resolve().parent)), ["solve", study, "--out", out],
        tmp_path)
    stored = _assert_stopped_cleanly(code, err, sent, out, 5)
    assert [s.case_id for s in stored] == ["race"]  # the interrupted second case is not stored as failed


@pytest.mark.slow
def test_sigterm_stops_a_real_solve_like_ctrl_c(write_study, tmp_path):
    """The same with the real solver (test_circuit, 40 intervals): the signal arrives while IPOPT solves the
    second case."""
    body = '[[cases]]\nid = "race"\n[[cases]]\nid = "e0.9"\nenergy_cap_kwh = 0.9\n' \
           '[[cases]]\nid = "e0.8"\nenergy_cap_kwh = 0.8\n'
    study = write_study(body, name="realterm", intervals=40)
    out = tmp_path / "realterm.h5"
    code, _, err, sent = terminate_after_first_case(CLI_SOLVE, ["solve", study, "--out", out], tmp_path)
    _assert_stopped_cleanly(code, err, sent, out, 3)


def test_problem_is_built_once_per_track_car_mesh_phases(fake_problem, write_study, tmp_path):
    run_study(write_study(SWEEP, name="builds"), tmp_path / "b.h5")
    assert fake_problem.builds == 1 and len(fake_problem.calls) == 5
    fake_problem.builds = 0
    body = SWEEP + '[[cases]]\nid = "gen3"\ncar = "gen3-paper"\n[[cases]]\nid = "gen3_e1.6"\ncar = "gen3-paper"\n' \
        'energy_cap_kwh = 1.6\n'
    run = run_study(write_study(body, name="twocars"), tmp_path / "c.h5")
    assert fake_problem.builds == 2
    stored = {s.case_id: s for s in run.summaries}
    assert stored["gen3_e1.6"].warm_start_from == "gen3"  # never warm-started from the other car's solutions
    assert stored["gen3"].warm_start_from == ""


def test_case_distance_and_nearest():
    base = {"power_limit_kw": 200.0, "energy_cap_kwh": 1.6, "soc0": 1.0, "t_batt0_c": 25.0, "t_ambient_c": 25.0,
            "resistance_scale": 1.0, "cooling_scale": 2.75, "delta_t_cap_k": None, "lap_time_max_s": None}
    assert case_distance(base, dict(base)) == 0.0
    other_power = {**base, "power_limit_kw": 250.0}
    far_cap = {**base, "energy_cap_kwh": 1.0}
    assert case_distance(base, other_power) > POWER_MISMATCH > case_distance(base, far_cap)
    # Same power limit first, however far the other fields are.
    cands = [("q", other_power), ("e1.0", far_cap), ("hot", {**base, "t_batt0_c": 55.0, "soc0": 0.1})]
    assert nearest_case(base, cands) == "e1.0"
    assert nearest_case({**base, "energy_cap_kwh": 1.5}, [("e1.0", far_cap), ("e1.6", base)]) == "e1.6"
    # A solved case whose cap did not bind is the unconstrained solution for any cap it satisfies.
    free = {**base, "energy_cap_kwh": None, "energy_kwh": 1.9, "delta_t_k": 1.2}
    capped = {**base, "energy_cap_kwh": 1.4, "energy_kwh": 1.4, "delta_t_k": 0.8}
    assert case_distance({**base, "energy_cap_kwh": 2.0}, free) == 0.0
    assert nearest_case({**base, "energy_cap_kwh": 2.0}, [("capped", capped), ("free", free)]) == "free"
    assert nearest_case({**base, "energy_cap_kwh": 1.45}, [("free", free), ("capped", capped)]) == "capped"
    assert nearest_case({**base, "energy_cap_kwh": None}, [("capped", capped), ("free", free)]) == "free"
    assert nearest_case(base, []) is None


def test_warm_starts_go_to_the_nearest_solved_case(fake_problem, write_study, tmp_path):
    body = SWEEP + '[[cases]]\nid = "quali_e0.6"\npower_mode = "qualifying"\nenergy_cap_kwh = 0.6\n'
    run = run_study(write_study(body, name="nearest"), tmp_path / "n.h5", chain_cases=10)  # one chain
    stored = {s.case_id: s for s in run.summaries}
    order = run.solved
    assert order[0] == "race" and stored["race"].warm_start_from == ""
    # The rule, checked case by case against what was solved before each one: the nearest case, unless it
    # has another power limit (then a cold start: the lap solve would decline it).
    for k, cid in enumerate(order[1:], start=1):
        before = [(c, {**stored[c].case_fields(), "energy_kwh": stored[c].energy_kwh,
                       "delta_t_k": stored[c].delta_t_k}) for c in order[:k]]
        near = nearest_case(stored[cid].case_fields(), before)
        same_power = case_distance(stored[cid].case_fields(), dict(before)[near]) < POWER_MISMATCH
        assert stored[cid].warm_start_from == (near if same_power else ""), cid
    # Concretely: the capped qualifying case starts from the qualifying case, not from a 200 kW one with the
    # same cap; the qualifying case itself starts cold; and the sweep walks down the caps.
    assert stored["quali_e0.6"].warm_start_from == "quali"
    assert stored["quali"].warm_start_from == ""
    assert stored["e0.5"].warm_start_from == "e0.6"
    # The fake saw those starts: the two cold ones without a warm start, every other call with one.
    calls = fake_problem.calls
    assert sum(w is None for _, w in calls) == 2 and calls[0][1] is None


def test_plan_chains_split_the_solve_order():
    tasks = [CaseTask(f"e{c}", i, {"power_limit_kw": 200.0, "energy_cap_kwh": c}, None, "p")
             for i, c in enumerate([1.0, 1.8, 1.2, 1.6, 1.4])]
    order = [t.case_id for t, _ in solve_order(tasks)]
    assert order == ["e1.0", "e1.2", "e1.4", "e1.6", "e1.8"]  # nearest first: a walk up the caps
    chains = plan_chains(tasks, [], 3)
    assert [[t.case_id for t in c] for c in chains] == [["e1.0", "e1.2", "e1.4"], ["e1.6", "e1.8"]]
    assert len(plan_chains(tasks, [], 1)) == 5
    assert len(plan_chains(tasks, [])) == 1  # CHAIN_CASES = 5


def test_a_chain_is_cut_where_its_rest_would_start_cold_anyway():
    """Two power limits in one chain: the 250 kW cases start cold after the 200 kW ones (a warm start across
    power limits is declined), so they are a run of their own; a chain of one power limit stays whole, and
    so does one whose later case warm-starts from an earlier one."""
    def task(cid, i, power, cap):
        return CaseTask(cid, i, {"power_limit_kw": power, "energy_cap_kwh": cap}, None, "p")
    mixed = [task("r1.6", 0, 200.0, 1.6), task("r1.4", 1, 200.0, 1.4), task("q1.6", 2, 250.0, 1.6),
             task("q1.4", 3, 250.0, 1.4)]
    runs = independent_runs(plan_chains(mixed, [])[0], [])
    assert [[t.case_id for t in r] for r in runs] == [["r1.6", "r1.4"], ["q1.6", "q1.4"]]
    # Each run solves as it did in the chain: same order, same starts.
    whole = dict((t.case_id, p) for t, p in solve_order(mixed))
    for r in runs:
        assert all(whole[t.case_id] == p for t, p in solve_order(r))
    one_power = [task(f"e{c}", i, 200.0, c) for i, c in enumerate([1.0, 1.2, 1.4])]
    assert len(independent_runs(one_power, [])) == 1
    # A second problem (another car) in the chain: nothing of its problem before it, a run of its own.
    other = [task("a", 0, 200.0, 1.6), CaseTask("b", 1, {"power_limit_kw": 200.0, "energy_cap_kwh": 1.6}, None, "q")]
    assert [[t.case_id for t in r] for r in independent_runs(other, [])] == [["a"], ["b"]]


def test_workers_2_gives_the_serial_results(cli, fake_problem, write_study, tmp_path, monkeypatch):
    """With results that depend on the warm-start chain (as the real OCP's local optima do), serial and
    two workers still agree exactly: the chains depend on the cases only."""
    import fe_strategy.study.runner as runner

    monkeypatch.setattr(runner, "CHAIN_CASES", 2)
    monkeypatch.setenv("FE_FAKE_LOCAL_OPTIMA", "1")
    study = write_study(SWEEP, name="par")
    serial, parallel = tmp_path / "serial.h5", tmp_path / "parallel.h5"
    assert cli("solve", study, "--out", serial)[0] == 0
    code, stdout, err = cli("solve", study, "--out", parallel, "--workers", "2")
    assert code == 0, err
    a = {r["case_id"]: r for r in json.loads(cli("show", serial, "--json")[1])}
    b = {r["case_id"]: r for r in json.loads(cli("show", parallel, "--json")[1])}
    assert set(a) == set(b) == {"race", "quali", "e0.5", "e0.6", "e0.7"}
    for cid in a:
        for key in ("status", "lap_time_s", "energy_kwh", "regen_kwh", "delta_t_k", "peak_heat_kw", "power_limit_kw",
                    "energy_cap_kwh", "warm_start_from"):
            assert a[cid][key] == b[cid][key], (cid, key)
    with h5py.File(serial, "r") as fa, h5py.File(parallel, "r") as fb:
        for cid in a:
            assert fa[f"cases/{cid}"].attrs["spec_hash"] == fb[f"cases/{cid}"].attrs["spec_hash"]
    # Three chains of at most two cases: three cold starts, whichever the number of workers.
    assert sum(r["warm_start_from"] is None for r in a.values()) == 3
    # The path dependence is real, so agreeing means running the same chains: every case solved cold on its
    # own gives the cold-started cases' laps and another (slower) lap for each warm-started one.
    alone = {s.case_id: s for s in run_study(study, tmp_path / "alone.h5", chain_cases=1).summaries}
    assert all(not s.warm_start_from for s in alone.values())
    warm = [cid for cid, r in a.items() if r["warm_start_from"] is not None]
    assert len(warm) == 2
    for cid, r in a.items():
        if cid in warm:
            assert r["lap_time_s"] > alone[cid].lap_time_s * (1 + 5e-4), cid
        else:
            assert r["lap_time_s"] == pytest.approx(alone[cid].lap_time_s, rel=1e-12), cid


def test_process_backend_reports_a_dead_worker():
    from conftest import dying_chain, echo_chain

    backend = ProcessBackend(2)
    # (how long the report takes is measured by benchmarks/worker_loss.py, not asserted here)
    events = list(backend.run([["a1", "a2"], None, ["c1"]], lambda_free_chain(echo_chain, dying_chain)))
    by_job = {}
    for index, event in events:
        by_job.setdefault(index, []).append(event)
    assert by_job[0] == ["a1", "a2"] and by_job[2] == ["c1"]
    # (its one event may be lost with the process: os._exit does not flush the queue, as in a real crash)
    assert by_job[1][:-1] in ([], [("started", "x", None)])
    assert isinstance(by_job[1][-1], WorkerLost) and "exit code 3" in by_job[1][-1].message
    assert list(SerialBackend().run([["x", "y"]], echo_chain)) == [(0, "x"), (0, "y")]


def lambda_free_chain(echo, die):
    """A picklable chain function: echo the job's items, or die when the job is None."""
    from functools import partial

    return partial(_dispatch, echo, die)


def _dispatch(echo, die, job):
    return die(job) if job is None else echo(job)


def test_a_dead_worker_marks_its_cases_failed(fake_problem, write_study, tmp_path):
    """If a worker process dies, its unfinished cases are stored as failed and the others survive."""

    class DyingBackend(SerialBackend):
        def run(self, jobs, chain_fn, affinity=None):
            for index, job in enumerate(jobs):
                if index == 1:
                    yield index, WorkerLost("worker process died (exit code -9)")
                    continue
                yield from ((index, e) for e in chain_fn(job))

    run = run_study(write_study(SWEEP, name="dead"), tmp_path / "dead.h5", workers=2, backend=DyingBackend(),
                    chain_cases=3)
    failed = {s.case_id for s in run.failed}
    ok = {s.case_id for s in run.summaries if s.ok}
    assert failed and ok and failed | ok == {"race", "quali", "e0.5", "e0.6", "e0.7"}
    assert all("exit code -9" in s.message for s in run.failed)


@pytest.mark.slow
def test_real_coarse_solve(cli, write_study, tmp_path):
    """One real LapProblem solve on test_circuit, 40 intervals: optimal, and `show` reports it."""
    study = write_study('[[cases]]\nid = "race"\npower_mode = "race"\n', name="real", intervals=40)
    out = tmp_path / "real.h5"
    t0 = time.perf_counter()
    code, stdout, err = cli("solve", study, "--out", out)
    elapsed = time.perf_counter() - t0
    assert code == 0, err
    rows = json.loads(cli("show", out, "--json")[1])
    assert len(rows) == 1 and rows[0]["status"] == "optimal", rows
    row = rows[0]
    assert 20.0 < row["lap_time_s"] < 80.0 and row["energy_kwh"] > 0 and row["iterations"] > 0
    sol = results.load_solution(out, "race")
    assert sol.lap_time_s == pytest.approx(row["lap_time_s"])
    print(f"real solve: {elapsed:.1f} s wall, {row['solve_time_s']:.1f} s in solve, {row['iterations']} iterations, "
          f"lap {row['lap_time_s']:.3f} s")


def test_a_chain_waiting_for_a_copy_runs_beside_the_others_at_its_studys_priority():
    """runner._runs: the jobs without a wait start at once, a deferred job once its wait returns, all on one
    backend at the same time, each submitted at the priority of the study's thread (a batch's order of the
    studies), whichever thread submits it."""
    import threading as th

    from fe_strategy.study import runner as runner_module
    from fe_strategy.study.parallel import JOB_PRIORITY

    class Recording(SerialBackend):
        concurrent_runs = True

        def __init__(self):
            self.runs = []

        def run(self, jobs, chain_fn, affinity=None):
            self.runs.append((list(jobs), JOB_PRIORITY.get(), th.current_thread().name))
            yield from super().run(jobs, chain_fn, affinity)

    released = th.Event()
    backend = Recording()
    got = []

    def study():
        JOB_PRIORITY.set(3)
        events = runner_module._runs(backend, [["a"], ["b"], ["c"]], lambda job: iter(job), {1: released.wait})
        for index, event in events:
            got.append((index, event))
            if event == "a" or event == "c":
                released.set()      # the deferred job may go once the others have started

    thread = th.Thread(target=study)
    thread.start()
    thread.join(timeout=60)
    assert sorted(got) == [(0, "a"), (1, "b"), (2, "c")]
    assert sorted((jobs, priority) for jobs, priority, _ in backend.runs) == [([["a"], ["c"]], 3), ([["b"]], 3)]
