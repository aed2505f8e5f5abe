"""Batch runs: every study of a folder in order, one results file each.

    batch = run_batch("studies/paper/")              # results/paper/<study>.h5
    batch.exit_code                                   # 0: every case a result; 1: a case failed

* The studies are the folder's ``*.toml`` files in file-name order (``sec4.1_...`` before ``sec4.2_...``).
  Every one is read and resolved before anything is solved, so a bad file stops the batch at once (one
  line naming the file and the field, exit code 2).
* Each study is solved with ``fe_strategy.study.runner.run_study`` into ``OUT_DIR/<study name>.h5``
  (``_k<K>`` with ``mesh_intervals=K``): cases already stored with the same spec hash are reused, so an
  interrupted batch resumes where it stopped.
* ``after_study`` runs on each study's result inside its wall time, ``after_batch`` on the batch before its
  end is reported: ``fe_strategy.report.reproduce`` fits the energy sweeps and writes the paper report there.
* ``BatchReporter`` receives the progress of the whole batch (the CLI shows one progress bar).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fe_strategy.errors import OptionError, UserError
from fe_strategy.study.chains import watch_ctrl_c
from fe_strategy.study.parallel import JOB_PRIORITY, POLL_S, make_backend
from fe_strategy.study.runner import Reporter, StudyRun, run_study
from fe_strategy.study.spec import ResolvedStudy, expand_cases, load_study, resolve_study

__all__ = ["BatchReporter", "BatchRun", "StudyResult", "energy_grid_ids", "find_studies", "load_batch", "run_batch"]

DEFAULT_OUT_DIR = Path("results/paper")


@dataclass
class StudyResult:
    """One study of a batch: what was solved, what was reused and its wall time."""

    study_path: Path
    study: ResolvedStudy
    out: Path                                   # its results file
    run: StudyRun | None = None
    wall_s: float = 0.0

    @property
    def name(self) -> str:
        return self.study.name

    @property
    def summaries(self) -> list:
        return list(self.run.summaries) if self.run is not None else []

    @property
    def failed(self) -> list:
        """The cases that are not results (infeasible or failed), as stored."""
        return [s for s in self.summaries if not s.ok]

    @property
    def solved(self) -> list[str]:
        return list(self.run.solved) if self.run is not None else []

    @property
    def reused(self) -> list[str]:
        return list(self.run.reused) if self.run is not None else []

    @property
    def solver_time_s(self) -> float:
        """Sum of the stored solve times of this study's cases (the cost of the results, reused or not); a
        case copied from an earlier study is counted there, not here."""
        total = 0.0
        for s in self.summaries:
            if s.copied_from:
                continue
            t = s.solve_time_s
            if t is not None and t == t:
                total += float(t)
        return total


@dataclass
class BatchRun:
    directory: Path
    out_dir: Path
    studies: list[StudyResult]
    mesh_intervals: int | None = None
    workers: int = 1
    wall_s: float = 0.0

    @property
    def failed(self) -> list[tuple[str, Any]]:
        """(study name, CaseSummary) of every case that is not a result."""
        return [(r.name, s) for r in self.studies for s in r.failed]

    @property
    def exit_code(self) -> int:
        return 1 if self.failed else 0


class BatchReporter:
    """Progress callbacks of run_batch (no-ops here; the CLI draws one progress bar for the batch)."""

    def batch_begin(self, studies: list[ResolvedStudy], outs: list[Path]) -> None:
        pass

    def study_begin(self, study: ResolvedStudy, todo: list[str], reused: list[str], out: Path) -> None:
        pass

    def case_started(self, study: ResolvedStudy, case_id: str, warm_start_from: str | None) -> None:
        pass

    def case_finished(self, study: ResolvedStudy, summary) -> None:
        pass

    def study_end(self, result: StudyResult) -> None:
        pass

    def batch_end(self, batch: BatchRun) -> None:
        pass


class _StudyReporter(Reporter):
    """run_study's reporter for one study of the batch: forwards to the batch reporter."""

    def __init__(self, batch_reporter: BatchReporter, study: ResolvedStudy):
        self.batch_reporter, self.study = batch_reporter, study

    def begin(self, study, todo, reused, out) -> None:
        self.batch_reporter.study_begin(study, todo, reused, out)

    def case_started(self, case_id, warm_start_from) -> None:
        self.batch_reporter.case_started(self.study, case_id, warm_start_from)

    def case_finished(self, summary) -> None:
        self.batch_reporter.case_finished(self.study, summary)


def find_studies(directory: str | Path) -> list[Path]:
    """The study files of a batch: ``DIR/*.toml`` in file-name order (or the one file given)."""
    directory = Path(directory)
    if not directory.exists():
        raise UserError(f"{directory}: not found; give a folder of study .toml files (e.g. studies/paper/)")
    if directory.is_file():
        if directory.suffix != ".toml":
            raise UserError(f"{directory}: not a study .toml file or a folder of them")
        return [directory]
    files = sorted(p for p in directory.glob("*.toml") if p.is_file())
    if not files:
        raise UserError(f"{directory}: no study .toml files in this folder")
    return files


def energy_grid_ids(study: ResolvedStudy) -> list[str]:
    """Case ids of the study's energy sweep: its grid cases when the ``[grid]`` is exactly
    ``energy_cap_kwh`` (else none)."""
    spec = study.spec
    if list(spec.grid) != ["energy_cap_kwh"]:
        return []
    ids = [cid for cid, _ in expand_cases(spec, study.path or "<study>")]
    return ids[len(spec.cases):]


def output_path(out_dir: Path, study: ResolvedStudy, mesh_intervals: int | None) -> Path:
    suffix = f"_k{mesh_intervals}" if mesh_intervals is not None else ""
    return Path(out_dir) / f"{study.name}{suffix}.h5"


def load_batch(directory: str | Path, mesh_intervals: int | None = None) -> list[tuple[Path, ResolvedStudy]]:
    """Read and resolve every study of the batch (UserError, one line, on the first bad one)."""
    out = []
    names: dict[str, Path] = {}
    for path in find_studies(directory):
        study = resolve_study(load_study(path), path, mesh_intervals)
        if study.name in names:
            raise UserError(f"{path}: name {study.name!r} is also the name of {names[study.name]}; the studies of a "
                            "batch need different names (each has its own results file)")
        names[study.name] = path
        out.append((path, study))
    return out


def _subset(study: ResolvedStudy, keep: list[str] | None) -> ResolvedStudy:
    if keep is None:
        return study
    known = {c.case_id for c in study.cases}
    unknown = [c for c in keep if c not in known]
    if unknown:
        raise UserError(f"{study.path}: case {unknown[0]!r} is not a case of study {study.name}")
    return dataclasses.replace(study, cases=[c for c in study.cases if c.case_id in keep])


def run_batch(directory: str | Path, out_dir: str | Path = DEFAULT_OUT_DIR, *, mesh_intervals: int | None = None,
              workers: int = 1, force: bool = False, problem_factory: Callable[..., Any] | None = None,
              reporter: BatchReporter | None = None, only: dict[str, list[str]] | None = None,
              after_study: Callable[[StudyResult], None] | None = None,
              after_batch: Callable[[BatchRun], None] | None = None) -> BatchRun:
    """Solve every study of ``directory`` in order (resuming).

    ``only``: study name -> the case ids to keep of it (quick checks; the other studies run whole).
    ``after_study(result)``: after each study's solves, counted in its wall time, before
    ``reporter.study_end``; ``after_batch(batch)``: after the last study, before ``reporter.batch_end``."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise OptionError("workers", f"{{option}}: {workers!r} is not allowed; give a whole number >= 1")
    t_batch = time.perf_counter()
    out_dir = Path(out_dir)
    loaded = load_batch(directory, mesh_intervals)
    if only:
        loaded = [(path, _subset(study, only.get(study.name))) for path, study in loaded]
    outs = [output_path(out_dir, study, mesh_intervals) for _, study in loaded]
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OptionError("out_dir", f"{{option}} {out_dir}: cannot create the folder ({exc.strerror})") from None
    if not out_dir.is_dir():
        raise OptionError("out_dir", f"{{option}} {out_dir}: not a folder")
    from fe_strategy.study import store as results

    for out in outs:
        results.check_results_file(out, must_exist=False)  # a foreign file: stop before solving anything
    reporter = reporter or BatchReporter()
    batch = BatchRun(Path(directory), out_dir, [], mesh_intervals, workers)
    reporter.batch_begin([s for _, s in loaded], outs)
    # One pool of workers for the whole batch: a worker keeps the NLPs it built for the next study's cases
    # of the same car, track and mesh.  A pool that serves runs at once takes the studies side by side.
    backend = make_backend(workers) if workers > 1 else None
    side_by_side = getattr(backend, "concurrent_runs", False)
    runs = (_side_by_side if side_by_side else _one_after_another)(loaded, outs, _same_cases(loaded), backend,
                                                                     force, workers, problem_factory, reporter)
    try:
        for (path, study), out in zip(loaded, outs, strict=True):
            result = StudyResult(path, study, out)
            result.run, solve_s = next(runs)
            t0 = time.perf_counter()
            if after_study is not None:
                after_study(result)
            result.wall_s = solve_s + time.perf_counter() - t0
            batch.studies.append(result)
            reporter.study_end(result)
        batch.wall_s = time.perf_counter() - t_batch
        if after_batch is not None:
            after_batch(batch)
    finally:
        runs.close()        # studies still running side by side are stopped (Ctrl-C, or a study raised)
        if backend is not None:
            backend.close()
        reporter.batch_end(batch)
    return batch


def _same_cases(loaded) -> list[dict[str, tuple[int, str]]]:
    """For each study: case id -> (index, case id) of the same case (the same spec hash: track, car, mesh,
    phases and conditions) in the first earlier study of the batch that has it."""
    from fe_strategy.study import store as results

    first: dict[str, tuple[int, str]] = {}
    out = []
    for k, (_, study) in enumerate(loaded):
        track_fp = results.track_fingerprint(study.track, study.track_ref)
        same = {}
        for case in study.cases:
            h = results.spec_hash(case, study, track_fp)
            if h in first:
                same[case.case_id] = first[h]
            else:
                first[h] = (k, case.case_id)
        out.append(same)
    return out


def _copies(same: dict[str, tuple[int, str]], loaded, done: dict[int, StudyRun]) -> dict[str, tuple[str, Any]]:
    """The copies a study takes from the earlier studies' runs: case id -> ("study/case", solution), for the
    same cases those runs solved (a case an earlier study reused from its file is not in its run)."""
    out = {}
    for cid, (j, other) in same.items():
        solution = done[j].solutions.get(other)
        if solution is not None:
            out[cid] = (f"{loaded[j][1].name}/{other}", solution)
    return out


def _one_after_another(loaded, outs, same_cases, backend, force, workers, problem_factory, reporter):
    """(run, its wall time) of each study in order, each solved when asked for (after the one before)."""
    done: dict[int, StudyRun] = {}
    for k, ((_, study), out) in enumerate(zip(loaded, outs, strict=True)):
        t0 = time.perf_counter()
        done[k] = run_study(study, out, force=force, workers=workers, problem_factory=problem_factory,
                            reporter=_StudyReporter(reporter, study), backend=backend,
                            copies=_copies(same_cases[k], loaded, done))
        yield done[k], time.perf_counter() - t0


def _side_by_side(loaded, outs, same_cases, backend, force, workers, problem_factory, reporter):
    """(run, its wall time) of each study in order, all of them solved at once, one thread each, on the
    shared pool: the first study's jobs go first (``JOB_PRIORITY``), the later ones take the workers it
    leaves idle (a chain alone, a polish, the tail of its sweep), so no core waits for a study to end.  A
    chain with a case of an earlier study waits for that study and copies its solution; the study's other
    chains do not wait.

    Every study's chains, warm starts and re-solves are the same as one after another (they depend on its
    cases and its copies alone), so are its results.  Ctrl-C (the main thread) stops the pool's runs and
    every thread."""
    futures = []

    def copy_of(cid: str, j: int, other: str):
        """Waits for study j and returns its solution of ``other`` (None if it has none)."""
        def wait():
            return _copies({cid: (j, other)}, loaded, {j: futures[j].result()[0]}).get(cid)
        return wait

    def solve(k: int, study: ResolvedStudy, out: Path):
        JOB_PRIORITY.set(k)
        t0 = time.perf_counter()
        copies = {cid: copy_of(cid, j, other) for cid, (j, other) in same_cases[k].items()}
        run = run_study(study, out, force=force, workers=workers, problem_factory=problem_factory,
                        reporter=_StudyReporter(reporter, study), backend=backend, copies=copies)
        return run, time.perf_counter() - t0

    pool = ThreadPoolExecutor(max_workers=len(loaded), thread_name_prefix="fe-strategy-study")
    for k, ((_, study), out) in enumerate(zip(loaded, outs, strict=True)):
        futures.append(pool.submit(solve, k, study, out))
    try:
        with watch_ctrl_c():
            for future in futures:
                while True:
                    try:
                        # A timeout, so Ctrl-C reaches this (the main) thread while it waits.
                        yield future.result(timeout=POLL_S)
                        break
                    except FutureTimeout:
                        continue
    finally:
        if not all(f.done() for f in futures):
            # Stopped early (Ctrl-C, or a study raised): the pool stops its runs, so every thread ends.
            backend.close()
        pool.shutdown(wait=True, cancel_futures=True)
