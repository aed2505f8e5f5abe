"""`fe-strategy race-plan`: laps and energy per lap for a race (eq. 54b), optionally with a stop (eq. 55)."""

from __future__ import annotations

import json

import typer
from rich.console import Console
from rich.table import Table

from fe_strategy.cli.app import app
from fe_strategy.strategy.energy_curve import EnergyCurve
from fe_strategy.strategy.stint_options import plan_from_options
from fe_strategy.strategy.stint_plan import StintPlan

# Numbers are taken as text and checked by the analysis module, so that a bad value gives the
# project's one-line error rather than click's usage box.


@app.command("race-plan")
def race_plan(
    curve: str = typer.Option(None, "--curve", metavar="FILE.h5", help="Results file with an energy fit."),
    coeffs: str = typer.Option(
        None, "--coeffs", metavar="A,B,C,D,E", help="Curve coefficients, highest power first (eq. 54a)."
    ),
    domain: str = typer.Option(
        None, "--domain", metavar="LO,HI", help="Energy per lap (kWh) the curve was fitted on; with --coeffs."
    ),
    unconstrained_lap_s: str = typer.Option(
        None, "--unconstrained-lap-s", metavar="S", help="Lap time above the domain (cap not binding)."
    ),
    energy_kwh: str = typer.Option(
        None, "--energy-kwh", metavar="KWH", help="Required: race energy (52 Gen2, 51 Gen3)."
    ),
    duration_min: str = typer.Option("45", "--duration-min", metavar="MIN", help="Race length T in minutes."),
    extra_laps: str = typer.Option(
        "0", "--extra-laps", metavar="N", help="Laps after the first crossing after T (1: '45 min + 1 lap')."
    ),
    pitstop: bool = typer.Option(False, "--pitstop", help="Plan one fast-charge stop (eq. 55) too."),
    pit_energy_kwh: str = typer.Option(
        None, "--pit-energy-kwh", metavar="KWH", help="Energy the stop adds (default 4)."
    ),
    pit_time_s: str = typer.Option(
        None, "--pit-time-s", metavar="S", help="Time the stop costs (default 30)."
    ),
    curve_after: str = typer.Option(
        None, "--curve-after", metavar="FILE.h5", help="Energy fit for the laps after the stop."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object instead of a table."),
) -> None:
    """Most laps, then the shortest race, on a lap-time-versus-energy curve."""
    plan, before, after = plan_from_options(
        energy_kwh=energy_kwh,
        curve=curve,
        coeffs=coeffs,
        domain=domain,
        unconstrained_lap_s=unconstrained_lap_s,
        duration_min=duration_min,
        extra_laps=extra_laps,
        pitstop=pitstop,
        pit_energy_kwh=pit_energy_kwh,
        pit_time_s=pit_time_s,
        curve_after=curve_after,
    )
    if as_json:
        typer.echo(json.dumps(plan.to_dict()))
        return
    _print_plan(plan, before, after)


def _stints_text(plan: StintPlan) -> str:
    if not plan.has_stop:
        return f"{plan.laps} x {plan.energy_per_lap_kwh:.4f} kWh"
    first, second = plan.stints
    return (
        f"{first.laps} x {first.energy_per_lap_kwh:.4f} kWh\n"
        f"stop: +{plan.pit_energy_kwh:g} kWh, {plan.pit_time_s:g} s\n"
        f"{second.laps} x {second.energy_per_lap_kwh:.4f} kWh"
    )


def _lap_times_text(plan: StintPlan) -> str:
    if not plan.has_stop:
        return f"{plan.lap_time_s:.3f}"
    first, second = plan.stints
    return f"{plan.lap_time_s:.3f} (mean)\n{first.lap_time_s:.3f} / {second.lap_time_s:.3f}"


def _print_plan(plan: StintPlan, before: EnergyCurve, after: EnergyCurve | None) -> None:
    console = Console()
    extra = f" + {plan.extra_laps} lap{'s' if plan.extra_laps > 1 else ''}" if plan.extra_laps else ""
    table = Table(title=f"Race plan: {plan.energy_kwh:g} kWh, {plan.duration_min:g} min{extra}")
    plans = [plan] if not plan.has_stop else [p for p in (plan.no_stop, plan) if p is not None]
    table.add_column("")
    for p in plans:
        table.add_column("fast-charge stop" if p.has_stop else "no stop", justify="right")

    def row(label: str, cell) -> None:
        table.add_row(label, *(cell(p) for p in plans))

    row("laps", lambda p: str(p.laps))
    row("stints", _stints_text)
    row("energy per lap (kWh)", lambda p: f"{p.energy_per_lap_kwh:.4f}")
    row("lap time (s)", _lap_times_text)
    row("race time (s)", lambda p: f"{p.race_time_s:.3f}")
    row(
        "energy used (kWh)",
        lambda p: f"{p.energy_used_kwh:.3f} of {p.energy_kwh + (p.pit_energy_kwh or 0):g}",
    )
    if plan.has_stop and plan.delta_vs_no_stop_s is not None:
        if plan.laps_vs_no_stop:
            row("vs no stop", lambda p: f"{p.laps_vs_no_stop:+d} lap{'s' if abs(p.laps_vs_no_stop) > 1 else ''}"
                if p.has_stop else "")
        row("vs no stop (s)", lambda p: f"{p.delta_vs_no_stop_s:+.3f}" if p.has_stop else "")
    console.print(table)
    for label, curve in (("curve", before), ("after the stop", after)):
        if curve is not None:
            lo, hi = curve.domain_kwh
            console.print(f"{label}: {curve.format()} on {lo:g}-{hi:g} kWh ({curve.source})")
    for note in dict.fromkeys(n for p in plans for n in p.notes):
        console.print(f"note: {note}")
