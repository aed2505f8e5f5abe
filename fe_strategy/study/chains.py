"""Chains of warm-started solves and the boundary polish, as jobs a backend runs in any process.

A chain solves its cases in turn, each warm-started from the nearest case solved before it (of the same
problem); the chains, and so every warm start, depend on the cases alone, never on how many workers
run them.  A polish job re-solves the cases beside a chain boundary warm from the other chain.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

from fe_strategy.data.cars import Car
from fe_strategy.data.track import Track
from fe_strategy.ocp.conditions import LapConditions, Phase
from fe_strategy.ocp.ipopt import request_stop
from fe_strategy.ocp.mesh import Mesh
from fe_strategy.ocp.problem import LapProblem
from fe_strategy.ocp.solution import LapSolution
from fe_strategy.study.warm_start import POWER_MISMATCH, case_distance, nearest_case, realised_fields

# Cases per chain: a long warm chain drifts into the local optimum it started in, and a fixed length keeps
# the results independent of the number of workers (decisions.md, "Warm-chain length").
CHAIN_CASES = 5
# A boundary re-solve replaces a stored case when faster by more than this fraction of its lap
# (decisions.md, "Boundary-polish threshold").
POLISH_REL_TOL = 1e-4


def default_problem_factory():
    return LapProblem




@dataclass
class CaseTask:
    case_id: str
    index: int
    fields: dict
    conditions: LapConditions
    problem_hash: str
    # ("study/case", solution): the same case solved in another study of the run (a batch), taken as this
    # task's result in its place in the chain instead of a solve.
    preset: tuple[str, Any] | None = None


@dataclass
class ProblemSpec:
    """What a worker needs to build one LapProblem."""

    track: Track
    car: Car
    mesh: Mesh
    phases: tuple[Phase, ...]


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
    solution: LapSolution | None = None   # None if the solve raised
    warm_start_from: str | None = None
    wall_s: float = 0.0
    copied_from: str | None = None          # the task's preset: not solved here


def _pick(pending: list[CaseTask], solved: list[tuple[str, str, dict]]) -> tuple[CaseTask, str | None]:
    """The pending task nearest to a solved case of its problem, and that case (None, a cold start, when that
    case has another power limit: the lap solve would decline it, decisions.md "Warm starts across power
    limits"); else the first, cold."""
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
    return best[2], (best[3] if best[0] < POWER_MISMATCH else None)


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


def independent_runs(chain: list[CaseTask], seeds: list[Seed]) -> list[list[CaseTask]]:
    """``chain`` cut where the rest of it solves as it would after the cases before: every later case in the
    same order and from the same warm start (the case after the cut starts cold in the chain too, e.g. the
    first at another power limit).  The runs can go to different workers (the reference laps at 200 and
    250 kW side by side) and give the chain's laps; the cut depends on the cases alone, never on the
    number of workers."""
    runs: list[list[CaseTask]] = []
    planned = solve_order(chain, seeds)
    while planned:
        cut = next((k for k in range(1, len(planned)) if solve_order([t for t, _ in planned[k:]], seeds)
                    == planned[k:]), None)
        if cut is None:
            runs.append([t for t, _ in planned])
            break
        runs.append([t for t, _ in planned[:cut]])
        planned = planned[cut:]
    return runs


class _CtrlC:
    """Whether Ctrl-C was pressed (or SIGTERM received) during this run.

    CasADi turns a KeyboardInterrupt inside IPOPT into the return status User_Requested_Stop, and the solve
    carries on (LapProblem falls back to its next stage), so the chain checks this flag after every solve
    and stops instead of storing an interrupted case as failed.
    """

    hit = False


_CTRL_C = _CtrlC()

# The signals that stop a run cleanly (the finished cases stored, "run the same command again to resume"),
# with the handler each has when nobody has set one: Ctrl-C, and SIGTERM, which a scheduler, CI or
# `timeout` sends at a time limit and which would otherwise end the process at once, without a word.
STOP_SIGNALS = {signal.SIGINT: signal.default_int_handler, signal.SIGTERM: signal.SIG_DFL}


@contextmanager
def watch_ctrl_c():
    """Within the block, Ctrl-C and SIGTERM set ``_CTRL_C.hit`` and raise KeyboardInterrupt.

    Only in the main thread, and only for a signal whose handler is still the default: a worker process
    (SIGINT ignored) or a host with its own handler keeps it.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    ours = [sig for sig, default in STOP_SIGNALS.items() if signal.getsignal(sig) is default]

    def handler(signum, frame):
        _CTRL_C.hit = True
        request_stop()          # the solve in progress stops at its current stage
        raise KeyboardInterrupt

    _CTRL_C.hit = False
    request_stop(False)
    previous = {sig: signal.signal(sig, handler) for sig in ours}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
        request_stop(False)


def _one_line(exc: BaseException) -> str:
    return " ".join(f"{type(exc).__name__}: {exc}".split())


# The LapProblems built in this process, by (factory, problem hash): the chains and polish jobs that one
# process runs (all of them, serially) share one build.  A few are kept (a long-lived Dask worker).
_PROBLEMS: OrderedDict = OrderedDict()
PROBLEMS_KEPT = 4


def forget_problems() -> None:
    """Drop the problems built in this process (a new run builds afresh: the factory or model may differ)."""
    _PROBLEMS.clear()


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
    factory = job.factory or default_problem_factory()
    solved: list[tuple[str, str, dict]] = [(s.case_id, s.problem_hash, s.fields) for s in job.seeds]
    solutions: dict[str, Any] = {s.case_id: s.solution for s in job.seeds}
    pending = sorted(job.tasks, key=lambda t: t.index)
    while pending:
        task, parent = _pick(pending, solved)
        pending.remove(task)
        yield ("started", task.case_id, parent)
        t0 = time.perf_counter()
        if task.preset is not None:
            where, solution = task.preset
            outcome = CaseOutcome(task.case_id, solution.stats.status, solution.stats.message, solution,
                                  copied_from=where)
            solved.append((task.case_id, task.problem_hash,
                           realised_fields(task.fields, solution.energy_kwh, solution.delta_t_k)))
            solutions[task.case_id] = solution
            yield ("finished", outcome)
            continue
        try:
            problem = _problem(factory, task.problem_hash, job.problems[task.problem_hash])
            if isinstance(problem, Exception):
                raise RuntimeError(f"the problem could not be built ({_one_line(problem)})")
            solution = problem.solve(task.conditions, warm_start=solutions.get(parent) if parent else None)
            if _CTRL_C.hit or solution.stats.user_stopped:
                raise KeyboardInterrupt  # Ctrl-C inside IPOPT: stop here, do not store this case
            stats = solution.stats
            # The NLP vectors travel with the outcome: the boundary polish warm-starts from them (decisions.md).
            outcome = CaseOutcome(task.case_id, stats.status, stats.message, solution,
                                  parent if stats.warm_started else None, time.perf_counter() - t0)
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
    than ``min_gain_rel`` (POLISH_REL_TOL for the boundary polish).  ``kind``: "polish" or "inclusion"
    (a re-solve from a case of tighter limits, which may have another power limit)."""

    tasks: list[CaseTask]
    incumbents_s: list[float]
    start_id: str
    start: LapSolution              # with its NLP vectors when solved in this run
    problems: dict[str, ProblemSpec]
    factory: Callable[..., Any] | None = None
    kind: str = "polish"
    min_gain_rel: float = POLISH_REL_TOL


def ok_outcome(outcome: CaseOutcome | None) -> bool:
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
        ok_after = [cid for cid in after if ok_outcome(outcomes.get(cid))]
        if not ok_after or ok_after[0] != after[0] or outcomes[after[0]].warm_start_from is not None:
            continue  # the head failed or was warm-started from the file: no cold start to check
        head = tasks[after[0]]
        cands = [(cid, realised_fields(tasks[cid].fields, outcomes[cid].solution.energy_kwh,
                                       outcomes[cid].solution.delta_t_k))
                 for cid in before if ok_outcome(outcomes.get(cid)) and tasks[cid].problem_hash == head.problem_hash]
        near = nearest_case(head.fields, cands)
        if near is None or case_distance(head.fields, dict(cands)[near]) >= POWER_MISMATCH:
            continue  # nothing of the same problem and power limit to start from
        walk_down = [tasks[cid] for cid in ok_after]
        back = [cid for cid in before if ok_outcome(outcomes.get(cid))]
        walk_up = [tasks[cid] for cid in reversed(back[:back.index(near) + 1])]
        for walk, start_id in ((walk_down, near), (walk_up, head.case_id)):
            jobs.append(PolishJob(walk, [outcomes[t.case_id].solution.lap_time_s for t in walk], start_id,
                                  outcomes[start_id].solution, {head.problem_hash: problems[head.problem_hash]},
                                  factory))
    return jobs


def run_polish(job: PolishJob) -> Iterator[tuple]:
    """Yields ``("polish_started", case_id, start_id)`` and ``("polished", CaseOutcome, improved)``."""
    factory = job.factory or default_problem_factory()
    problem_hash, spec = next(iter(job.problems.items()))
    problem = _problem(factory, problem_hash, spec)
    if isinstance(problem, Exception):
        return
    start, start_id = job.start, job.start_id
    for task, incumbent in zip(job.tasks, job.incumbents_s, strict=True):
        yield ("polish_started", task.case_id, start_id)
        t0 = time.perf_counter()
        try:
            across = {"any_power_limit": True} if job.kind == "inclusion" else {}
            solution = problem.solve(task.conditions, warm_start=start, cold_fallback=False, **across)
        except Exception:
            return  # a re-solve that raises changes nothing: the stored case stands
        if _CTRL_C.hit or solution.stats.user_stopped:
            raise KeyboardInterrupt
        stats = solution.stats
        improved = bool(stats.ok and stats.warm_started
                        and solution.lap_time_s < incumbent * (1.0 - job.min_gain_rel))
        yield ("polished", CaseOutcome(task.case_id, stats.status, stats.message, solution, start_id,
                                       time.perf_counter() - t0), improved)
        if not improved:
            return
        start, start_id = solution, task.case_id
