"""`fe-strategy sweep energy | thermal | param` and `fe-strategy fit` (commands only, no logic).

The logic is in fe_strategy.study.sweep (building and running a sweep), fe_strategy.strategy.curve_store (the
energy curve of a results file) and fe_strategy.study.parallel (local processes, Dask).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import typer
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    SpinnerColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table

from fe_strategy.cli.app import app
from fe_strategy.cli.solve import _console, _fmt, _RichReporter, _whole_number

sweep_app = typer.Typer(
    name="sweep",
    help="One lap solve per value of an energy cap, a delta-T cap, a case field or a car parameter; results in "
    "the layout of `solve` (show, plot and resume work on them).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
app.add_typer(sweep_app, name="sweep")

# The options every sweep takes (numbers as text: a bad one is the project's one-line error).
_STUDY = typer.Argument(..., metavar="STUDY.toml", help="Study file: the case the sweep varies (docs/sweeps.md).")
_OUT = typer.Option(None, "--out", metavar="FILE.h5", help="Results file (default results/<study>[_<kind>].h5).")
_WORKERS = typer.Option(None, "--workers", metavar="N", help="Solver processes on this machine (default 1), or "
                        "chains on the cluster with --scheduler (default: its worker threads).")
_SCHEDULER = typer.Option(None, "--scheduler", metavar="ADDRESS", help="Dask scheduler, tcp://HOST:PORT: solve on "
                          "that cluster (the cluster extra).")
_FORCE = typer.Option(False, "--force", help="Solve every point again, even those already in the file.")
_MESH = typer.Option(None, "--mesh-intervals", metavar="K", help="Override the study's mesh intervals (quick "
                     "runs; the default output then ends in _k<K>).")
_CASE = typer.Option(None, "--case", metavar="ID", help="The study case to vary (when the study has several).")
_FROM = typer.Option(None, "--from", metavar="LO", help="First value of a range (with --to and --step).")
_TO = typer.Option(None, "--to", metavar="HI", help="Last value of the range (included when a step lands on it).")
_STEP = typer.Option(None, "--step", metavar="S", help="Step of the range.")


class _SweepReporter(_RichReporter):
    """The progress of a sweep: points done / total, the last lap time, elapsed time and an ETA."""

    def __init__(self, console, sweep):
        super().__init__(console)
        self.sweep = sweep

    def begin(self, study, todo, reused, out) -> None:
        self.out = out
        mesh = study.mesh
        base = f" (case {self.sweep.base_case})" if self.sweep.base_case else ""
        self.console.print(f"sweep [bold]{escape(self.sweep.parameter)}[/bold] of study {escape(study.name)}{base}: "
                           f"{len(study.cases)} points on {escape(study.track.name)}, mesh {mesh.intervals} x "
                           f"{mesh.degree}; {len(reused)} already in {escape(str(out))}, {len(todo)} to solve")
        if not todo:
            return
        # ETA from the mean pace of the whole run (rich's default window is 30 s: a point or two).
        self.progress = Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(),
                                 MofNCompleteColumn(), TextColumn("{task.fields[last]}"), TimeElapsedColumn(),
                                 TextColumn("ETA"), TimeRemainingColumn(), console=self.console,
                                 speed_estimate_period=7 * 24 * 3600.0)
        self.progress.start()
        self.task = self.progress.add_task("starting", total=len(todo), last="")

    def case_finished(self, summary) -> None:
        super().case_finished(summary)
        if self.progress is not None:
            last = (f"last lap {summary.lap_time_s:.3f} s ({summary.case_id})" if summary.ok
                    else f"last: {summary.case_id} {summary.status}")
            self.progress.update(self.task, last=escape(last))


def _points_table(result) -> Table:
    sweep, fitted = result.sweep, result.fit
    energy = sweep.kind == "energy"
    table = Table(title=f"{sweep.kind} sweep of {sweep.study.name}: {result.path}", title_justify="left")
    cols = [sweep.label, "case", "status", "lap time [s]", "energy used [kWh]", "delta-T [K]"]
    if energy:
        cols += ["cap binding", "residual [s]"]
    cols += ["solve time [s]", "iterations", "warm start", "note"]
    for col in cols:
        table.add_column(escape(col), justify="left" if col in ("case", "status", "cap binding", "warm start", "note")
                         else "right", overflow="fold")
    fit_row = {}
    if fitted is not None and fitted.points is not None:
        for i, cid in enumerate(fitted.case_ids):
            fit_row[cid] = (bool(fitted.points.binding[i]), float(fitted.points.residual_s[i]))
    for point in sweep.points:
        s = result.summaries[point.case_id]
        value = "none" if point.value is None else f"{point.value:g}" if isinstance(point.value, float) \
            else str(point.value)
        status = s.status if s.ok else f"[bold red]{s.status}[/bold red]"
        figures = [_fmt(s.lap_time_s, ".3f"), _fmt(s.energy_kwh, ".3f"), _fmt(s.delta_t_k, ".3f")] if s.ok \
            else ["-"] * 3
        row = [escape(value), escape(s.case_id), status, *figures]
        if energy:
            binding, residual = fit_row.get(s.case_id, (None, math.nan))
            row += ["-" if binding is None else "yes" if binding else "no (excluded)", _fmt(residual, "+.4f")]
        note = "" if s.status == "optimal" else f"{s.ipopt_status}: {s.message}" if s.ipopt_status else s.message
        row += [_fmt(s.solve_time_s, ".1f"), str(s.iterations), escape(s.warm_start_from or "cold"), escape(note)]
        table.add_row(*row)
    return table


def _fit_lines(fitted, where: str) -> list[str]:
    curve = fitted.curve
    lo, hi = curve.domain_kwh
    lines = [f"energy fit (eq. 54a, degree {curve.degree}, {curve.n_points} points) in {where}:",
             f"  {curve.format()}",
             f"  domain {lo:g}-{hi:g} kWh per lap (the binding caps), rmse {_fmt(curve.rmse_s, '.4f')} s"]
    if curve.free_rmse_s is not None:
        lines.append(f"  constrained non-increasing on the domain: the unconstrained fit (rmse "
                     f"{_fmt(curve.free_rmse_s, '.4f')} s) rises with energy somewhere in it")
    else:
        lines.append("  the unconstrained fit is non-increasing on the domain (no constraint needed)")
    point = curve.unconstrained_point()
    if point is not None:
        lines.append(f"  above the domain: the unconstrained lap, {point[0]:.3f} s at {point[1]:.3f} kWh")
    else:
        lines.append("  above the domain: unknown (no cap above the car's unconstrained energy; add one, or "
                     "--uncapped)")
    if fitted.points is not None:
        p = fitted.points
        free = [f"{cid} ({p.energy_used_kwh[i]:.3f} of {p.energy_cap_kwh[i]:g} kWh)"
                for i, cid in enumerate(fitted.case_ids) if not p.binding[i]]
        if free:
            lines.append(f"  excluded, cap not binding (energy used below the cap): {', '.join(free)}")
    if fitted.skipped:
        lines.append("  left out, not results: " + ", ".join(f"{cid} ({why})" for cid, why in fitted.skipped))
    return lines


def _run(kind: str, study: Path, parameter, values, lo, hi, step, out, workers, scheduler, force, mesh_intervals,
         case, uncapped: bool = False, degree: str = "4") -> None:
    from fe_strategy.strategy.curve_store import fit_sweep
    from fe_strategy.study.parallel import check_scheduler_address
    from fe_strategy.study.sweep import VALUES_OPTION, build_sweep, run_sweep, sweep_values

    n_workers = _whole_number(workers, "--workers", 1, 256)
    k = _whole_number(mesh_intervals, "--mesh-intervals", 8, 20000)
    deg = _whole_number(degree, "--degree", 1, 10)
    if scheduler is not None:
        scheduler = check_scheduler_address(scheduler)
    chosen = sweep_values(values, lo, hi, step, VALUES_OPTION[kind])
    sweep = build_sweep(study, kind, parameter, chosen, case=case, mesh_intervals=k, uncapped=uncapped)
    reporter = _SweepReporter(_console(stderr=True), sweep)
    try:
        result = fit_sweep(run_sweep(sweep, out, force=force, workers=n_workers, scheduler=scheduler,
                                     reporter=reporter), degree=deg)
    except KeyboardInterrupt:
        target = reporter.out or out or "the results file"
        print(f"interrupted: the points finished so far are stored in {target}; run the same command again to "
              "resume", file=sys.stderr)
        raise typer.Exit(130) from None
    console = _console()
    console.print(_points_table(result))
    if kind == "energy":
        if result.fit is not None:
            for line in _fit_lines(result.fit, f"{result.path}:/fits/energy"):
                console.print(escape(line))
        else:
            print(f"no energy fit written: {result.fit_error}", file=sys.stderr)
    if result.failed:
        for s in result.failed:
            print(f"point {s.case_id} {s.status}: {s.ipopt_status + ': ' if s.ipopt_status else ''}{s.message}",
                  file=sys.stderr)
        print(f"{len(result.failed)} of {len(sweep.points)} points are not solved (see above)", file=sys.stderr)
    if result.failed or (kind == "energy" and result.fit is None):
        raise typer.Exit(1)


@sweep_app.command("energy")
def sweep_energy(
    study: Path = _STUDY,
    caps: str = typer.Option(None, "--caps", metavar="E1,E2,...", help="Energy caps per lap, kWh (\"none\": no "
                             "cap). Default: the study's grid of energy_cap_kwh."),
    lo: str = _FROM, hi: str = _TO, step: str = _STEP,
    uncapped: bool = typer.Option(False, "--uncapped", help="Also solve the lap without a cap (solved first): the "
                                  "unconstrained lap time above the fitted domain."),
    degree: str = typer.Option("4", "--degree", metavar="N", help="Degree of the fitted polynomial (eq. 54a: 4)."),
    out: Path = _OUT, workers: str = _WORKERS, scheduler: str = _SCHEDULER, force: bool = _FORCE,
    mesh_intervals: str = _MESH, case: str = _CASE,
) -> None:
    """Lap time against the energy cap (sec. 4.2), then the quartic fit t_lap(E) stored in /fits/energy."""
    _run("energy", study, None, caps, lo, hi, step, out, workers, scheduler, force, mesh_intervals, case,
         uncapped=uncapped, degree=degree)


@sweep_app.command("thermal")
def sweep_thermal(
    study: Path = _STUDY,
    caps: str = typer.Option(None, "--caps", metavar="K1,K2,...", help="Battery temperature-rise caps, K (\"none\": "
                             "no cap). Default: the study's grid of delta_t_cap_k."),
    lo: str = _FROM, hi: str = _TO, step: str = _STEP,
    out: Path = _OUT, workers: str = _WORKERS, scheduler: str = _SCHEDULER, force: bool = _FORCE,
    mesh_intervals: str = _MESH, case: str = _CASE,
) -> None:
    """Lap time against the battery delta-T cap (sec. 4.3.2, fig. 16)."""
    _run("thermal", study, None, caps, lo, hi, step, out, workers, scheduler, force, mesh_intervals, case)


@sweep_app.command("param")
def sweep_param(
    name: str = typer.Argument(..., metavar="NAME", help="A case field (soc0, t_ambient_c, t_batt0_c, "
                               "resistance_scale, ...) or a car parameter (car.mass_kg, car.cooling_scale)."),
    study: Path = _STUDY,
    values: str = typer.Option(None, "--values", metavar="V1,V2,...", help="Values of NAME. Default: the study's "
                               "grid entry for NAME."),
    lo: str = _FROM, hi: str = _TO, step: str = _STEP,
    out: Path = _OUT, workers: str = _WORKERS, scheduler: str = _SCHEDULER, force: bool = _FORCE,
    mesh_intervals: str = _MESH, case: str = _CASE,
) -> None:
    """Lap results against any case field or car parameter (sensitivity to the estimated parameters)."""
    _run("param", study, name, values, lo, hi, step, out, workers, scheduler, force, mesh_intervals, case)


@app.command("fit")
def fit(
    file: Path = typer.Argument(..., metavar="FILE.h5", help="Results file of an energy sweep."),
    degree: str = typer.Option(None, "--degree", metavar="N", help="Refit with this degree (default: print the "
                               "stored fit, or fit a quartic if there is none)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object instead of text."),
) -> None:
    """Print the energy curve t_lap(E) of a results file, or (re)fit it from the file's cases and store it."""
    from fe_strategy.strategy.curve_store import fit_file, read_stored_fit, store_fit
    from fe_strategy.study import store as results

    deg = _whole_number(degree, "--degree", 1, 10)
    results.check_results_file(file)
    stored = read_stored_fit(file)
    action = "stored"
    if stored is None or deg is not None:
        known = set(results.case_ids(file))
        ids = stored.case_ids if stored is not None and stored.case_ids and set(stored.case_ids) <= known else None
        stored = fit_file(file, degree=4 if deg is None else deg, case_ids=ids)
        store_fit(file, stored)
        action = "fitted"
    if as_json:
        typer.echo(json.dumps({"file": str(file), "action": action, **stored.to_dict()}, allow_nan=False))
        return
    console = _console()
    for line in _fit_lines(stored, f"{file}:/fits/energy ({action})"):
        console.print(escape(line))
    if stored.points is not None:
        table = Table(title="points", title_justify="left")
        for col in ("case", "cap [kWh]", "energy used [kWh]", "lap time [s]", "cap binding", "residual [s]"):
            table.add_column(escape(col), justify="left" if col in ("case", "cap binding") else "right")
        p = stored.points
        for i, cid in enumerate(stored.case_ids):
            cap = p.energy_cap_kwh[i]
            table.add_row(escape(cid), "none" if not math.isfinite(cap) else f"{cap:g}", f"{p.energy_used_kwh[i]:.4f}",
                          f"{p.lap_time_s[i]:.3f}", "yes" if p.binding[i] else "no (excluded)",
                          _fmt(float(p.residual_s[i]), "+.4f"))
        console.print(table)
