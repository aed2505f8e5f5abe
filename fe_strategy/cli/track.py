"""`fe-strategy track ...` commands: list, info, plot, summary (no logic here)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from fe_strategy.cli.app import app

track_app = typer.Typer(help="Circuits: list, inspect and plot the track model.", no_args_is_help=True)
app.add_typer(track_app, name="track")

# (summary key, column heading, format) in `track info` / `track summary` order.
_FIELDS = (
    ("length_m", "length [m]", "{:.1f}"),
    ("total_turning_rad", "turning [rad]", "{:.6f}"),
    ("min_radius_m", "min R [m]", "{:.1f}"),
    ("corners", "corners", "{:d}"),
    ("width_min_m", "width min [m]", "{:.2f}"),
    ("width_mean_m", "width mean [m]", "{:.2f}"),
    ("width_max_m", "width max [m]", "{:.2f}"),
    ("smoothing_max_dev_m", "max dev [m]", "{:.3f}"),
    ("smoothing_rms_dev_m", "rms dev [m]", "{:.3f}"),
    ("n_points", "raw points", "{:d}"),
)

_WIDTH_OPTION = typer.Option(None, "--width-m",
                             help="Total usable track width, m (split equally left/right); replaces the "
                             "file's widths, needed for a GPS trace without a sidecar.")


def _console() -> Console:
    # Piped output (make demo, logs) gets a wide table instead of rich's 80-column default.
    console = Console()
    return console if console.is_terminal else Console(width=160)


def _load(name_or_path: str, width_m: float | None):
    from fe_strategy.data.track import load_track

    return load_track(name_or_path, width_m=width_m)


@track_app.command("list")
def list_tracks() -> None:
    """List the shipped circuits with length and source."""
    from fe_strategy.data.track import shipped_tracks

    table = Table(title="shipped circuits")
    for col in ("name", "length [m]", "title", "source"):
        table.add_column(col, overflow="fold")
    for name in shipped_tracks():
        t = _load(name, None)
        table.add_row(name, f"{t.length_m:.1f}", t.title, t.source)
    _console().print(table)


@track_app.command("info")
def info(name_or_path: str = typer.Argument(..., help="Shipped circuit name, or a .toml/.csv/.json/.geojson"),
         as_json: bool = typer.Option(False, "--json", help="Print one JSON object (the summary) only."),
         width_m: float | None = _WIDTH_OPTION) -> None:
    """Length, turning, tightest radius, corners, widths and smoothing deviation of a circuit."""
    track = _load(name_or_path, width_m)
    summary = track.summary()
    if as_json:
        typer.echo(json.dumps(summary))
        return
    console = _console()
    table = Table(title=f"{track.name}: {track.title}", caption=track.source, show_header=True)
    table.add_column("quantity")
    table.add_column("value", justify="right")
    for key, _, fmt in _FIELDS:
        table.add_row(key, fmt.format(summary[key]))
    console.print(table)
    corners = Table(title=f"corners (|C| > 1/150 1/m), {track.direction} lap")
    for col in ("#", "direction", "s start [m]", "s apex [m]", "s end [m]", "min R [m]", "turn [deg]"):
        corners.add_column(col, justify="right")
    for c in track.corners():
        corners.add_row(str(c.number), c.direction, f"{c.s_start_m:.0f}", f"{c.s_apex_m:.0f}",
                        f"{c.s_end_m:.0f}", f"{c.min_radius_m:.1f}", f"{math.degrees(c.turning_rad):.0f}")
    console.print(corners)


@track_app.command("plot")
def plot(name_or_path: str = typer.Argument(..., help="Shipped circuit name or path to a data file"),
         output: Path = typer.Option(..., "-o", "--output", help="Figure file to write (.png)"),
         width_m: float | None = _WIDTH_OPTION) -> None:
    """Write the map and curvature figure of a circuit."""
    from fe_strategy.plots.track import save_track_figure

    path = save_track_figure(_load(name_or_path, width_m), output)
    typer.echo(f"wrote {path}")


@track_app.command("summary")
def summary(plot_dir: Path | None = typer.Option(None, "--plot-dir",
                                                 help="Also write DIR/<name>.png for each circuit")) -> None:
    """Table of every shipped circuit (the `track info` numbers); optionally their figures."""
    from fe_strategy.data.track import shipped_tracks

    table = Table(title="shipped circuits")
    table.add_column("name")
    for _, heading, _ in _FIELDS:
        table.add_column(heading, justify="right")
    written = []
    for name in shipped_tracks():
        track = _load(name, None)
        summ = track.summary()
        table.add_row(name, *(fmt.format(summ[key]) for key, _, fmt in _FIELDS))
        if plot_dir is not None:
            from fe_strategy.plots.track import save_track_figure

            written.append(save_track_figure(track, plot_dir / f"{name}.png"))
    console = _console()
    console.print(table)
    for path in written:
        console.print(f"wrote {path}")
