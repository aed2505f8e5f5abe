"""`fe-strategy surrogate build` (commands only, no logic).

The logic is in fe_strategy.strategy.surrogate_build (solving the lap grid and fitting) and
fe_strategy.strategy.surrogate (the fitted surrogate); `fe-strategy race` uses it (fe_strategy.cli.race).
"""

from __future__ import annotations

import sys
from pathlib import Path

import typer
from rich.markup import escape
from rich.table import Table

from fe_strategy.cli.app import app
from fe_strategy.cli.solve import _console, _fmt, _RichReporter, _whole_number
from fe_strategy.errors import UserError

surrogate_app = typer.Typer(name="surrogate", help="The lap surrogate behind `fe-strategy race`.",
                            no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False)
app.add_typer(surrogate_app, name="surrogate")

_RACE = typer.Argument(..., metavar="RACE.toml", help="Race file (docs/race-strategy.md).")


@surrogate_app.command("build")
def surrogate_build(
    race: Path = _RACE,
    out: Path = typer.Option(None, "--out", metavar="FILE.h5", help="Surrogate file (default "
                             "results/<race>_surrogate[_coarse][_k<K>].h5)."),
    workers: str = typer.Option(None, "--workers", metavar="N", help="Solver processes on this machine."),
    scheduler: str = typer.Option(None, "--scheduler", metavar="ADDRESS", help="Dask scheduler tcp://HOST:PORT."),
    mesh_intervals: str = typer.Option(None, "--mesh-intervals", metavar="K", help="Coarse mesh for quick runs."),
    force: bool = typer.Option(False, "--force", help="Solve every lap again."),
    coarse: bool = typer.Option(False, "--coarse", help="The race file's coarse grid (fewer energy caps, SOC "
                                "and temperature points, a coarser mesh): for tests and quick looks."),
) -> None:
    """Solve the lap grid of the race file's [surrogate] table (resumable), fit the surrogate, store it."""
    from fe_strategy.strategy.surrogate import OUTPUT_UNITS
    from fe_strategy.strategy.surrogate_build import build_surrogate
    from fe_strategy.study.parallel import check_scheduler_address

    n = _whole_number(workers, "--workers", 1, 256) or 1
    k = _whole_number(mesh_intervals, "--mesh-intervals", 8, 20000)
    if scheduler is not None:
        scheduler = check_scheduler_address(scheduler)
        if workers is not None:
            raise UserError("--workers and --scheduler both given; give one of them")
    reporter = _RichReporter(_console(stderr=True))
    try:
        result = build_surrogate(race, out, workers=n, scheduler=scheduler, mesh_intervals=k, reporter=reporter,
                                 force=force, coarse=coarse)
    except KeyboardInterrupt:
        print("interrupted: the laps solved so far are stored; run the same command again to resume", file=sys.stderr)
        raise typer.Exit(130) from None
    console = _console()
    sur = result.surrogate
    console.print(f"surrogate {escape(str(result.path))}: {result.solved} laps solved, {result.reused} reused, "
                  f"{result.capped_cases} delta-T-capped")
    table = Table(title="fitting error per output", title_justify="left")
    for col in ("mode", "output", "unit", "fit", "inputs", "domain", "rms", "max", "max, E point left out", "points"):
        table.add_column(col)
    for mode, fits in sur.models.items():
        for name, fit in fits.items():
            dom = ", ".join(f"{lo:.4g}-{hi:.4g}" for lo, hi in zip(fit.lo, fit.hi, strict=True))
            kind = "physics" if hasattr(fit, "loo_max_error") else "polynomial"
            free = getattr(fit, "free_rmse", float("nan"))
            if free == free:   # constrained: the free fit rose with energy
                kind = f"polynomial, non-increasing (free fit rms {free:.3g})"
            table.add_row(mode, name, OUTPUT_UNITS.get(name.split(".")[-1], ""), kind, ", ".join(fit.inputs), dom,
                          _fmt(fit.rmse, ".3g"), _fmt(fit.max_error, ".3g"),
                          _fmt(getattr(fit, "loo_max_error", None), ".3g"), str(fit.n_points))
    console.print(table)
    console.print("rms / max: at the stored grid points; 'E point left out': the largest error at an interior "
                  "energy point when the fit is made without it (the interpolation error between energy points, "
                  "at twice the spacing)")
    for cid, why in result.failed:
        print(f"lap {cid}: {why}", file=sys.stderr)
    if result.failed:
        raise typer.Exit(1)
