"""The study runner with the real solver (issue 16, item 3): worker processes, a killed run, a resume
that warm-starts from the file, and the boundary polish.

Every test solves real LapProblems on test_circuit at 20 intervals (energy-capped race laps: a cold
solve takes about a hundred IPOPT iterations, a warm one a few tens).  None of them uses the fake
problem of conftest.py.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import pytest

from fe_strategy.study import store as results
from fe_strategy.study.chains import POLISH_REL_TOL
from fe_strategy.study.runner import Reporter, run_study

pytestmark = pytest.mark.slow

INTERVALS = 20


def energy_grid(caps) -> str:
    """Race-mode laps (200 kW) at 25 degC, one case per energy cap (ids e<cap>)."""
    return ('[defaults]\npower_mode = "race"\nt_ambient_c = 25.0\n[grid]\nenergy_cap_kwh = ['
            + ", ".join(str(c) for c in caps) + "]\n")


def by_id(summaries) -> dict[str, results.CaseSummary]:
    return {s.case_id: s for s in summaries}


def _comparable(value):
    """An attribute value that compares equal to itself (arrays as lists, NaN as text)."""
    if isinstance(value, np.ndarray):
        return [_comparable(v) for v in value.tolist()]
    if isinstance(value, float | np.floating) and np.isnan(value):
        return "nan"
    return value


def group_snapshot(path: Path, case_id: str) -> tuple[dict, dict]:
    """A stored case as it is in the file: its attributes and its datasets."""
    with h5py.File(path, "r") as f:
        g = f[f"{results.CASES_GROUP}/{case_id}"]
        attrs = {k: _comparable(v) for k, v in g.attrs.items()}
        data = {k: np.asarray(g[k][()]) for k in g}
    return attrs, data


# ---------------------------------------------------------------------------------------------------
# A real LapProblem that logs the process it is built and solved in.  Module-level (and frozen, so
# hashable: the runner caches problems by factory) so that spawned worker processes can unpickle it.


def _log(log_dir: str, line: str) -> None:
    with open(Path(log_dir) / f"{os.getpid()}.log", "a") as fh:
        fh.write(line + "\n")


@dataclass(frozen=True)
class PidLoggingFactory:
    log_dir: str

    def __call__(self, track, car, mesh=None, phases=None):
        from fe_strategy.ocp.problem import LapProblem

        _log(self.log_dir, "build")
        return _PidLoggingProblem(LapProblem(track, car, mesh, phases), self.log_dir)


class _PidLoggingProblem:
    def __init__(self, problem, log_dir: str):
        self._problem, self._log_dir = problem, log_dir

    def solve(self, conditions, warm_start=None, **kwargs):
        # A chain solve may fall back to the cold homotopy; a boundary re-solve may not.
        kind = "chain" if kwargs.get("cold_fallback", True) else "resolve"
        _log(self._log_dir, f"{kind} {conditions.energy_cap_kwh}")
        return self._problem.solve(conditions, warm_start=warm_start, **kwargs)

    def __getattr__(self, name):
        return getattr(self._problem, name)


def read_logs(log_dir: Path) -> dict[int, list[str]]:
    """pid -> the lines that process logged."""
    return {int(p.stem): p.read_text().split("\n")[:-1] for p in sorted(log_dir.glob("*.log"))}


def test_two_workers_build_the_real_problem_in_worker_processes_and_equal_the_serial_run(write_study, tmp_path):
    """Four energy caps (0.4-0.55 kWh) in chains of two: two chains.  Serially every solve runs in this
    process; with --workers 2 none does: each chain is built and solved in its own worker process.  Every
    stored lap time, energy, status and warm start equals the serial run's, and so does the polish."""
    study = write_study(energy_grid([0.4, 0.45, 0.5, 0.55]), name="par", intervals=INTERVALS)
    logs = {"serial": tmp_path / "log_serial", "parallel": tmp_path / "log_parallel"}
    runs = {}
    for name, workers in (("serial", 1), ("parallel", 2)):
        logs[name].mkdir()
        runs[name] = run_study(study, tmp_path / f"{name}.h5", workers=workers, chain_cases=2,
                               problem_factory=PidLoggingFactory(str(logs[name])))

    me = os.getpid()
    serial_log, parallel_log = read_logs(logs["serial"]), read_logs(logs["parallel"])
    # Serial: one build, every solve here.
    assert list(serial_log) == [me]
    assert serial_log[me].count("build") == 1
    assert sorted(line for line in serial_log[me] if line.startswith("chain")) == \
        ["chain 0.4", "chain 0.45", "chain 0.5", "chain 0.55"]
    # Two workers: nothing built or solved in this process; the two chains in two other processes,
    # each of which built its own real problem.
    assert me not in parallel_log
    chain_pids = {pid: sorted(line for line in lines if line.startswith("chain"))
                  for pid, lines in parallel_log.items() if any(line.startswith("chain") for line in lines)}
    assert sorted(chain_pids.values()) == [["chain 0.4", "chain 0.45"], ["chain 0.5", "chain 0.55"]]
    assert all(parallel_log[pid][0] == "build" for pid in parallel_log)

    serial, parallel = runs["serial"], runs["parallel"]
    a, b = by_id(serial.summaries), by_id(parallel.summaries)
    assert list(a) == list(b) == ["e0.4", "e0.45", "e0.5", "e0.55"]
    assert all(s.status == "optimal" for s in serial.summaries), [(s.case_id, s.message) for s in serial.summaries]
    # Two chains, so two cold starts (a case the polish replaced names the case it started from instead).
    assert sum(not a[cid].warm_start_from for cid in a) + len(serial.polished) >= 2
    for cid in a:
        assert b[cid].status == a[cid].status, cid
        assert b[cid].warm_start_from == a[cid].warm_start_from, cid
        for key in ("lap_time_s", "energy_kwh", "regen_kwh", "delta_t_k"):
            assert getattr(b[cid], key) == pytest.approx(getattr(a[cid], key), rel=1e-9, abs=0.0), (cid, key)
        sa, sb = results.load_solution(serial.path, cid), results.load_solution(parallel.path, cid)
        np.testing.assert_allclose(sb["u"], sa["u"], rtol=1e-9, atol=0.0, err_msg=cid)
    assert parallel.polished == serial.polished
    assert sorted(parallel.solved) == sorted(serial.solved) == ["e0.4", "e0.45", "e0.5", "e0.55"]


KILL_STUDY = """\
[defaults]
t_ambient_c = 25.0
energy_cap_kwh = 0.5
[[cases]]
id = "a"
power_mode = "race"
[[cases]]
id = "b"
power_mode = "qualifying"
[[cases]]
id = "c"
power_mode = "race"
energy_cap_kwh = 0.6
"""


def test_a_solve_killed_with_sigkill_keeps_its_finished_cases_and_resumes_with_the_rest(write_study, tmp_path):
    """`fe-strategy solve` in a subprocess, SIGKILLed as soon as its first case is in the file (it is then
    solving the next: "c" warm from "a", then "b", another power limit, cold).  The file is readable, the
    stored cases load, and a re-run reuses exactly those, solves only the others and leaves the kept
    cases as they were, byte for byte."""
    study = write_study(KILL_STUDY, name="kill", intervals=INTERVALS)
    out = tmp_path / "kill.h5"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    with open(tmp_path / "stdout.txt", "w") as so, open(tmp_path / "stderr.txt", "w") as se:
        proc = subprocess.Popen([sys.executable, "-c", "from fe_strategy.cli import main; main()", "solve",
                                 str(study), "--out", str(out)], cwd=tmp_path, env=env, stdout=so, stderr=se)
        try:
            stored: list = []
            deadline = time.monotonic() + 600  # a guard against a hung solve, not a timing requirement
            while not stored and proc.poll() is None and time.monotonic() < deadline:
                if out.exists():
                    try:
                        stored = results.read_summaries(out)
                    except Exception:  # the first write may be in progress (never half-visible: atomic)
                        stored = []
                if not stored:
                    time.sleep(0.05)
            os.kill(proc.pid, signal.SIGKILL)
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL, (
        f"the solve ended by itself (exit {proc.returncode}) before it was killed:\n"
        + (tmp_path / "stderr.txt").read_text()[-2000:])

    kept = results.read_summaries(out)  # readable after the kill
    kept_ids = [s.case_id for s in kept]
    assert 1 <= len(kept) < 3, kept_ids
    assert all(s.status == "optimal" and s.has_trajectory for s in kept), [(s.case_id, s.message) for s in kept]
    before = {cid: group_snapshot(out, cid) for cid in kept_ids}
    for s in kept:
        assert results.load_solution(out, s.case_id).lap_time_s == pytest.approx(s.lap_time_s, rel=1e-12)

    run = run_study(study, out)
    study_order = ["a", "b", "c"]
    assert run.reused == [cid for cid in study_order if cid in kept_ids]
    assert sorted(run.solved) == sorted(cid for cid in study_order if cid not in kept_ids)
    assert [s.case_id for s in run.summaries] == study_order
    assert all(s.status == "optimal" for s in run.summaries), [(s.case_id, s.message) for s in run.summaries]
    for cid, (attrs, data) in before.items():
        attrs_after, data_after = group_snapshot(out, cid)
        assert attrs_after == attrs, cid
        assert data_after.keys() == data.keys(), cid
        for name in data:
            np.testing.assert_array_equal(data_after[name], data[name], err_msg=f"{cid}/{name}")


def test_a_resume_warm_starts_a_new_case_from_the_stored_solution(write_study, tmp_path):
    """Solve e0.6, then add e0.65 to the study and run it again: e0.6 is reused, e0.65 starts from e0.6 as
    stored in the file (a primal start: the file holds no NLP vectors), with no cold homotopy."""
    out = tmp_path / "grow.h5"
    first = run_study(write_study(energy_grid([0.6]), name="grow", intervals=INTERVALS), out)
    assert first.solved == ["e0.6"]
    cold = results.load_solution(out, "e0.6").stats
    assert cold.ok and not cold.warm_started and "quasi_static" in [st.stage for st in cold.stages]
    kept = group_snapshot(out, "e0.6")

    second = run_study(write_study(energy_grid([0.6, 0.65]), name="grow", intervals=INTERVALS), out)
    assert second.reused == ["e0.6"] and second.solved == ["e0.65"]
    new = by_id(second.summaries)["e0.65"]
    assert new.status == "optimal", new.message
    assert new.warm_start_from == "e0.6"
    stats = results.load_solution(out, "e0.65").stats
    stages = [str(st.stage) for st in stats.stages]
    assert stats.warm_started and "quasi_static" not in stages, stages
    assert stages[0] == "full-primal", stages
    assert group_snapshot(out, "e0.6")[0] == kept[0]


class StoredLaps(Reporter):
    """Records each case's stored figures as the chains finish it (before any boundary re-solve)."""

    def __init__(self):
        self.finished: dict[str, results.CaseSummary] = {}

    def case_finished(self, summary) -> None:
        self.finished[summary.case_id] = summary


def test_the_boundary_polish_replaces_a_case_with_a_faster_lap(write_study, tmp_path):
    """Caps 0.75, 0.6, 0.5 in chains of two: [0.75 cold, 0.6 warm from it] and [0.5 cold].  The warm 0.6
    lap is a slower local optimum than the one reached from the 0.5 lap (0.07 % slower, measured): the
    polish re-solves 0.6 from 0.5 and the file ends with that lap, faster by more than POLISH_REL_TOL than
    the lap the chain had stored (as the reporter saw it stored).  The cases it did not replace stay as the
    chains left them."""
    study = write_study(energy_grid([0.75, 0.6, 0.5]), name="polish", intervals=INTERVALS)
    chains = StoredLaps()
    run = run_study(study, tmp_path / "polish.h5", chain_cases=2, reporter=chains)
    before, after = chains.finished, by_id(run.summaries)
    assert sorted(before) == sorted(after) == ["e0.5", "e0.6", "e0.75"]
    assert all(s.status == "optimal" for s in [*before.values(), *after.values()])
    assert before["e0.6"].warm_start_from == "e0.75" and not before["e0.5"].warm_start_from  # two chains
    assert run.polished, "the boundary polish replaced nothing"
    for cid in run.polished:
        assert after[cid].lap_time_s < before[cid].lap_time_s * (1.0 - POLISH_REL_TOL), (
            cid, before[cid].lap_time_s, after[cid].lap_time_s)
        # The trajectory was replaced along with the figures, and it started from the other chain.
        assert results.load_solution(run.path, cid).lap_time_s == pytest.approx(after[cid].lap_time_s, rel=1e-12)
        assert after[cid].warm_start_from and after[cid].warm_start_from != before[cid].warm_start_from
    for cid in set(after) - set(run.polished):
        assert after[cid].lap_time_s == before[cid].lap_time_s, cid
        assert after[cid].warm_start_from == before[cid].warm_start_from, cid
