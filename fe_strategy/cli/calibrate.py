"""`fe-strategy calibrate CAL.toml`: fit model parameters to known laps (no logic here).

The logic is in fe_strategy.study.calibration (the file, the solves, the fit, the record and the fitted
files) and fe_strategy.report.calibration (the markdown report).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import typer
from rich.markup import escape
from rich.table import Table

from fe_strategy.cli.app import app
from fe_strategy.cli.solve import _console, _whole_number


def _with_unit(value: float, unit: str) -> str:
    return f"{value:.6g}" + ("" if unit == "-" else f" {unit}")


def _se(value: float) -> str:
    return f"{value:.3g}" if math.isfinite(value) else "unbounded"


class _RichCalibrationReporter:
    """One line per iteration of the fit: cost, parameters, solves so far, elapsed time."""

    def __init__(self, console):
        self.console = console

    def begin(self, cal, out, workers) -> None:
        free = ", ".join(f"{p.name} in [{p.low:g}, {p.high:g}] from {p.start:g}" for p in cal.parameters)
        n_traces = sum(not t.held_out for t in cal.traces)
        n_obs = len([o for o in cal.observations if o.trace is None]) + n_traces
        points = f" ({len(cal.observations)} residuals)" if n_traces else ""
        n_held = len([o for o in cal.held_out if o.trace is None]) + sum(t.held_out for t in cal.traces)
        self.console.print(escape(f"calibration {cal.name}: {n_obs} observations{points} "
                                  f"({len(cal.fitted_cases)} laps) and {n_held} held out on "
                                  f"{cal.track.name}, mesh {cal.mesh.intervals} x {cal.mesh.degree}, {workers} "
                                  f"worker(s); free: {free}; record {out}"))

    def iteration(self, progress) -> None:
        values = ", ".join(f"{k} = {v:.6g}" for k, v in progress.values.items())
        self.console.print(escape(f"iteration {progress.iteration}: cost {progress.cost:.5g}; {values}; "
                                  f"{progress.solves} solves, {progress.elapsed_s:.1f} s"))

    def held_out_started(self, n_cases) -> None:
        self.console.print(escape(f"solving {n_cases} held-out lap(s) at the fitted values"))

    def end(self) -> None:
        pass


def _parameter_table(result) -> Table:
    table = Table(title=f"{result.name}: fitted values", title_justify="left")
    for col in ("parameter", "fitted", "standard error", "observations alone", "start", "bounds", "verdict"):
        table.add_column(col, justify="left" if col in ("parameter", "verdict", "bounds") else "right",
                         overflow="fold")
    for p in result.parameters:
        fitted = _with_unit(p.value, p.unit) + (f" ({p.bound} bound)" if p.bound else "")
        table.add_row(p.name, escape(fitted), _se(p.se), _se(p.se_data), f"{p.start:g}",
                      f"[{p.low:g}, {p.high:g}]", escape(p.verdict))
    return table


def _correlation_table(result) -> Table:
    table = Table(title="correlations", title_justify="left")
    table.add_column("")
    for name in result.names:
        table.add_column(name, justify="right")
    for i, name in enumerate(result.names):
        table.add_row(name, *(f"{result.correlation[i][j]:+.3f}" for j in range(len(result.names))))
    return table


def _residual_table(residuals, title: str) -> Table:
    table = Table(title=title, title_justify="left")
    for col in ("observation", "quantity", "model", "observed", "sd", "residual [sd]", "residual [%]"):
        table.add_column(col, justify="left" if col in ("observation", "quantity") else "right", overflow="fold")
    from fe_strategy.study.calibration.result import TraceSummary, grouped

    for r in grouped(residuals):
        if isinstance(r, TraceSummary):   # a speed trace: one row, its points' RMS (each point is in the report)
            if r.ok:
                table.add_row(escape(r.id), escape(f"speed_trace ({len(r.points)} points)"), f"RMS {r.rms():.3g} m/s",
                              "the log", f"{r.sd:g}", f"RMS {r.rms_sd():.2f}", "-")
            else:
                table.add_row(escape(r.id), "speed_trace", f"[red]{escape(r.status)}[/red]", "the log", f"{r.sd:g}",
                              "-", "-")
        elif r.ok:
            table.add_row(escape(r.id), escape(r.quantity), f"{r.model:.5g}", f"{r.observed:.5g}", f"{r.sd:g}",
                          f"{r.residual_sd:+.2f}", f"{r.residual_pct:+.2f}")
        else:
            table.add_row(escape(r.id), escape(r.quantity), f"[red]{escape(r.status)}[/red]", f"{r.observed:.5g}",
                          f"{r.sd:g}", "-", "-")
    return table


@app.command("calibrate")
def calibrate(
    calibration: Path = typer.Argument(..., metavar="CAL.toml", help="Calibration file (README.md, Calibration)."),
    workers: str = typer.Option("1", "--workers", metavar="N", help="Local worker processes (the laps of one "
                                "iteration at once)."),
    out: Path = typer.Option(None, "--out", metavar="FILE.h5", help="Record of every evaluation (default "
                             "results/calibration/<name>.h5); the report, fitted car and track go beside it."),
) -> None:
    """Fit free parameters (mass, friction, aero, width, ...) to observed laps by weighted least squares;
    report standard errors, correlations, identifiability and held-out residuals; exit 1 if a solve failed."""
    from fe_strategy.report.calibration import write_calibration_report
    from fe_strategy.study.calibration import CalibrationFailed, run_calibration

    n_workers = _whole_number(workers, "--workers", 1, 256)
    console = _console()
    try:
        result = run_calibration(calibration, out, workers=n_workers,
                                 reporter=_RichCalibrationReporter(_console(stderr=True)))
    except CalibrationFailed as exc:
        print(f"calibration stopped: {exc}", file=sys.stderr)
        raise typer.Exit(1) from None
    except KeyboardInterrupt:
        print("interrupted: the evaluations so far are in the calibration record", file=sys.stderr)
        raise typer.Exit(130) from None
    report = write_calibration_report(result)
    console.print(_parameter_table(result))
    if len(result.names) > 1:
        console.print(_correlation_table(result))
    console.print(_residual_table(result.fitted, "fitted observations"))
    if result.held_out:
        console.print(_residual_table(result.held_out, "held-out observations (never fitted)"))
    console.print(escape(f"{result.solves} solves, {result.wall_s:.1f} s; {result.optimizer_message}"))
    for what, path in (("record", result.record_path), ("report", report), ("fitted car", result.car_path),
                       ("fitted track", result.track_path)):
        if path is not None:
            typer.echo(f"wrote {what}: {path}")
    for note in result.notes:
        print(f"note: {note}", file=sys.stderr)
    if result.failed_held_out:
        from fe_strategy.study.calibration.result import grouped

        for r in grouped(result.failed_held_out):   # a speed trace once, not once per point
            print(f"held-out case {r.case_id} ({r.id}) {r.status}: {r.message}", file=sys.stderr)
        raise typer.Exit(1)
