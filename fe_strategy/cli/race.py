"""`fe-strategy race` (commands only, no logic).

The logic is in fe_strategy.strategy.race (the race DP), fe_strategy.strategy.surrogate (the lap surrogate),
fe_strategy.strategy.race_spec (the race file) and fe_strategy.plots.race (the figure); `fe-strategy surrogate
build` is in fe_strategy.cli.surrogate.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import typer
from rich.markup import escape
from rich.table import Table

from fe_strategy.cli.app import app
from fe_strategy.cli.solve import _console, _fmt, _whole_number
from fe_strategy.errors import UserError

_RACE = typer.Argument(..., metavar="RACE.toml", help="Race file (docs/race-strategy.md).")


def _number(text: str | None, option: str, low: float, high: float) -> float | None:
    if text is None:
        return None
    try:
        value = float(str(text).strip())
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and low <= value <= high):
        raise UserError(f"{option}: {text!r} is not allowed; give a number in [{low:g}, {high:g}]")
    return value


@app.command("race")
def race_cmd(
    race: Path = _RACE,
    surrogate: Path = typer.Option(None, "--surrogate", metavar="FILE.h5", help="Surrogate file (default: the "
                                   "race's)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
    from_lap: str = typer.Option(None, "--from-lap", metavar="K", help="Re-plan from the start of lap K."),
    soc: str = typer.Option(None, "--soc", metavar="X", help="Measured SOC (with --from-lap)."),
    t_batt: str = typer.Option(None, "--t-batt", metavar="DEGC", help="Measured battery temperature."),
    time_s: str = typer.Option(None, "--time-s", metavar="T", help="Race time elapsed at the start of lap K."),
    energy_left: str = typer.Option(None, "--energy-left-kwh", metavar="KWH", help="Usable energy left (default: "
                                    "from the SOC)."),
    attack_left: str = typer.Option(None, "--attack-left", metavar="N", help="Attack activations not yet used."),
    figure: Path = typer.Option(None, "--figure", metavar="FILE.png", help="Figure path (default "
                                "results/<race>_plan.png)."),
    no_refine: bool = typer.Option(False, "--no-refine", help="Skip the refinement check."),
) -> None:
    """Lap-by-lap plan (mode, energy, lap time, SOC, battery temperature) with the most laps in the least time."""
    from fe_strategy.strategy.race import NoPlanError, PlanState, compare_uniform, plan_race_dp
    from fe_strategy.strategy.race_spec import load_race
    from fe_strategy.strategy.surrogate import default_surrogate_path, read_surrogate, surrogate_fingerprint

    spec = load_race(race)
    sur = read_surrogate(surrogate or default_surrogate_path(spec))
    if sur.meta.get("fingerprint") not in (None, surrogate_fingerprint(spec)):
        raise UserError(f"{sur.path}: built for a different car, track, ambient or [surrogate] grid than {race}; "
                        f"rebuild it with `fe-strategy surrogate build {race}`")
    replan = from_lap is not None
    given = {"--soc": soc, "--t-batt": t_batt, "--time-s": time_s, "--energy-left-kwh": energy_left,
             "--attack-left": attack_left}
    if not replan and any(v is not None for v in given.values()):
        raise UserError(f"{next(k for k, v in given.items() if v is not None)} needs --from-lap K")
    start = PlanState()
    if replan:
        lap = _whole_number(from_lap, "--from-lap", 1, 200)
        if lap > 1 and (soc is None or t_batt is None or time_s is None):
            raise UserError("--from-lap needs the measured state: --soc X --t-batt DEGC --time-s T")
        start = PlanState(lap=lap, soc=_number(soc, "--soc", 0.0, 1.0), t_batt_c=_number(t_batt, "--t-batt", -20, 100),
                          time_s=_number(time_s, "--time-s", 0.0, 36000.0) or 0.0,
                          energy_left_kwh=_number(energy_left, "--energy-left-kwh", 0.0, 200.0),
                          attack_left=_whole_number(attack_left, "--attack-left", 0, 5))
    try:
        plan = plan_race_dp(spec, sur, start, refine=False if (no_refine or replan) else None)
    except NoPlanError as exc:
        if as_json and exc.verdict is not None:   # the one line on stderr (exit 2), and why as JSON on stdout
            typer.echo(json.dumps({"error": str(exc), "plan": None, "limit": exc.verdict.to_dict()},
                                  allow_nan=False, default=lambda x: None))
        raise
    if as_json:
        typer.echo(json.dumps(plan.to_dict(), allow_nan=False, default=lambda x: None))
        return
    console = _console()
    table = Table(title=f"{spec.name}: {plan.laps_completed} laps, {plan.race_time_s:.3f} s", title_justify="left")
    for col in ("lap", "mode", "energy [kWh]", "lap time [s]", "at line [s]", "SOC", "T batt [degC]", "note"):
        table.add_column(col, justify="left" if col in ("mode", "note") else "right")
    for lp in plan.plan:
        note = ", ".join(n for n, on in (("attack activated", lp.attack_start), ("fanboost", lp.fanboost),
                                         ("fast charge", lp.fast_charge)) if on)
        table.add_row(str(lp.lap), lp.mode, f"{lp.energy_kwh:.3f}", f"{lp.lap_time_s:.3f}", f"{lp.crossing_s:.1f}",
                      f"{lp.soc_end:.3f}", f"{lp.t_batt_end_c:.2f}", note)
    console.print(table)
    limit = "none" if plan.t_batt_limit_c is None else f"{plan.t_batt_limit_c:g} degC"
    console.print(f"energy used {sum(lp.energy_kwh for lp in plan.plan):.3f} of {plan.usable_energy_kwh:g} kWh; "
                  f"peak battery temperature {plan.peak_t_batt_c:.2f} degC (limit {limit}); "
                  f"SOC at the end {plan.plan[-1].soc_end:.3f} (floor {spec.race.soc_floor:g}); "
                  f"planned in {plan.solve_time_s:.2f} s")
    if plan.limit is not None:
        console.print(f"what limits the plan: {escape(plan.limit.text)}")
    pol = plan.grid.get("polish") or {}
    if pol.get("polished"):
        console.print(f"DP (grid {plan.grid['energy_step_kwh']:g} kWh, {plan.grid['temperature_step_k']:g} K) "
                      f"{pol['dp_race_time_s']:.3f} s; energies polished on the surrogate: {pol['race_time_s']:.3f} s "
                      f"({-pol['gain_s']:+.3f} s)")
    if plan.refinement:
        r = plan.refinement
        console.print(f"refinement check (grids {r['energy_step_kwh']:g} kWh, {r['temperature_step_k']:g} K): "
                      f"{r['laps']} laps, race time change {_fmt(r['race_time_change_s'], '+.3f')} s "
                      f"({'ok, < 0.1 s' if r['ok'] else 'NOT below 0.1 s'}; the DP before the polish "
                      f"{_fmt(r['dp_race_time_change_s'], '+.3f')} s; attack laps "
                      f"{'the same' if r['same_attack_laps'] else 'different'})")
    uni = compare_uniform(spec, sur, plan)
    if "error" in uni:
        console.print(f"uniform plan (race-plan): {escape(uni['error'])}")
    else:
        console.print(f"uniform plan of race-plan (eq. 54b, no thermal limit): {uni['laps']} laps at "
                      f"{uni['energy_per_lap_kwh']:.3f} kWh, {uni['race_time_s']:.3f} s; this plan "
                      f"{uni['delta_laps']:+d} laps, {uni['delta_race_time_s']:+.3f} s")
        on = uni["uniform_on_the_pack"]
        where = []
        if on["below_floor_from_lap"] is not None:
            where.append(f"below the SOC floor {spec.race.soc_floor:g} from lap {on['below_floor_from_lap']}")
        if on["above_limit_from_lap"] is not None:
            where.append(f"above {spec.race.t_batt_limit_c:g} degC from lap {on['above_limit_from_lap']}")
        cut = "" if on["laps_evaluated"] >= uni["laps"] else f" (the surrogate's domain ends after lap " \
            f"{on['laps_evaluated']})"
        console.print(f"  the uniform plan on the modelled pack: SOC {on['soc_end']:.3f} and {on['peak_t_batt_c']:.1f} "
                      f"degC after lap {on['laps_evaluated']}{cut}" + (f"; {', '.join(where)}" if where else ""))
        for d in uni["differences"][:40]:
            console.print(f"  lap {d['laps']}: {escape(d['why'])}")
    for note in plan.notes:
        console.print(f"note: {escape(note)}")
    from fe_strategy.plots.race import plot_race

    path = plot_race(plan, figure or Path("results") / f"{spec.name}_plan.png",
                     uniform_kwh=None if "error" in uni else uni["energy_per_lap_kwh"])
    console.print(f"figure: {escape(str(path))}")
