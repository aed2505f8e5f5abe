"""Solve a study: every case once per spec hash, warm-started from the nearest solved case, stored atomically.

    run = run_study("studies/reference.toml")          # results/reference.h5
    run.failed                                          # cases that are not results (status and message)

* A case whose spec hash is stored with status ``optimal`` is not solved again (unless ``force``): an
  interrupted study resumes where it stopped.  Every finished case is written at once (atomically), so
  Ctrl-C or a crash loses at most the case being solved.
* The LapProblem (the NLP) is built once per (track, car, mesh, phases) in each process and re-solved.
* Warm starts: each case starts from the *nearest* case already solved (``case_distance``): the same
  power limit first, then the smallest normalised distance in caps, SOC, temperatures and scales.  The
  order of solving is chosen so that every case has a near neighbour solved before it (Prim's order on
  that distance); the first case of a chain is solved cold unless the file has a solution to start from.
* Chains: that order is cut into chains of at most ``CHAIN_CASES`` consecutive cases; each chain starts
  cold (or from the file) and is solved by one process with its own LapProblem (``fe_strategy.parallel``);
  ``workers`` only says how many chains run at once.  The chains, and so every warm start, depend on the
  cases and nothing else, so serial, ``--workers N`` and Dask runs give the same results.
* Boundary polish: the lap OCP has local optima, and a chain's cold start can land on another one than
  the warm chain beside it.  After the chains, each chain's first case is re-solved warm from its nearest
  case in the chain before it, and that case from the chain's first case; a re-solve that is faster by
  more than ``POLISH_REL_TOL`` replaces the stored case and the polish walks on down that chain while it
  keeps improving.  A case keeps the fastest of its solves.  Only this process writes.

Tests inject a fake problem through ``problem_factory`` (or by setting ``PROBLEM_FACTORY``): any callable
``factory(track, car, mesh, phases)`` returning an object with ``solve(conditions, warm_start)``.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fe_strategy import results
from fe_strategy.errors import UserError
from fe_strategy.parallel import Backend, SerialBackend, WorkerLost, make_backend
from fe_strategy.spec import ResolvedStudy, load_study, resolve_study

__all__ = ["CHAIN_CASES", "CaseOutcome", "CaseTask", "ChainJob", "POLISH_REL_TOL", "PROBLEM_FACTORY", "PolishJob",
           "Reporter", "Seed", "StudyRun", "case_distance", "default_output", "nearest_case", "plan_chains",
           "plan_polish", "run_chain", "run_polish", "run_study", "solve_order"]

#: The LapProblem factory used when run_study is not given one; None: fe_strategy.ocp.problem.LapProblem.
#: Tests set this (monkeypatch) to a fake with the same constructor and ``solve``.
PROBLEM_FACTORY: Callable[..., Any] | None = None

# Warm-start distance: a different power limit is worse than any difference in the other fields.
POWER_MISMATCH = 1000.0
# ... and among different power limits, 1 per this many kW.
POWER_SCALE_KW = 50.0
# Differences of this size count as 1 in the normalised distance (about what changes a solution as
# much as the others do).
DISTANCE_SCALES = {"energy_cap_kwh": 0.5, "delta_t_cap_k": 1.0, "soc0": 0.5, "t_batt0_c": 10.0, "t_ambient_c": 10.0,
                   "resistance_scale": 0.5, "cooling_scale": 1.0, "lap_time_max_s": 5.0}
# A cap present in one case and absent (no cap) in the other.
NONE_VS_VALUE = 1.0
# Cases per chain.  A long warm chain drifts into the local optimum it started in (measured at Marrakesh:
# a chain from 2.1 kWh down to 1.2 kWh ended 0.8 % slower at 1.2 kWh than a chain started cold at 1.6 kWh),
# and a fixed length keeps the chains, hence the results, independent of the number of workers.  Five
# makes a 10-point sweep two chains: both cores busy, one extra cold start.
CHAIN_CASES = 5
# A boundary re-solve replaces a stored case when its lap is faster by more than this fraction (about
# 7 ms on a 74 s lap: above the solver's tolerance, below the 0.05 % that local optima differ by).
POLISH_REL_TOL = 1e-4


def default_problem_factory():
    from fe_strategy.ocp.problem import LapProblem

    return LapProblem


# ---------------------------------------------------------------------------------------------------
# Nearest case


def _number(value) -> float | None:
    if value is None or isinstance(value, bool):
        return None
    try:
        value = float(value)
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


# A cap counts as binding when the solution used it to within this (absolute, or relative to the cap).
BINDING_TOL = {"energy_cap_kwh": 0.005, "delta_t_cap_k": 0.01}
BINDING_TOL_REL = 0.01
# Keys of what a solved case actually reached, added to its fields for the distance.
REALISED = {"energy_cap_kwh": "energy_kwh", "delta_t_cap_k": "delta_t_k"}


def _cap_distance(key: str, target, cand, realised) -> float:
    """Distance in one cap between a target case and a candidate, using what the candidate reached.

    A candidate whose cap did not bind (or that had none) is the unconstrained solution as far as this
    cap goes: it is at distance 0 from any target cap it satisfies and from no cap.  Otherwise the
    target cap is compared with what the candidate used (its cap, where it binds).
    """
    scale = DISTANCE_SCALES[key]
    t, c, r = _number(target), _number(cand), _number(realised)
    if r is None:  # not solved yet (planning): compare the caps themselves
        if t is None and c is None:
            return 0.0
        if t is None or c is None:
            return NONE_VS_VALUE
        return abs(t - c) / scale
    binding = c is not None and r >= c - max(BINDING_TOL[key], BINDING_TOL_REL * abs(c))
    if not binding and (t is None or r <= t):
        return 0.0
    if t is None:
        return NONE_VS_VALUE
    return abs(t - r) / scale


def case_distance(a: dict, b: dict) -> float:
    """Warm-start distance from case ``a`` (to solve) to case ``b`` (a candidate; 0: the same conditions).

    A different power limit adds POWER_MISMATCH (so the same power limit always comes first) plus 1 per
    POWER_SCALE_KW.  The caps compare with what ``b`` reached when it is solved (``energy_kwh`` and
    ``delta_t_k`` among its fields; see ``_cap_distance``); every other field adds its difference over
    DISTANCE_SCALES; the terms add in quadrature.
    """
    pa, pb = _number(a.get("power_limit_kw")), _number(b.get("power_limit_kw"))
    far = 0.0
    if pa is None or pb is None or abs(pa - pb) > 1e-9:
        far = POWER_MISMATCH + (abs(pa - pb) / POWER_SCALE_KW if pa is not None and pb is not None else 0.0)
    sq = 0.0
    for key, scale in DISTANCE_SCALES.items():
        if key in REALISED:
            sq += _cap_distance(key, a.get(key), b.get(key), b.get(REALISED[key])) ** 2
            continue
        va, vb = _number(a.get(key)), _number(b.get(key))
        if va is None and vb is None:
            continue
        if va is None or vb is None:
            sq += NONE_VS_VALUE**2
        else:
            sq += ((va - vb) / scale) ** 2
    return far + math.sqrt(sq)


def realised_fields(fields_: dict, energy_kwh: float, delta_t_k: float) -> dict:
    """A solved case's fields with what it reached (for case_distance)."""
    return {**fields_, "energy_kwh": energy_kwh, "delta_t_k": delta_t_k}


def nearest_case(target: dict, candidates: Iterable[tuple[str, dict]]) -> str | None:
    """Id of the candidate (id, fields) nearest to ``target`` (the first of equals), or None."""
    best, best_d = None, math.inf
    for case_id, fields_ in candidates:
        d = case_distance(target, fields_)
        if d < best_d - 1e-12:
            best, best_d = case_id, d
    return best


# ---------------------------------------------------------------------------------------------------
# Jobs and chains


@dataclass
class CaseTask:
    case_id: str
    index: int
    fields: dict
    conditions: Any                 # LapConditions
    problem_hash: str


@dataclass
class ProblemSpec:
    """What a worker needs to build one LapProblem."""

    track: Any
    car: Any
    mesh: Any
    phases: tuple


@dataclass
class Seed:
    """A solution already in the results file, usable as a warm start."""

    case_id: str
    problem_hash: str
    fields: dict
    solution: Any


@dataclass
class ChainJob:
    tasks: list[CaseTask]
    problems: dict[str, ProblemSpec]
    seeds: list[Seed] = field(default_factory=list)
    factory: Callable[..., Any] | None = None


@dataclass
class CaseOutcome:
    case_id: str
    status: str
    message: str
    solution: Any = None            # LapSolution without its NLP vectors, or None if the solve raised
    warm_start_from: str | None = None
    wall_s: float = 0.0


def _pick(pending: list[CaseTask], solved: list[tuple[str, str, dict]]) -> tuple[CaseTask, str | None]:
    """The pending task nearest to a solved case of its problem, and that case; else the first, cold."""
    best: tuple[float, int, CaseTask, str | None] | None = None
    for pos, task in enumerate(pending):
        cands = [(cid, f) for cid, ph, f in solved if ph == task.problem_hash]
        parent = nearest_case(task.fields, cands)
        if parent is None:
            continue
        d = case_distance(task.fields, dict(cands)[parent])
        if best is None or d < best[0] - 1e-12:
            best = (d, pos, task, parent)
    if best is None:
        return pending[0], None
    return best[2], best[3]


def solve_order(tasks: list[CaseTask], seeds: list[Seed] = ()) -> list[tuple[CaseTask, str | None]]:
    """The order a chain solves ``tasks`` in, with each task's warm start, if every solve succeeds."""
    pending = sorted(tasks, key=lambda t: t.index)
    solved = [(s.case_id, s.problem_hash, s.fields) for s in seeds]
    out = []
    while pending:
        task, parent = _pick(pending, solved)
        pending.remove(task)
        out.append((task, parent))
        solved.append((task.case_id, task.problem_hash, task.fields))
    return out


def plan_chains(tasks: list[CaseTask], seeds: list[Seed], chain_cases: int = CHAIN_CASES) -> list[list[CaseTask]]:
    """Split the tasks into chains of at most ``chain_cases``: contiguous, near-equal stretches of the
    solve order (neighbours in it are near each other, so each chain stays warm-startable).  The split
    depends on the tasks and seeds only, never on how many workers run the chains."""
    if chain_cases < 1:
        raise ValueError("chain_cases must be >= 1")
    order = [t for t, _ in solve_order(tasks, seeds)]
    n = max(1, math.ceil(len(order) / chain_cases))
    size, extra = divmod(len(order), n)
    chains, start = [], 0
    for k in range(n):
        stop = start + size + (1 if k < extra else 0)
        chains.append(order[start:stop])
        start = stop
    return [c for c in chains if c]


class _CtrlC:
    """Whether Ctrl-C was pressed during this run.

    CasADi turns a KeyboardInterrupt inside IPOPT into the return status User_Requested_Stop, and the solve
    carries on (LapProblem falls back to its next stage), so the chain checks this flag after every solve
    and stops instead of storing an interrupted case as failed.
    """

    hit = False


_CTRL_C = _CtrlC()
USER_STOP = "User_Requested_Stop"


@contextmanager
def _watch_ctrl_c():
    if threading.current_thread() is not threading.main_thread() or \
            signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        yield  # a worker process (SIGINT ignored) or a host with its own handler: leave it alone
        return

    def handler(signum, frame):
        _CTRL_C.hit = True
        raise KeyboardInterrupt

    _CTRL_C.hit = False
    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _user_stopped(solution) -> bool:
    stats = getattr(solution, "stats", None)
    stages = getattr(stats, "stages", None) or []
    return getattr(stats, "ipopt_status", "") == USER_STOP or any(
        isinstance(st, dict) and st.get("ipopt_status") == USER_STOP for st in stages)


def _warm_start_used(stats) -> bool:
    """False when the result came from the cold homotopy (LapProblem may decline or abandon a warm start:
    its stages then include the quasi-static stage), so the record does not claim a warm start."""
    stages = getattr(stats, "stages", None) or []
    return not any(isinstance(st, dict) and st.get("stage") == "quasi_static" for st in stages)


def _one_line(exc: BaseException) -> str:
    return " ".join(f"{type(exc).__name__}: {exc}".split())


# The LapProblems built in this process, by (factory, problem hash): the chains and polish jobs that one
# process runs (all of them, serially) share one build.  A few are kept (a long-lived Dask worker).
_PROBLEMS: OrderedDict = OrderedDict()
PROBLEMS_KEPT = 4


def _problem(factory, problem_hash: str, spec: ProblemSpec):
    """The problem of ``problem_hash``, built on first use in this process (or the exception its build
    raised: every case of that problem then fails with the same message)."""
    key = (factory, problem_hash)
    if key in _PROBLEMS:
        _PROBLEMS.move_to_end(key)
        return _PROBLEMS[key]
    try:
        problem = factory(spec.track, spec.car, spec.mesh, list(spec.phases))
    except Exception as exc:
        problem = exc
    _PROBLEMS[key] = problem
    while len(_PROBLEMS) > PROBLEMS_KEPT:
        _PROBLEMS.popitem(last=False)
    return problem


def run_chain(job: ChainJob) -> Iterator[tuple]:
    """Solve a chain's tasks, each from the nearest ok solution so far (of the same problem).

    Yields ``("started", case_id, warm_start_from)`` and ``("finished", CaseOutcome)``.  A solve that
    raises is a failed case; KeyboardInterrupt stops the chain.
    """
    factory = job.factory or PROBLEM_FACTORY or default_problem_factory()
    solved: list[tuple[str, str, dict]] = [(s.case_id, s.problem_hash, s.fields) for s in job.seeds]
    solutions: dict[str, Any] = {s.case_id: s.solution for s in job.seeds}
    pending = sorted(job.tasks, key=lambda t: t.index)
    while pending:
        task, parent = _pick(pending, solved)
        pending.remove(task)
        yield ("started", task.case_id, parent)
        t0 = time.perf_counter()
        try:
            problem = _problem(factory, task.problem_hash, job.problems[task.problem_hash])
            if isinstance(problem, Exception):
                raise RuntimeError(f"the problem could not be built ({_one_line(problem)})")
            solution = problem.solve(task.conditions, warm_start=solutions.get(parent) if parent else None)
            if _CTRL_C.hit or _user_stopped(solution):
                raise KeyboardInterrupt  # Ctrl-C inside IPOPT: stop here, do not store this case
            stats = solution.stats
            # The NLP vectors travel with the outcome (about 0.2 MB): the boundary polish warm-starts from them.
            outcome = CaseOutcome(task.case_id, stats.status, stats.message, solution,
                                  parent if _warm_start_used(stats) else None, time.perf_counter() - t0)
            if stats.ok:
                reached = realised_fields(task.fields, solution.energy_kwh, solution.delta_t_k)
                solved.append((task.case_id, task.problem_hash, reached))
                solutions[task.case_id] = solution
        except Exception as exc:
            outcome = CaseOutcome(task.case_id, "failed", f"the solve raised {_one_line(exc)}", None, parent,
                                  time.perf_counter() - t0)
        yield ("finished", outcome)


# ---------------------------------------------------------------------------------------------------
# Boundary polish


@dataclass
class PolishJob:
    """Re-solve ``tasks`` in turn: the first warm from ``start`` (case ``start_id``), each next one from
    the last improvement, for as long as each beats its incumbent lap time (``incumbents_s``) by more
    than POLISH_REL_TOL."""

    tasks: list[CaseTask]
    incumbents_s: list[float]
    start_id: str
    start: Any                      # LapSolution with its NLP vectors
    problems: dict[str, ProblemSpec]
    factory: Callable[..., Any] | None = None


def _ok_outcome(outcome: CaseOutcome | None) -> bool:
    return (outcome is not None and outcome.solution is not None and outcome.status in ("optimal", "acceptable")
            and math.isfinite(getattr(outcome.solution, "lap_time_s", math.nan)))


def plan_polish(chains: list[list[str]], outcomes: dict[str, CaseOutcome], tasks: dict[str, CaseTask],
                problems: dict[str, ProblemSpec], factory=None) -> list[PolishJob]:
    """Two polish jobs per chain boundary whose later chain started cold: that chain re-solved from its
    head on, starting from the head's nearest case in the chain before; and the chain before, walked back
    from that case, starting from the head.  ``chains``: the case ids of each chain in the order they
    were solved."""
    jobs: list[PolishJob] = []
    for before, after in zip(chains, chains[1:], strict=False):
        ok_after = [cid for cid in after if _ok_outcome(outcomes.get(cid))]
        if not ok_after or ok_after[0] != after[0] or outcomes[after[0]].warm_start_from is not None:
            continue  # the head failed or was warm-started from the file: no cold start to check
        head = tasks[after[0]]
        cands = [(cid, realised_fields(tasks[cid].fields, outcomes[cid].solution.energy_kwh,
                                       outcomes[cid].solution.delta_t_k))
                 for cid in before if _ok_outcome(outcomes.get(cid)) and tasks[cid].problem_hash == head.problem_hash]
        near = nearest_case(head.fields, cands)
        if near is None or case_distance(head.fields, dict(cands)[near]) >= POWER_MISMATCH:
            continue  # nothing of the same problem and power limit to start from
        walk_down = [tasks[cid] for cid in ok_after]
        back = [cid for cid in before if _ok_outcome(outcomes.get(cid))]
        walk_up = [tasks[cid] for cid in reversed(back[:back.index(near) + 1])]
        for walk, start_id in ((walk_down, near), (walk_up, head.case_id)):
            jobs.append(PolishJob(walk, [outcomes[t.case_id].solution.lap_time_s for t in walk], start_id,
                                  outcomes[start_id].solution, {head.problem_hash: problems[head.problem_hash]},
                                  factory))
    return jobs


def run_polish(job: PolishJob) -> Iterator[tuple]:
    """Yields ``("polish_started", case_id, start_id)`` and ``("polished", CaseOutcome, improved)``."""
    factory = job.factory or PROBLEM_FACTORY or default_problem_factory()
    problem_hash, spec = next(iter(job.problems.items()))
    problem = _problem(factory, problem_hash, spec)
    if isinstance(problem, Exception):
        return
    start, start_id = job.start, job.start_id
    for task, incumbent in zip(job.tasks, job.incumbents_s, strict=True):
        yield ("polish_started", task.case_id, start_id)
        t0 = time.perf_counter()
        try:
            solution = problem.solve(task.conditions, warm_start=start, cold_fallback=False)
        except Exception:
            return  # a polish re-solve that raises changes nothing: the stored case stands
        if _CTRL_C.hit or _user_stopped(solution):
            raise KeyboardInterrupt
        stats = solution.stats
        improved = bool(stats.ok and _warm_start_used(stats)
                        and solution.lap_time_s < incumbent * (1.0 - POLISH_REL_TOL))
        yield ("polished", CaseOutcome(task.case_id, stats.status, stats.message, solution, start_id,
                                       time.perf_counter() - t0), improved)
        if not improved:
            return
        start, start_id = solution, task.case_id


# ---------------------------------------------------------------------------------------------------
# Reporting


class Reporter:
    """Progress callbacks of run_study (all no-ops here; the CLI shows a rich progress bar)."""

    def begin(self, study: ResolvedStudy, todo: list[str], reused: list[str], out: Path) -> None:
        pass

    def case_started(self, case_id: str, warm_start_from: str | None) -> None:
        pass

    def case_finished(self, summary: results.CaseSummary) -> None:
        pass

    def polish_started(self, case_id: str, warm_start_from: str) -> None:
        pass

    def case_polished(self, case_id: str, lap_time_s: float | None, previous_lap_time_s: float,
                      improved: bool) -> None:
        """A boundary re-solve finished: its lap time (None: it did not converge), the stored one, and
        whether it replaced the stored case."""

    def end(self) -> None:
        pass


@dataclass
class StudyRun:
    path: Path
    study: ResolvedStudy
    summaries: list[results.CaseSummary]      # the study's cases, in study order, as stored
    solved: list[str]                          # solved in this run, in the order they finished
    reused: list[str]                          # already in the file with the same spec hash, optimal
    other_cases: list[str]                     # in the file but not in this study
    polished: list[str] = field(default_factory=list)   # replaced by a faster boundary re-solve

    @property
    def failed(self) -> list[results.CaseSummary]:
        return [s for s in self.summaries if not s.ok]


def default_output(study: ResolvedStudy, mesh_intervals: int | None = None) -> Path:
    """results/<study name>.h5; with --mesh-intervals K, results/<name>_k<K>.h5 (a quick run never
    overwrites the study's full-accuracy results)."""
    suffix = f"_k{mesh_intervals}" if mesh_intervals is not None else ""
    return Path("results") / f"{study.name}{suffix}.h5"


def run_study(study: ResolvedStudy | str | Path, out: str | Path | None = None, *, force: bool = False,
              workers: int = 1, mesh_intervals: int | None = None, problem_factory: Callable[..., Any] | None = None,
              reporter: Reporter | None = None, backend: Backend | None = None, chain_cases: int | None = None,
              polish: bool = True) -> StudyRun:
    """Solve every case of a study that is not already in ``out``; returns what is stored afterwards.

    ``workers``: chains solved at once (the chains themselves never depend on it); ``chain_cases``:
    cases per chain (default CHAIN_CASES); ``polish``: re-solve at the chain boundaries (see the module
    docstring)."""
    if not isinstance(study, ResolvedStudy):
        path = Path(study)
        study = resolve_study(load_study(path), path, mesh_intervals)
    elif mesh_intervals is not None:
        raise ValueError("mesh_intervals applies when run_study resolves the study itself")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise UserError(f"--workers: {workers!r} is not allowed; give a whole number >= 1")
    out = Path(out) if out is not None else default_output(study, study.mesh_intervals_override)
    results.check_results_file(out, must_exist=False)  # a foreign file: stop before solving anything
    reporter = reporter or Reporter()
    factory = problem_factory or PROBLEM_FACTORY or default_problem_factory()

    track_fp = results.track_fingerprint(study.track, study.track_ref)
    specs, hashes, problems, tasks = {}, {}, {}, {}
    for case in study.cases:
        ph = results.problem_hash(track_fp, case.car, study.mesh, case.phases)
        specs[case.case_id] = results.case_spec(case, study, track_fp)
        hashes[case.case_id] = results.spec_hash(case, study, track_fp)
        problems.setdefault(ph, ProblemSpec(study.track, case.car, study.mesh, case.phases))
        tasks[case.case_id] = CaseTask(case.case_id, case.index, dict(case.fields), case.conditions, ph)

    stored = {s.case_id: s for s in results.read_summaries(out)} if out.exists() else {}
    todo, reused = [], []
    for case in study.cases:
        s = stored.get(case.case_id)
        if not force and s is not None and s.spec_hash == hashes[case.case_id] and s.status in results.FINAL_STATUSES:
            reused.append(case.case_id)
        else:
            todo.append(tasks[case.case_id])
    other = [cid for cid in stored if cid not in specs]

    # Warm starts from the file: its results of the same problems (not with --force: then nothing old is
    # trusted, not even as a starting point).
    seeds: list[Seed] = []
    if not force and todo:
        wanted = {t.problem_hash for t in todo}
        for s in stored.values():
            if s.ok and s.has_trajectory and s.problem_hash in wanted:
                fields_ = realised_fields({k: s.spec.get(k) for k in tasks[todo[0].case_id].fields}, s.energy_kwh,
                                          s.delta_t_k)
                seeds.append(Seed(s.case_id, s.problem_hash, fields_, results.load_solution(out, s.case_id)))

    _PROBLEMS.clear()  # a new run builds afresh (the factory or the model may have changed)
    reporter.begin(study, [t.case_id for t in todo], reused, out)
    solved: list[str] = []
    polished: list[str] = []
    try:
        if todo:
            chains = plan_chains(todo, seeds, CHAIN_CASES if chain_cases is None else chain_cases)
            jobs = [ChainJob(chain, {t.problem_hash: problems[t.problem_hash] for t in chain}, seeds, factory)
                    for chain in chains]
            if backend is None:
                backend = SerialBackend() if len(jobs) == 1 or workers == 1 else make_backend(min(workers, len(jobs)))
            with _watch_ctrl_c():
                outcomes, order = _collect(backend, jobs, out, study, specs, hashes, tasks, reporter)
                solved = [cid for ids in order for cid in ids]
                if polish:
                    polish_jobs = plan_polish(order, outcomes, tasks, problems, factory)
                    if polish_jobs:
                        polished = _collect_polish(backend, polish_jobs, outcomes, out, study, specs, hashes, tasks,
                                                   reporter)
    finally:
        reporter.end()
    summaries = results.read_summaries(out, [c.case_id for c in study.cases])
    return StudyRun(out, study, summaries, solved, reused, other, polished)


def _finish(events):
    close = getattr(events, "close", None)
    if close is not None:
        close()  # a process backend stops its workers


def _collect(backend: Backend, jobs: list[ChainJob], out: Path, study: ResolvedStudy, specs, hashes, tasks,
             reporter: Reporter) -> tuple[dict[str, CaseOutcome], list[list[str]]]:
    """Run the chains on the backend and store every case as it finishes; returns the outcomes and, per
    chain, the ids in the order they finished."""
    outcomes: dict[str, CaseOutcome] = {}
    order: list[list[str]] = [[] for _ in jobs]

    def store(job_index: int, outcome: CaseOutcome) -> None:
        _store(out, study, outcome, specs, hashes, tasks)
        outcomes[outcome.case_id] = outcome
        order[job_index].append(outcome.case_id)
        reporter.case_finished(results.read_summary(out, outcome.case_id))

    events = backend.run(jobs, run_chain)
    try:
        for job_index, event in events:
            if isinstance(event, WorkerLost):
                for t in jobs[job_index].tasks:
                    if t.case_id not in outcomes:
                        store(job_index, CaseOutcome(t.case_id, "failed", event.message))
            elif event[0] == "started":
                reporter.case_started(event[1], event[2])
            elif event[0] == "finished":
                store(job_index, event[1])
    finally:
        _finish(events)
    return outcomes, order


def _collect_polish(backend: Backend, jobs: list[PolishJob], outcomes: dict[str, CaseOutcome], out: Path,
                    study: ResolvedStudy, specs, hashes, tasks, reporter: Reporter) -> list[str]:
    """Run the polish jobs; a re-solve faster than everything stored for its case replaces it (so the
    result does not depend on the order the jobs finish in).  Returns the replaced ids."""
    best_s = {cid: o.solution.lap_time_s for cid, o in outcomes.items() if _ok_outcome(o)}
    replaced: list[str] = []
    events = backend.run(jobs, run_polish)
    try:
        for _, event in events:
            if isinstance(event, WorkerLost):
                continue  # a lost polish job changes nothing
            if event[0] == "polish_started":
                reporter.polish_started(event[1], event[2])
                continue
            outcome, improved = event[1], event[2]
            lap = outcome.solution.lap_time_s if _ok_outcome(outcome) else None
            previous = best_s[outcome.case_id]
            better = improved and lap is not None and lap < previous
            if better:
                _store(out, study, outcome, specs, hashes, tasks)
                best_s[outcome.case_id] = lap
                if outcome.case_id not in replaced:
                    replaced.append(outcome.case_id)
            reporter.case_polished(outcome.case_id, lap, previous, better)
    finally:
        _finish(events)
    return replaced


def _store(out: Path, study: ResolvedStudy, outcome: CaseOutcome, specs, hashes, tasks) -> None:
    task = tasks[outcome.case_id]
    results.write_case(out, outcome.case_id, spec=specs[outcome.case_id], spec_hash=hashes[outcome.case_id],
                       problem_hash=task.problem_hash, solution=outcome.solution, status=outcome.status,
                       message=outcome.message, index=task.index, warm_start_from=outcome.warm_start_from,
                       study_name=study.name)
