"""`fe-strategy solve | show | plot | export`: studies of lap solves and their results file (no logic here).

The logic is in fe_strategy.study.runner (solving), fe_strategy.study.store (the HDF5 file), fe_strategy.report.figures
(figures) and fe_strategy.report.sectors (the sector sheet).
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn
from rich.table import Table

from fe_strategy.cli.app import app
from fe_strategy.errors import UserError


def _console(stderr: bool = False) -> Console:
    # Piped output (logs, make) gets a wide table instead of rich's 80-column default.
    console = Console(stderr=stderr)
    return console if console.is_terminal else Console(stderr=stderr, width=180)


def _whole_number(text: str | None, option: str, low: int, high: int) -> int | None:
    """Numbers come in as text so that a bad one is the project's one-line error, not click's box."""
    if text is None:
        return None
    try:
        value = int(str(text).strip())
    except ValueError:
        value = None
    if value is None or not low <= value <= high:
        raise UserError(f"{option}: {text!r} is not allowed; give a whole number in [{low}, {high}]")
    return value


def _fmt(value, spec: str) -> str:
    return "-" if value is None or (isinstance(value, float) and not math.isfinite(value)) else format(value, spec)


def case_line(summary, indent: str = "") -> str:
    """One rich-markup line for a finished case: status, lap, energy, iterations, time, warm start."""
    start = f"warm from {summary.warm_start_from}" if summary.warm_start_from else "cold"
    if summary.copied_from:
        start = f"the same case as {summary.copied_from}, solved there"
    if summary.ok:
        return (f"{indent}[green]{escape(summary.case_id)}[/green] {summary.status}: lap {summary.lap_time_s:.3f} s, "
                f"{summary.energy_kwh:.3f} kWh; {summary.iterations} it, {summary.solve_time_s:.1f} s ({start})")
    return (f"{indent}[red]{escape(summary.case_id)}[/red] {summary.status}: {escape(summary.message)}; "
            f"{summary.iterations} it, {_fmt(summary.solve_time_s, '.1f')} s ({start})")


def summary_table(summaries, title: str, sources: dict[str, str] | None = None) -> Table:
    """The case table of `solve` and `show`: figures for results, status and message for the rest."""
    table = Table(title=title, title_justify="left")
    for col, justify in (("case", "left"), ("status", "left"), ("lap time [s]", "right"),
                         ("energy used [kWh]", "right"), ("regen [kWh]", "right"), ("delta-T [K]", "right"),
                         ("peak heat [kW]", "right"), ("solve time [s]", "right"), ("iterations", "right"),
                         ("warm start", "left"), ("note", "left")):
        table.add_column(escape(col), justify=justify, overflow="fold")
    for s in summaries:
        ok = s.ok
        status = s.status if ok else f"[bold red]{s.status}[/bold red]"
        if sources and sources.get(s.case_id):
            status += f" ({sources[s.case_id]})"
        figures = [_fmt(s.lap_time_s, ".3f"), _fmt(s.energy_kwh, ".3f"), _fmt(s.regen_kwh, ".3f"),
                   _fmt(s.delta_t_k, ".3f"), _fmt(s.peak_heat_kw, ".2f")] if ok else ["-"] * 5
        note = "" if s.status == "optimal" else f"{s.ipopt_status}: {s.message}" if s.ipopt_status else s.message
        if s.start_spread_s is not None:
            note = (note + "; " if note else "") + f"cold-start spread {s.start_spread_s:.3f} s"
        elif s.guess_spread_s is not None:
            refined = ", ".join(st["line"] for st in s.starts if st.get("refined"))
            note = (note + "; " if note else "") + f"guess-lap spread {s.guess_spread_s:.3f} s, {refined} refined"
        start = f"copy of {s.copied_from}" if s.copied_from else (s.warm_start_from or "cold")
        table.add_row(escape(s.case_id), status, *figures, _fmt(s.solve_time_s, ".1f"), str(s.iterations),
                      escape(start), escape(note))
    return table


class _RichReporter:
    """Progress of `solve`: a bar with the cases being solved, the last result and the elapsed time, and
    one line per finished case and per boundary re-solve (also in logs, where the bar is not drawn)."""

    def __init__(self, console: Console):
        self.console = console
        self.progress: Progress | None = None
        self.task = None
        self.running: list[str] = []
        self.t0 = time.perf_counter()
        self.out = None

    def begin(self, study, todo, reused, out) -> None:
        self.out = out
        mesh = study.mesh
        self.console.print(f"study [bold]{escape(study.name)}[/bold]: {len(study.cases)} cases on "
                           f"{escape(study.track.name)}, mesh {mesh.intervals} x {mesh.degree}; "
                           f"{len(reused)} already in {escape(str(out))}, {len(todo)} to solve")
        if not todo:
            return
        self.progress = Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(),
                                 MofNCompleteColumn(), TextColumn("{task.fields[last]}"), TimeElapsedColumn(),
                                 console=self.console)
        self.progress.start()
        self.task = self.progress.add_task("starting", total=len(todo), last="")

    def _describe(self) -> str:
        return ("solving " + ", ".join(self.running)) if self.running else "waiting"

    def case_started(self, case_id, warm_start_from) -> None:
        self.running.append(case_id)
        if self.progress is not None:
            self.progress.update(self.task, description=escape(self._describe()))

    def case_finished(self, summary) -> None:
        if summary.case_id in self.running:
            self.running.remove(summary.case_id)
        line = case_line(summary)
        if self.progress is not None:
            self.progress.console.print(line)
            self.progress.update(self.task, advance=1, description=escape(self._describe()),
                                 last=escape(f"last: {summary.case_id} {summary.status}, {summary.iterations} it"))
        else:
            self.console.print(line)

    def _print(self, line: str) -> None:
        (self.progress.console if self.progress is not None else self.console).print(line)

    def resolve_started(self, case_id, warm_start_from, kind) -> None:
        self.running.append(f"{case_id} from {warm_start_from}")
        if self.progress is not None:
            self.progress.update(self.task, description=escape("re-solving " + ", ".join(self.running)))

    def case_resolved(self, case_id, lap_time_s, previous_lap_time_s, improved, kind, warm_start_from) -> None:
        self.running = [r for r in self.running if not r.startswith(f"{case_id} from ")]
        got = "did not converge" if lap_time_s is None else f"lap {lap_time_s:.3f} s"
        verdict = "faster: replaced" if improved else "kept"
        what = (f"boundary re-solve {case_id}" if kind == "polish"
                else f"inclusion re-solve {case_id} from {warm_start_from} (tighter limits)")
        self._print(escape(f"{what}: {got} (stored {previous_lap_time_s:.3f} s), {verdict}"))
        if self.progress is not None:
            self.progress.update(self.task, description=escape(self._describe()))

    def end(self) -> None:
        if self.progress is not None:
            self.progress.stop()
            self.progress = None


@app.command("solve")
def solve(
    study: Path = typer.Argument(..., metavar="STUDY.toml", help="Study file (docs/study-runner.md)."),
    out: Path = typer.Option(None, "--out", metavar="FILE.h5",
                             help="Results file (default results/<study name>.h5)."),
    force: bool = typer.Option(False, "--force", help="Solve every case again, even those already in the file."),
    workers: str = typer.Option("1", "--workers", metavar="N", help="Local worker processes (each its own NLP)."),
    mesh_intervals: str = typer.Option(None, "--mesh-intervals", metavar="K",
                                       help="Override the study's mesh intervals (quick runs; the default output "
                                       "is then results/<name>_k<K>.h5)."),
) -> None:
    """Solve every case of a study, resuming where a previous run stopped; exit 1 if any case failed."""
    from fe_strategy.study.runner import run_study

    n_workers = _whole_number(workers, "--workers", 1, 256)
    k = _whole_number(mesh_intervals, "--mesh-intervals", 8, 20000)
    reporter = _RichReporter(_console(stderr=True))
    try:
        run = run_study(study, out, force=force, workers=n_workers, mesh_intervals=k, reporter=reporter)
    except KeyboardInterrupt:
        target = reporter.out or out or "the results file"
        print(f"interrupted: the cases finished so far are stored in {target}; run the same command again to "
              "resume", file=sys.stderr)
        raise typer.Exit(130) from None
    sources = {cid: "stored" for cid in run.reused}
    console = _console()
    console.print(summary_table(run.summaries, f"{run.study.name}: {run.path}", sources))
    if run.other_cases:
        console.print(f"note: {run.path} also holds {len(run.other_cases)} case(s) not in this study: "
                      f"{escape(', '.join(run.other_cases))}")
    if run.failed:
        for s in run.failed:
            print(f"case {s.case_id} {s.status}: {s.ipopt_status + ': ' if s.ipopt_status else ''}{s.message}",
                  file=sys.stderr)
        print(f"{len(run.failed)} of {len(run.summaries)} cases are not solved (see above)", file=sys.stderr)
        raise typer.Exit(1)


def _sheet_table(sheet) -> Table:
    table = Table(title=f"{sheet.case_id}: sectors by {sheet.definition}", title_justify="left",
                  caption="lift-and-coast: neither drive nor brake pedal (regen paddle allowed); lift points: drive "
                  "torque to zero before a braking zone, coast = distance to the brake")
    for col in ("sector", "s start [m]", "s end [m]", "corners", "time [s]", "energy used [kWh]", "propel [kWh]",
                "regen [kWh]", "lift&coast [m]", "v min [km/h]", "v max [km/h]",
                "lift points: s [m] @ km/h, coast [m]"):
        table.add_column(escape(col), justify="left" if col in ("sector", "corners") or col.startswith("lift p")
                         else "right")
    for sec in sheet.sectors:
        lifts = "; ".join(f"{p.s_m:.0f} @ {p.speed_kmh:.0f}, {p.coast_m:.0f}" for p in sec.lift_points)
        table.add_row(sec.name, f"{sec.s_start_m:.0f}", f"{sec.s_end_m:.0f}", ",".join(map(str, sec.corners)),
                      f"{sec.time_s:.3f}", f"{sec.energy_kwh:.4f}", f"{sec.propel_kwh:.4f}", f"{sec.regen_kwh:.4f}",
                      f"{sec.lift_and_coast_m:.0f}", f"{sec.min_speed_kmh:.0f}", f"{sec.max_speed_kmh:.0f}", lifts)
    table.add_section()
    table.add_row("lap", "", "", "", f"{sheet.lap_time_s:.3f}", f"{sheet.energy_kwh:.4f}", f"{sheet.propel_kwh:.4f}",
                  f"{sheet.regen_kwh:.4f}", f"{sheet.lift_and_coast_m:.0f}", "", "", f"{len(sheet.lift_points)} lifts")
    return table


def _sensitivity_table(summ) -> Table:
    table = Table(title=f"{summ.case_id}: lap-time sensitivities (envelope theorem, from the solve's multipliers)",
                  title_justify="left", caption="a parameter that is not binding (a cap that is not reached) has 0")
    for col in ("parameter", "d lap time / d parameter", "unit", "typical change", "lap time change [s]"):
        table.add_column(escape(col), justify="left" if col in ("parameter", "unit", "typical change") else "right")
    rows = summ.sensitivity_rows()
    if not summ.ok or not rows:
        raise UserError(f"case {summ.case_id!r}: no sensitivities (status {summ.status}"
                        + ("" if summ.ok else f": {summ.message}") + "; a solved lap carries them)")
    for name, value, unit, effect, change in rows:
        table.add_row(name, f"{value + 0.0:.6g}", escape(unit), escape(change), f"{effect + 0.0:+.4f}")
    return table


def _case_details(summ) -> Table:
    table = Table(title=f"case {summ.case_id}", title_justify="left", show_header=False)
    table.add_column("field")
    table.add_column("value", overflow="fold")
    for key, value in summ.to_json().items():
        if key == "sensitivity":
            table.add_row(key, "show --case ID --sensitivity")
            continue
        table.add_row(key, escape("-" if value is None else f"{value:g}" if isinstance(value, float) else str(value)))
    table.add_row("spec_hash", summ.spec_hash)
    return table


@app.command("show")
def show(
    file: Path = typer.Argument(..., metavar="FILE.h5", help="Results file written by `fe-strategy solve`."),
    n_sectors: list[str] | None = typer.Argument(None, metavar="[N]", hidden=True,
                                                 help="With --sectors: N equal sectors."),
    case: str = typer.Option(None, "--case", metavar="ID", help="One case: its details, or its sectors."),
    sectors: bool = typer.Option(False, "--sectors", help="Per-sector sheet of --case (between corner exits, "
                                 "or `--sectors N`: N equal sectors)."),
    sensitivity: bool = typer.Option(False, "--sensitivity", help="The lap-time sensitivities of --case, "
                                     "largest effect of a typical change first."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of a table."),
) -> None:
    """The case table of a results file, one case's details, its sector sheet (--sectors [N]) or its lap-time
    sensitivities (--sensitivity)."""
    from fe_strategy.study import store as results

    if n_sectors and not sectors:
        raise UserError(f"show: unexpected argument(s) {' '.join(n_sectors)}; a number of sectors goes after "
                        "--sectors (show FILE.h5 --case ID --sectors N)")
    if n_sectors and len(n_sectors) > 1:
        raise UserError(f"--sectors: {' '.join(n_sectors)}: give one number of sectors")
    if sectors:
        from fe_strategy.report.sectors import MAX_SECTORS, sheet_from_file

        if case is None:
            raise UserError("--sectors: give the case with --case ID")
        n = _whole_number(n_sectors[0], "--sectors", 1, MAX_SECTORS) if n_sectors else None
        results.check_results_file(file)
        sheet = sheet_from_file(file, case, n)
        if as_json:
            typer.echo(json.dumps(sheet.to_dict()))
        else:
            _console().print(_sheet_table(sheet))
        return
    if sensitivity and case is None:
        raise UserError("--sensitivity: give the case with --case ID")
    summaries = results.read_summaries(file, [case] if case else None)
    if sensitivity and not as_json:
        _console().print(_sensitivity_table(summaries[0]))
        return
    if as_json:
        typer.echo(json.dumps([s.to_json() for s in summaries], allow_nan=False))
        return
    console = _console()
    if case:
        console.print(_case_details(summaries[0]))
    console.print(summary_table(summaries, str(file)))
    if not summaries:
        console.print("no cases in the file yet")
    spreads = [(s.start_spread_s, s.case_id) for s in summaries if s.start_spread_s is not None]
    if spreads:
        spread, worst = max(spreads)
        console.print(escape(f"cold starts: {len(spreads)} cases solved from {len(summaries[0].starts) or 2}+ "
                             f"starts; largest spread {spread:.3f} s ({worst}), the fastest start kept"))
    ranked = [(s.guess_spread_s, s.case_id) for s in summaries
              if s.start_spread_s is None and s.guess_spread_s is not None]
    if ranked:
        spread, worst = max(ranked)
        console.print(escape(f"ranked cold starts: {len(ranked)} cases refined from the fastest guess lap; largest "
                             f"guess-lap spread {spread:.3f} s ({worst})"))


@app.command("plot")
def plot(
    file: Path = typer.Argument(..., metavar="FILE.h5", help="Results file written by `fe-strategy solve`."),
    cases: list[str] | None = typer.Option(None, "--case", metavar="ID",
                                           help="A case to draw (repeat for more; default: every result)."),
    output: Path = typer.Option(..., "-o", "--output", metavar="DIR", help="Folder for the PNG figures."),
) -> None:
    """Figures of the solved laps, cases overlaid: map, speed, torques, thermal, G-G, energy, time delta; and
    the energy fit (points, curve, residuals) when the file holds one (`fe-strategy sweep energy`)."""
    from fe_strategy.report.figures import plot_fit, plot_results

    report = plot_results(file, list(cases) if cases else None, output)
    for cid, why in report.skipped:
        print(f"note: skipped case {cid} ({why})", file=sys.stderr)
    fit_png = plot_fit(file, output)
    for path in [*report.written, *([fit_png] if fit_png else [])]:
        typer.echo(f"wrote {path}")


@app.command("export")
def export(
    file: Path = typer.Argument(..., metavar="FILE.h5", help="Results file written by `fe-strategy solve`."),
    case: str = typer.Option(..., "--case", metavar="ID", help="The case to export."),
    output: Path = typer.Option(..., "-o", "--output", metavar="FILE.csv", help="CSV file to write."),
) -> None:
    """Every channel of a case against distance and time as CSV (units in the header), for MoTeC i2 or a
    spreadsheet."""
    from fe_strategy.study.store import export_csv

    path, rows, cols = export_csv(file, case, output)
    typer.echo(f"wrote {path} ({rows} rows, {cols} columns)")
