"""Solving a calibration's cases: one LapProblem per car, built once, every case warm from its last iterate.

A ``CaseSolver`` holds the LapProblems (one per car of the calibration; track and mesh are shared) and, per
case, the solution of its latest iterate, and of every point the task tagged.  Each solve of a case starts
from the solution of the tagged point the task names (``start_tag``), else from the latest (its first solve
is cold); a solve at a perturbed point (a finite difference) does not replace it.  The fit starts each point
from the best point so far and each finite difference from its own point (``fit.py``): the lap NLP has more
than one local optimum near a braking point, and a lap started from a rejected trial point can end in
another one, so that the same parameters give another cost (docs/logged-laps.md).  ``SerialSolver`` runs
the tasks in this process; ``PoolSolver`` runs them in N spawned processes, each with its own CaseSolver
that keeps its problems and iterates across calls: a case always goes to the same process.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from collections.abc import Callable, Sequence
from concurrent.futures import BrokenExecutor, ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fe_strategy.ocp.conditions import LapConditions
from fe_strategy.study.calibration.spec import LAP_QUANTITY_UNITS
from fe_strategy.study.calibration.speed_trace import model_speed_ms, model_trace

__all__ = ["PROBLEM_FACTORY", "CaseSolver", "PoolSolver", "SerialSolver", "SolveOutcome", "SolveTask", "outcome_of",
           "problem_factory"]

#: The LapProblem factory of a calibration when none is given (None: the study runner's, else LapProblem).
#: Tests set this (monkeypatch) to a fake with LapProblem's constructor and ``solve``.
PROBLEM_FACTORY: Callable[..., Any] | None = None


def problem_factory(given: Callable[..., Any] | None = None) -> Callable[..., Any]:
    """The factory to build LapProblems with: the one given, else this module's, the runner's, LapProblem."""
    from fe_strategy.study import runner

    if given is not None:
        return given
    if PROBLEM_FACTORY is not None:
        return PROBLEM_FACTORY
    if runner.PROBLEM_FACTORY is not None:
        return runner.PROBLEM_FACTORY
    from fe_strategy.ocp.problem import LapProblem

    return LapProblem


@dataclass(frozen=True)
class SolveTask:
    case_id: str
    car_key: str
    conditions: LapConditions
    sectors: tuple[tuple[float, float], ...] = ()
    keep: bool = True                 # the case's new iterate (later solves start from it); False: a perturbation
    speed_points: tuple[float, ...] = ()   # centreline distances of the case's speed-trace points, m
    tag: int | None = None            # with keep: the solution is also kept under this tag (a point of the fit)
    start_tag: int | None = None      # start from the solution kept under this tag (None, or not kept: the latest)


@dataclass
class SolveOutcome:
    case_id: str
    status: str
    message: str
    lap_time_s: float = float("nan")
    energy_kwh: float = float("nan")
    delta_t_k: float = float("nan")
    peak_heat_kw: float = float("nan")
    heat_propel_kj: float = float("nan")
    heat_regen_kj: float = float("nan")
    propel_kwh: float = float("nan")
    regen_kwh: float = float("nan")
    sector_times_s: tuple[float, ...] = ()
    speeds_ms: tuple[float, ...] = ()          # the lap's ground speed at the task's speed points, m/s
    trace_s_m: tuple[float, ...] = ()          # the lap's nodes, m, and its speed there, m/s (with speed points)
    trace_speed_ms: tuple[float, ...] = ()
    sensitivity: dict[str, float] = field(default_factory=dict)
    warm: bool = False                # started from a solution
    solve_s: float = 0.0

    @property
    def ok(self) -> bool:
        return self.status in ("optimal", "acceptable")

    def quantity(self, name: str, index: int | None = None) -> float:
        """A lap figure; a sector time or a speed-trace point by its index among the task's sectors or points."""
        if name == "sector_time_s":
            return self.sector_times_s[index]
        if name == "speed_trace":
            return self.speeds_ms[index]
        return getattr(self, name)


def sector_time_s(solution, s_start_m: float, s_end_m: float) -> float:
    """Time between two distances along the centreline, from the solution's t(s)."""
    s, t = np.asarray(solution["s"], dtype=float), np.asarray(solution["t"], dtype=float)
    return float(np.interp(s_end_m, s, t) - np.interp(s_start_m, s, t))


def outcome_of(task: SolveTask, solution, warm: bool, wall_s: float) -> SolveOutcome:
    """The figures a calibration reads from one solved lap (NaN where the solve failed)."""
    stats = solution.stats
    out = SolveOutcome(task.case_id, stats.status, stats.message, warm=warm, solve_s=wall_s)
    if not stats.ok:
        return out
    for name in LAP_QUANTITY_UNITS:
        try:
            setattr(out, name, float(getattr(solution, name)))
        except KeyError:   # a solution without that figure's channels (a synthetic one) leaves it NaN
            pass
    out.sector_times_s = tuple(sector_time_s(solution, a, b) for a, b in task.sectors)
    if task.speed_points:
        out.speeds_ms = tuple(float(v) for v in model_speed_ms(solution, task.speed_points))
        s, speed = model_trace(solution)
        out.trace_s_m, out.trace_speed_ms = tuple(s.tolist()), tuple(speed.tolist())
    out.sensitivity = {k: float(v) for k, v in (getattr(solution, "sensitivity", None) or {}).items()}
    return out


class CaseSolver:
    """The LapProblems of one calibration (built on first use) and every case's latest iterate."""

    def __init__(self, track, cars: dict[str, Any], mesh, factory: Callable[..., Any]):
        self.track, self.cars, self.mesh, self.factory = track, cars, mesh, factory
        self.problems: dict[str, Any] = {}
        self.iterates: dict[str, Any] = {}
        self.tagged: dict[tuple[str, int], Any] = {}

    def problem(self, car_key: str):
        if car_key not in self.problems:
            self.problems[car_key] = self.factory(self.track, self.cars[car_key], self.mesh, [])
        return self.problems[car_key]

    def solve(self, task: SolveTask) -> SolveOutcome:
        start = self.tagged.get((task.case_id, task.start_tag)) if task.start_tag is not None else None
        if start is None:
            start = self.iterates.get(task.case_id)
        t0 = time.perf_counter()
        try:
            solution = self.problem(task.car_key).solve(task.conditions, warm_start=start)
        except Exception as exc:  # a solver crash is a failed solve of this case, reported as such
            return SolveOutcome(task.case_id, "failed", f"the solve raised {type(exc).__name__}: {exc}",
                                warm=start is not None, solve_s=time.perf_counter() - t0)
        if task.keep and solution.stats.ok:
            self.iterates[task.case_id] = solution
            if task.tag is not None:
                self.tagged[(task.case_id, task.tag)] = solution
        return outcome_of(task, solution, start is not None, time.perf_counter() - t0)


class SerialSolver:
    """Every task in this process, in order."""

    workers = 1

    def __init__(self, track, cars, mesh, factory):
        self.solver = CaseSolver(track, cars, mesh, factory)

    def run(self, tasks: Sequence[SolveTask], worker_of: dict[str, int] | None = None) -> list[SolveOutcome]:
        return [self.solver.solve(t) for t in tasks]

    def close(self) -> None:
        pass


# The CaseSolver of a worker process (set by its initializer; it lives as long as the process).
_WORKER_SOLVER: CaseSolver | None = None


def _init_worker(track, cars, mesh, factory) -> None:
    global _WORKER_SOLVER
    _WORKER_SOLVER = CaseSolver(track, cars, mesh, factory)


def _solve_in_worker(task: SolveTask) -> SolveOutcome:
    assert _WORKER_SOLVER is not None, "worker not initialised"
    return _WORKER_SOLVER.solve(task)


class PoolSolver:
    """N spawned processes, one task queue each: a case always goes to the same process (``worker_of``), which
    keeps its LapProblems and iterates from call to call, and runs its tasks in the order given."""

    def __init__(self, workers: int, track, cars, mesh, factory):
        ctx = mp.get_context("spawn")  # no state inherited by fork, the same on every platform
        self.workers = int(workers)
        self.pools = [ProcessPoolExecutor(max_workers=1, mp_context=ctx, initializer=_init_worker,
                                          initargs=(track, cars, mesh, factory)) for _ in range(self.workers)]

    def run(self, tasks: Sequence[SolveTask], worker_of: dict[str, int] | None = None) -> list[SolveOutcome]:
        worker_of = worker_of or {}
        futures = [self.pools[worker_of.get(t.case_id, 0) % self.workers].submit(_solve_in_worker, t) for t in tasks]
        out = []
        for task, future in zip(tasks, futures, strict=True):
            try:
                out.append(future.result())
            except BrokenExecutor as exc:
                out.append(SolveOutcome(task.case_id, "failed", f"the worker process stopped ({exc})"))
        return out

    def close(self) -> None:
        for pool in self.pools:
            pool.shutdown(wait=True, cancel_futures=True)
