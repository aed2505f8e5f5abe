"""`fe-strategy compare LOG.csv RESULTS.h5 --case ID`: a logged lap against a solved one (no logic here).

The logic is in fe_strategy.data.logged_lap (reading the log), fe_strategy.report.compare (the comparison)
and fe_strategy.plots.compare (the figure).
"""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from fe_strategy.cli.app import app


def _console() -> Console:
    # Piped output (logs, make) gets a wide table instead of rich's 80-column default.
    console = Console()
    return console if console.is_terminal else Console(width=180)


def _pair(log: float | None, opt: float | None, spec: str = ".0f") -> str:
    def one(v):
        return "-" if v is None else format(v, spec)

    return f"{one(log)} / {one(opt)}"


def comparison_table(comp) -> Table:
    from fe_strategy.report.compare import BRAKE_DECEL_MS2

    has_energy = comp.energy_log_kwh is not None
    table = Table(title=f"{comp.log_path} against {comp.case_id} ({comp.results_path}) on {comp.track}",
                  title_justify="left",
                  caption="log / optimal; delta = log - optimal: + time lost, - gained; segment Tk runs from the "
                  "previous corner's exit to corner k's exit, S/F from the last exit to the line; braking point: "
                  f"deceleration above {BRAKE_DECEL_MS2 / 9.81:.1f} g before the corner's minimum speed")
    cols = ["segment", "s [m]", "entry [km/h]", "min [km/h]", "exit [km/h]", "braking point s [m]",
            "time log [s]", "time opt [s]", "delta [s]"]
    if has_energy:
        cols += ["energy log / opt [kWh]"]
    for col in cols:
        table.add_column(escape(col), justify="left" if col == "segment" else "right")
    corners = {c.segment: c for c in comp.corners}
    for seg in comp.segments:
        c = corners.get(seg.name)
        speeds = ([_pair(c.entry_log_kmh, c.entry_opt_kmh), _pair(c.min_log_kmh, c.min_opt_kmh),
                   _pair(c.exit_log_kmh, c.exit_opt_kmh), _pair(c.brake_log_s_m, c.brake_opt_s_m)]
                  if c else ["", "", "", ""])
        row = [seg.name, f"{seg.s_start_m:.0f}-{seg.s_end_m:.0f}", *speeds, f"{seg.time_log_s:.3f}",
               f"{seg.time_opt_s:.3f}", f"{seg.delta_s:+.3f}"]
        if has_energy:
            row.append(_pair(seg.energy_log_kwh, seg.energy_opt_kwh, ".4f"))
        table.add_row(*row)
    table.add_section()
    total = ["lap", f"0-{comp.length_m:.0f}", "", "", "", "", f"{comp.lap_time_log_s:.3f}",
             f"{comp.lap_time_opt_s:.3f}", f"{comp.delta_s:+.3f}"]
    if has_energy:
        total.append(_pair(comp.energy_log_kwh, comp.energy_opt_kwh, ".4f"))
    table.add_row(*total)
    return table


@app.command("compare")
def compare(
    log: Path = typer.Argument(..., metavar="LOG.csv", help="A logged lap (CSV, MoTeC i2 export or plain; "
                               "docs/logged-laps.md)."),
    file: Path = typer.Argument(..., metavar="RESULTS.h5", help="Results file written by `fe-strategy solve`."),
    case: str = typer.Option(..., "--case", metavar="ID", help="The solved case to compare the log with."),
    figure: Path = typer.Option(None, "--figure", metavar="PATH", help="Write the figure (speed overlay, time "
                                "delta, corner labels) here (.png, .pdf, .svg)."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of the table."),
) -> None:
    """A logged lap against a solved one: speeds, braking points and time lost or gained corner by corner,
    segments that add up to the lap-time difference, energy per segment where the log has RESS power."""
    from fe_strategy.report.compare import compare_from_file, write_figure

    comp = compare_from_file(log, file, case)
    written = write_figure(comp, figure) if figure is not None else None
    if as_json:
        out = comp.to_dict()
        if written is not None:
            out["figure"] = str(written)
        typer.echo(json.dumps(out, allow_nan=False))
        return
    console = _console()
    console.print(comparison_table(comp))
    console.print(escape(f"log lap {comp.lap_time_log_s:.3f} s, optimal {comp.lap_time_opt_s:.3f} s: "
                         f"{comp.delta_s:+.3f} s ({comp.time_source})"))
    console.print(escape(f"distance: {comp.channels.get('s_m', '')}; speed: {comp.channels.get('speed_ms', '')}"))
    if written is not None:
        console.print(escape(f"wrote {written}"))
