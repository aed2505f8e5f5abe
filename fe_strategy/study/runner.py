"""Solve a study: every case once per spec hash, warm-started from the nearest solved case, stored atomically.

    run = run_study("studies/reference.toml")          # results/reference.h5
    run.failed                                          # cases that are not results (status and message)

* A case whose spec hash is stored with status ``optimal`` is not solved again (unless ``force``): an
  interrupted study resumes where it stopped.  Every finished case is written at once (atomically), so
  Ctrl-C or a crash loses at most the case being solved.
* The LapProblem (the NLP) is built once per (track, car, mesh, phases) in each process and re-solved.
* Warm starts: each case starts from the *nearest* case already solved (``case_distance``): the same
  power limit first, then the smallest normalised distance in caps, SOC, temperatures and scales; a case
  whose nearest has another power limit starts cold (the lap solve would decline that start).  The
  order of solving is chosen so that every case has a near neighbour solved before it (Prim's order on
  that distance); the first case of a chain is solved cold unless the file has a solution to start from.
* Chains: that order is cut into chains of at most ``CHAIN_CASES`` consecutive cases; each chain starts
  cold (or from the file) and is solved by one process, which may have built its LapProblem for an earlier
  job (``fe_strategy.study.parallel``: a pool of workers); ``workers`` only says how many chains run at
  once.  The chains, and so every warm start, depend on the cases and nothing else, so serial,
  ``--workers N`` and Dask runs give the same results.  A chain whose later cases would start cold anyway
  (another power limit, nothing of their problem before them) is run as independent runs
  (``independent_runs``), which workers may take side by side.
* Boundary polish: the lap OCP has local optima, and a chain's cold start can land on another one than
  the warm chain beside it.  After the chains, each chain's first case is re-solved warm from its nearest
  case in the chain before it, and that case from the chain's first case; a re-solve that is faster by
  more than ``POLISH_REL_TOL`` replaces the stored case and the polish walks on down that chain while it
  keeps improving.  A case keeps the fastest of its solves.  Only this process writes.

Tests inject a fake problem through ``problem_factory`` (or by setting ``PROBLEM_FACTORY``): any callable
``factory(track, car, mesh, phases)`` returning an object with ``solve(conditions, warm_start)``.
"""

from __future__ import annotations

import contextvars
import functools
import queue
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fe_strategy.errors import OptionError
from fe_strategy.study import store as results
from fe_strategy.study.chains import (
    CHAIN_CASES,
    CaseOutcome,
    CaseTask,
    ChainJob,
    PolishJob,
    ProblemSpec,
    Seed,
    default_problem_factory,
    forget_problems,
    independent_runs,
    ok_outcome,
    plan_chains,
    plan_polish,
    run_chain,
    run_polish,
    watch_ctrl_c,
)
from fe_strategy.study.inclusion import violations
from fe_strategy.study.parallel import POLL_S, Backend, SerialBackend, WorkerLost, make_backend
from fe_strategy.study.spec import ResolvedStudy, load_study, resolve_study
from fe_strategy.study.warm_start import realised_fields

__all__ = ["PROBLEM_FACTORY", "Reporter", "StudyRun", "default_output", "run_study"]

#: The LapProblem factory used when run_study is not given one; None: fe_strategy.ocp.problem.LapProblem.
#: Tests set this (monkeypatch) to a fake with the same constructor and ``solve``.
PROBLEM_FACTORY: Callable[..., Any] | None = None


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

    def resolve_started(self, case_id: str, warm_start_from: str, kind: str) -> None:
        """A re-solve of a stored case began: ``kind`` "polish" (a chain boundary) or "inclusion" (from a
        case of tighter limits that was faster)."""

    def case_resolved(self, case_id: str, lap_time_s: float | None, previous_lap_time_s: float,
                      improved: bool, kind: str, warm_start_from: str) -> None:
        """A re-solve finished: its lap time (None: it did not converge), the stored one, and whether it
        replaced the stored case."""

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
    included: list[str] = field(default_factory=list)   # replaced by a faster re-solve from tighter limits
    copied: list[str] = field(default_factory=list)     # taken from ``copies`` in this run, not solved
    # The solutions of this run's results, NLP vectors included (case id -> LapSolution): what a later
    # study of a batch copies for the same case and warm-starts from.
    solutions: dict[str, Any] = field(default_factory=dict)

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
              polish: bool = True, inclusion: bool = True,
              copies: dict[str, tuple[str, Any] | Callable[[], tuple[str, Any] | None]] | None = None) -> StudyRun:
    """Solve every case of a study that is not already in ``out``; returns what is stored afterwards.

    ``workers``: chains solved at once (the chains themselves never depend on it); ``chain_cases``:
    cases per chain (default CHAIN_CASES); ``polish``: re-solve at the chain boundaries; ``inclusion``:
    re-solve every case slower than a case of tighter limits from it (``fe_strategy.study.inclusion``);
    ``copies``: case id -> ("study/case", solution) for cases of this study already solved in this run
    elsewhere (a batch's earlier study, the same spec hash), or a function that waits for and returns that
    (or None: then the case is solved here): each is taken as the case's result in its place in the chain
    instead of solving it, so the chains and their starts are those of a study that solves it
    (``CaseTask.preset``); a chain whose copy is still to come starts once it has come."""
    if not isinstance(study, ResolvedStudy):
        path = Path(study)
        study = resolve_study(load_study(path), path, mesh_intervals)
    elif mesh_intervals is not None:
        raise ValueError("mesh_intervals applies when run_study resolves the study itself")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise OptionError("workers", f"{{option}}: {workers!r} is not allowed; give a whole number >= 1")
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

    pending_copies = {}      # case id -> the function that gives its copy once its source is solved
    for cid, copy in (copies or {}).items():
        if cid not in tasks:
            continue
        if callable(copy):
            pending_copies[cid] = copy
        elif copy[1].stats.ok:
            tasks[cid].preset = copy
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

    forget_problems()
    reporter.begin(study, [t.case_id for t in todo], reused, out)
    store = _Store(out, study, specs, hashes, tasks,
                   {cid: stored[cid].resolves for cid in reused if stored[cid].resolves})
    solved: list[str] = []
    polished: list[str] = []
    included: list[str] = []
    best: dict[str, tuple[float, Any]] = {cid: (stored[cid].lap_time_s, None) for cid in reused if stored[cid].ok}
    owned = None        # a backend made here is closed here; one passed in belongs to the caller
    try:
        with watch_ctrl_c():
            outcomes: dict[str, CaseOutcome] = {}
            if todo:
                chains = plan_chains(todo, seeds, CHAIN_CASES if chain_cases is None else chain_cases)
                # Each chain's independent runs are jobs of their own (side by side with --workers); the
                # polish sees the chains as planned.
                runs = [(c, run) for c, chain in enumerate(chains) for run in independent_runs(chain, seeds)]
                jobs = [ChainJob(run, {t.problem_hash: problems[t.problem_hash] for t in run}, seeds, factory)
                        for _, run in runs]
                if backend is None:
                    backend = owned = SerialBackend() if len(jobs) == 1 or workers == 1 else \
                        make_backend(min(workers, len(jobs)))
                # A chain with a copy still to come waits for it; the others start now.
                deferred = {k: [tasks[t.case_id] for t in job.tasks if t.case_id in pending_copies]
                            for k, job in enumerate(jobs)}
                deferred = {k: functools.partial(_take_copies, found, pending_copies)
                            for k, found in deferred.items() if found}
                outcomes, run_order = _collect(backend, jobs, store, reporter, deferred)
                order: list[list[str]] = [[] for _ in chains]
                for (c, _), ids in zip(runs, run_order, strict=True):
                    order[c].extend(ids)
                solved = [cid for ids in order for cid in ids]
                best.update(_best_laps(outcomes))
                if polish:
                    polish_jobs = plan_polish(order, outcomes, tasks, problems, factory)
                    if polish_jobs:
                        # ``best`` follows the polish, so a later re-solve must beat the polished lap.
                        polished = _collect_polish(backend, polish_jobs, best, store, reporter)
            if inclusion:
                included = _enforce_inclusion(backend or SerialBackend(), best, store, tasks, problems, factory,
                                              reporter)
    finally:
        if owned is not None:
            owned.close()
        reporter.end()
    summaries = results.read_summaries(out, [c.case_id for c in study.cases])
    solutions = {cid: solution for cid, (_, solution) in best.items() if solution is not None}
    # Copied in this run and stored as such (a faster polish re-solve may have replaced a copy).
    copied = [s.case_id for s in summaries if s.copied_from and s.case_id in solved]
    return StudyRun(out, study, summaries, [c for c in solved if c not in copied], reused, other, polished,
                    included, copied, solutions)


def _finish(events):
    close = getattr(events, "close", None)
    if close is not None:
        close()  # a run stopped before its end stops its workers (a finished one leaves the pool as it is)


def problems_of(job: ChainJob | PolishJob) -> set:
    """The LapProblems a job builds in its worker (``chains._problem``'s keys): a worker that has run it can
    re-solve them in a later job without building them again."""
    return {(job.factory, ph) for ph in job.problems}


def _take_copies(found: list[CaseTask], pending: dict[str, Callable]) -> None:
    """Wait for each copy of ``found`` and set it as its task's preset (none when its source has none: then
    the case is solved here)."""
    for task in found:
        copy = pending[task.case_id]()
        if copy is not None and copy[1].stats.ok:
            task.preset = copy


def _runs(backend: Backend, jobs: list, chain_fn, deferred: dict[int, Callable]) -> Iterator[tuple[int, Any]]:
    """(job index, event) of every job: those without a ``deferred`` function at once, each other one once its
    function has returned (it waits for what the job needs), on the same backend, all at the same time."""
    if deferred and not getattr(backend, "concurrent_runs", False):
        for ready in deferred.values():     # a backend that runs one thing at a time: wait for all first
            ready()
        deferred = {}
    if not deferred:
        yield from backend.run(jobs, chain_fn, affinity=problems_of)
        return
    now = [k for k in range(len(jobs)) if k not in deferred]
    merged: queue.Queue = queue.Queue()
    stop = threading.Event()

    def feed(indices: list[int], ready) -> None:
        try:
            if ready is not None:
                ready()
            run = backend.run([jobs[k] for k in indices], chain_fn, affinity=problems_of)
            try:
                for i, event in run:
                    if stop.is_set():       # the reader has stopped: so does this run (and its workers)
                        break
                    merged.put((indices[i], event))
            finally:
                run.close()
        except BaseException as exc:    # handed to the reader, which raises it
            merged.put(exc)
        finally:
            merged.put(None)

    # Each feeder in a copy of this thread's context: its jobs keep this study's JOB_PRIORITY.
    parts = ([(now, None)] if now else []) + [([k], ready) for k, ready in deferred.items()]
    feeders = [threading.Thread(target=contextvars.copy_context().run, args=(feed, *part), daemon=True)
               for part in parts]
    for thread in feeders:
        thread.start()
    running = len(feeders)
    try:
        while running:
            try:
                item = merged.get(timeout=POLL_S)      # a timeout, so Ctrl-C reaches the main thread
            except queue.Empty:
                continue
            if item is None:
                running -= 1
            elif isinstance(item, BaseException):
                raise item
            else:
                yield item
    finally:
        stop.set()


def _collect(backend: Backend, jobs: list[ChainJob], store: _Store, reporter: Reporter,
             deferred: dict[int, Callable] | None = None) -> tuple[dict[str, CaseOutcome], list[list[str]]]:
    """Run the chains on the backend and store every case as it finishes; returns the outcomes and, per
    chain, the ids in the order they finished.  ``deferred``: job index -> a function to wait for before that
    job starts (the copies it takes from another study)."""
    outcomes: dict[str, CaseOutcome] = {}
    order: list[list[str]] = [[] for _ in jobs]

    def keep(job_index: int, outcome: CaseOutcome) -> None:
        store.write(outcome)
        outcomes[outcome.case_id] = outcome
        order[job_index].append(outcome.case_id)
        reporter.case_finished(results.read_summary(store.out, outcome.case_id))

    events = _runs(backend, jobs, run_chain, deferred or {})
    try:
        for job_index, event in events:
            if isinstance(event, WorkerLost):
                for t in jobs[job_index].tasks:
                    if t.case_id not in outcomes:
                        keep(job_index, CaseOutcome(t.case_id, "failed", event.message))
            elif event[0] == "started":
                reporter.case_started(event[1], event[2])
            elif event[0] == "finished":
                keep(job_index, event[1])
    finally:
        _finish(events)
    return outcomes, order


def _best_laps(outcomes: dict[str, CaseOutcome]) -> dict[str, tuple[float, Any]]:
    """case id -> (lap time, solution) of the solved cases among ``outcomes``."""
    return {cid: (o.solution.lap_time_s, o.solution) for cid, o in outcomes.items() if ok_outcome(o)}


def _collect_polish(backend: Backend, jobs: list[PolishJob], best: dict[str, tuple[float, Any]], store: _Store,
                    reporter: Reporter) -> list[str]:
    """Run re-solve jobs (boundary polish or inclusion); a re-solve faster than everything stored for its
    case replaces it (so the result does not depend on the order the jobs finish in) and is recorded on
    the case.  ``best`` (case id -> (lap time, solution)) is updated.  Returns the replaced ids."""
    replaced: list[str] = []
    events = backend.run(jobs, run_polish, affinity=problems_of)
    kinds = {(job.tasks[0].case_id, job.start_id): job.kind for job in jobs}
    try:
        for _, event in events:
            if isinstance(event, WorkerLost):
                continue  # a lost re-solve changes nothing
            if event[0] == "polish_started":
                reporter.resolve_started(event[1], event[2], kinds.get((event[1], event[2]), "polish"))
                continue
            outcome, improved = event[1], event[2]
            kind = kinds.get((outcome.case_id, outcome.warm_start_from), "polish")
            lap = outcome.solution.lap_time_s if ok_outcome(outcome) else None
            previous = best[outcome.case_id][0]
            better = improved and lap is not None and lap < previous
            if better:
                store.write(outcome, {"kind": kind, "from": outcome.warm_start_from, "before_s": previous,
                                      "after_s": lap})
                best[outcome.case_id] = (lap, outcome.solution)
                if outcome.case_id not in replaced:
                    replaced.append(outcome.case_id)
            reporter.case_resolved(outcome.case_id, lap, previous, better, kind, outcome.warm_start_from)
    finally:
        _finish(events)
    return replaced


def _enforce_inclusion(backend: Backend, best: dict[str, tuple[float, Any]], store: _Store, tasks, problems, factory,
                       reporter: Reporter) -> list[str]:
    """Round after round, re-solve every case slower than a case of tighter limits warm from the fastest
    such case, until a round improves nothing.  Returns the replaced ids."""
    replaced: list[str] = []
    tried: set[tuple[str, str, float]] = set()
    for _ in range(len(best)):
        pairs = violations((cid, tasks[cid].problem_hash, tasks[cid].fields, lap) for cid, (lap, _) in best.items()
                           if cid in tasks)
        pairs = [(slow, fast) for slow, fast in pairs if (slow, fast, best[fast][0]) not in tried]
        if not pairs:
            break
        jobs = []
        for slow, fast in pairs:
            tried.add((slow, fast, best[fast][0]))
            start = best[fast][1] or results.load_solution(store.out, fast)
            ph = tasks[slow].problem_hash
            jobs.append(PolishJob([tasks[slow]], [best[slow][0]], fast, start, {ph: problems[ph]}, factory,
                                  kind="inclusion", min_gain_rel=0.0))
        now = _collect_polish(backend, jobs, best, store, reporter)
        replaced += [cid for cid in now if cid not in replaced]
        if not now:
            break
    return replaced


class _Store:
    """Writes the study's cases to its results file, with the record of each case's re-solves."""

    def __init__(self, out: Path, study: ResolvedStudy, specs, hashes, tasks, resolves: dict[str, list]):
        self.out, self.study, self.specs, self.hashes, self.tasks = out, study, specs, hashes, tasks
        self.resolves = {cid: list(r) for cid, r in resolves.items()}

    def write(self, outcome: CaseOutcome, resolve: dict | None = None) -> None:
        cid = outcome.case_id
        if resolve is not None:
            self.resolves.setdefault(cid, []).append(resolve)
        else:
            self.resolves.pop(cid, None)   # a fresh solve of the case: no re-solve of it yet
        task = self.tasks[cid]
        results.write_case(self.out, cid, spec=self.specs[cid], spec_hash=self.hashes[cid],
                           problem_hash=task.problem_hash, solution=outcome.solution, status=outcome.status,
                           message=outcome.message, index=task.index, warm_start_from=outcome.warm_start_from,
                           study_name=self.study.name, resolves=self.resolves.get(cid, []),
                           copied_from=outcome.copied_from)
