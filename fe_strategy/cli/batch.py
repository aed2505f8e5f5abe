"""`fe-strategy batch DIR`: every study of a folder in order, then the paper report (commands only).

The logic is in fe_strategy.report.reproduce (the batch: fe_strategy.study.batch runs the studies, then the
energy fits and the report, fe_strategy.report.paper).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import typer
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn
from rich.table import Table

from fe_strategy.cli.app import app
from fe_strategy.cli.solve import _console, _whole_number, case_line
from fe_strategy.report.reproduce import PaperBatchReporter
from fe_strategy.study.batch import DEFAULT_OUT_DIR


class _RichBatchReporter(PaperBatchReporter):
    """One progress bar over every case of the batch (reused cases count as done at once), the study and
    case being solved, the last result, elapsed time; one line per finished case, with its study's name
    (also in logs)."""

    def __init__(self, console):
        self.console = console
        self.progress: Progress | None = None
        self.task = None
        self.current = ""
        self.t0 = time.perf_counter()
        self.fit_notes: dict[str, str] = {}     # study name -> its fit, for the study's last line

    def _print(self, line: str) -> None:
        (self.progress.console if self.progress is not None else self.console).print(line)

    def batch_begin(self, studies, outs) -> None:
        total = sum(len(s.cases) for s in studies)
        self.console.print(f"batch: {len(studies)} studies, {total} cases")
        self.progress = Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                 TextColumn("{task.fields[last]}"), TimeElapsedColumn(), console=self.console)
        self.progress.start()
        self.task = self.progress.add_task("starting", total=total, last="")

    def study_begin(self, study, todo, reused, out) -> None:
        mesh = study.mesh
        self._print(f"[bold]{escape(study.name)}[/bold]: {len(study.cases)} cases, mesh {mesh.intervals} x "
                    f"{mesh.degree}; {len(reused)} already in {escape(str(out))}, {len(todo)} to solve")
        if self.progress is not None:
            self.progress.update(self.task, advance=len(reused), description=escape(study.name))

    def case_started(self, study, case_id, warm_start_from) -> None:
        if self.progress is not None:
            self.progress.update(self.task, description=escape(f"{study.name}: solving {case_id}"))

    def case_finished(self, study, summary) -> None:
        # The study's name on every line: with --workers the studies run side by side and their lines mix.
        self._print(case_line(summary, indent=f"  {escape(study.name)} "))
        if self.progress is not None:
            self.progress.update(self.task, advance=1, description=escape(study.name),
                                 last=escape(f"last: {summary.case_id} {summary.status}"))

    def study_fitted(self, result, fitted) -> None:
        if fitted.fit is not None:
            self.fit_notes[result.name] = f"; fit {fitted.fit.curve.format()}"
        elif fitted.error:
            self.fit_notes[result.name] = f"; [red]fit failed[/red]: {escape(fitted.error)}"

    def study_end(self, result) -> None:
        fit = self.fit_notes.pop(result.name, "")
        self._print(f"  {escape(result.name)} done in {result.wall_s:.1f} s{fit}")

    def batch_end(self, batch) -> None:
        if self.progress is not None:
            self.progress.stop()
            self.progress = None


def _table(batch) -> Table:
    table = Table(title=f"batch {batch.directory}", title_justify="left")
    for col, justify in (("study", "left"), ("cases", "right"), ("solved", "right"), ("reused", "right"),
                         ("not results", "right"), ("wall time [s]", "right"), ("results file", "left")):
        table.add_column(escape(col), justify=justify)
    for r in batch.studies:
        bad = len(r.failed)
        table.add_row(escape(r.name), str(len(r.summaries)), str(len(r.solved)), str(len(r.reused)),
                      f"[bold red]{bad}[/bold red]" if bad else "0", f"{r.wall_s:.1f}", escape(str(r.out)))
    return table


@app.command("batch")
def batch(
    directory: Path = typer.Argument(..., metavar="DIR", help="Folder of study .toml files, run in file-name order "
                                     "(e.g. studies/paper/)."),
    out_dir: Path = typer.Option(DEFAULT_OUT_DIR, "--out-dir", metavar="DIR",
                                 help="Results files, report.md and figures/ (default results/paper)."),
    workers: str = typer.Option("1", "--workers", metavar="N",
                                help="Local worker processes (one pool for the whole batch)."),
    mesh_intervals: str = typer.Option(None, "--mesh-intervals", metavar="K",
                                       help="Override every study's mesh intervals (quick runs; results, report "
                                       "and figures then end in _k<K>)."),
    force: bool = typer.Option(False, "--force", help="Solve every case again, even those already stored."),
    no_figures: bool = typer.Option(False, "--no-figures", help="Write the report without its figures (quick)."),
) -> None:
    """Run every study of DIR (reusing solved cases), fit the energy sweeps, write the paper report; exit 1
    if any case is not a result."""
    from fe_strategy.report.reproduce import run_paper_batch

    n_workers = _whole_number(workers, "--workers", 1, 256)
    k = _whole_number(mesh_intervals, "--mesh-intervals", 8, 20000)
    reporter = _RichBatchReporter(_console(stderr=True))
    try:
        run = run_paper_batch(directory, out_dir, mesh_intervals=k, workers=n_workers, force=force,
                              reporter=reporter, figures=not no_figures)
    except KeyboardInterrupt:
        print(f"interrupted: the cases finished so far are stored in {out_dir}; run the same command again to "
              "resume", file=sys.stderr)
        raise typer.Exit(130) from None
    console = _console()
    console.print(_table(run.batch))
    for note in run.report_notes:
        console.print(f"note: {escape(note)}")
    if run.report_path is not None:
        console.print(f"wrote {escape(str(run.report_path))} and {len(run.figures)} figures; batch wall time "
                      f"{run.batch.wall_s:.1f} s")
    for name, s in run.failed:
        print(f"{name}: case {s.case_id} {s.status}: {s.ipopt_status + ': ' if s.ipopt_status else ''}{s.message}",
              file=sys.stderr)
    for name, err in run.fit_errors:
        print(f"{name}: energy fit failed: {err}", file=sys.stderr)
    if run.exit_code:
        print(f"{len(run.failed)} case(s) not solved, {len(run.fit_errors)} fit(s) failed (see the report)",
              file=sys.stderr)
        raise typer.Exit(run.exit_code)
