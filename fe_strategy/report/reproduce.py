"""`fe-strategy batch`: the paper's studies solved, their energy sweeps fitted, the report written.

    run = run_paper_batch("studies/paper/")   # results/paper/<study>.h5 (+ /fits/energy), report.md, figures/
    run.exit_code                              # 0: every case a result and every fit made; 1 otherwise

* ``fe_strategy.study.batch.run_batch`` solves every study of the folder in order (resuming).
* A study whose ``[grid]`` is exactly ``energy_cap_kwh`` is an energy sweep: after its solves the lap-time
  curve (eq. 54a) is fitted through its grid cases and stored under ``/fits/energy`` of its results file
  (``fe_strategy.strategy.curve_store``), as ``fe-strategy sweep energy`` does.  The fit counts in the
  study's wall time.
* Then ``fe_strategy.report.paper`` writes ``OUT_DIR/report.md`` (``report_k<K>.md``) and the figures
  (``figures/``, ``figures_k<K>/``).
* ``PaperBatchReporter`` receives the progress of the batch and each fit (the CLI shows one progress bar).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fe_strategy.errors import UserError
from fe_strategy.study.batch import DEFAULT_OUT_DIR, BatchReporter, BatchRun, StudyResult, energy_grid_ids, run_batch

__all__ = ["EnergyFit", "PaperBatch", "PaperBatchReporter", "fit_energy_sweep", "run_paper_batch"]


@dataclass
class EnergyFit:
    """The energy fit of one study's sweep: the grid cases fitted and the fit, or why there is none."""

    case_ids: list[str]
    fit: Any = None                     # fe_strategy.strategy.curve_store.FileFit
    error: str | None = None


@dataclass
class PaperBatch:
    """A paper batch: its solves, its energy fits (study name -> EnergyFit) and the report written."""

    batch: BatchRun
    fits: dict[str, EnergyFit] = field(default_factory=dict)
    report_path: Path | None = None
    figures: list[Path] = field(default_factory=list)
    report_notes: list[str] = field(default_factory=list)   # figures or numbers the report could not make

    @property
    def studies(self) -> list[StudyResult]:
        return self.batch.studies

    @property
    def failed(self) -> list[tuple[str, Any]]:
        """(study name, CaseSummary) of every case that is not a result."""
        return self.batch.failed

    @property
    def fit_errors(self) -> list[tuple[str, str]]:
        """(study name, why) of every energy fit that failed."""
        return [(name, f.error) for name, f in self.fits.items() if f.error]

    @property
    def exit_code(self) -> int:
        return 1 if self.failed or self.fit_errors else 0


class PaperBatchReporter(BatchReporter):
    """BatchReporter with the energy fits: ``study_fitted`` comes after an energy sweep's solves, before its
    ``study_end``."""

    def study_fitted(self, result: StudyResult, fitted: EnergyFit) -> None:
        pass


def fit_energy_sweep(result: StudyResult) -> EnergyFit | None:
    """Fit and store the energy curve of a study's energy sweep (None when the study has none in the batch);
    a fit that cannot be made is an EnergyFit with its error."""
    from fe_strategy.strategy import curve_store

    present = {c.case_id for c in result.study.cases}
    ids = [c for c in energy_grid_ids(result.study) if c in present]
    if not ids:
        return None
    fitted = EnergyFit(ids)
    try:
        fitted.fit = curve_store.fit_file(result.out, case_ids=ids)
        curve_store.store_fit(result.out, fitted.fit)
    except UserError as exc:
        fitted.fit, fitted.error = None, str(exc)
    return fitted


def run_paper_batch(directory: str | Path, out_dir: str | Path = DEFAULT_OUT_DIR, *, mesh_intervals: int | None = None,
                    workers: int = 1, force: bool = False, problem_factory: Callable[..., Any] | None = None,
                    reporter: PaperBatchReporter | None = None, report: bool = True, figures: bool = True,
                    only: dict[str, list[str]] | None = None) -> PaperBatch:
    """Solve every study of ``directory`` in order (resuming), fit the energy sweeps, write the report.

    ``report=False``: no report; ``figures=False``: the report without its figures.
    ``only``: study name -> the case ids to keep of it (quick checks; the other studies run whole)."""
    reporter = reporter or PaperBatchReporter()
    fits: dict[str, EnergyFit] = {}
    written: dict[str, Any] = {}

    def fit(result: StudyResult) -> None:
        fitted = fit_energy_sweep(result)
        if fitted is not None:
            fits[result.name] = fitted
            reporter.study_fitted(result, fitted)

    def write(batch: BatchRun) -> None:
        if report:
            from fe_strategy.report.paper import write_report

            written["report"] = write_report(batch, fits, figures=figures)

    batch = run_batch(directory, out_dir, mesh_intervals=mesh_intervals, workers=workers, force=force,
                      problem_factory=problem_factory, reporter=reporter, only=only, after_study=fit,
                      after_batch=write)
    run = PaperBatch(batch, fits)
    if "report" in written:
        w = written["report"]
        run.report_path, run.figures, run.report_notes = w.path, w.figures, w.notes
    return run
