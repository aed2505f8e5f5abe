"""``plan_race_dp``: the race plan from a race file and a lap surrogate (``fe_strategy.strategy.race``)."""

from __future__ import annotations

import math
import time

from fe_strategy.errors import OptionError
from fe_strategy.strategy.race.plan import NoPlanError, PlannedLaps, PlanState, RacePlan
from fe_strategy.strategy.race.polish import polish
from fe_strategy.strategy.race.search import plan_with_soc_map
from fe_strategy.strategy.race.setup import RaceSetup, make_setup, open_circuit_kwh, pack_note
from fe_strategy.strategy.race.verdict import no_plan_verdict, plan_verdict
from fe_strategy.strategy.surrogate import Surrogate

__all__ = ["REFINE_TOL_S", "plan_race_dp"]

#: Refining the grids must change the race time by less than this, s.
REFINE_TOL_S = 0.1
#: A lap ending this close below the temperature limit counts as one where the limit binds, K.
BINDING_LIMIT_K = 0.05


def _solve(spec, sur: Surrogate, start: PlanState, energy_step_kwh: float, temperature_step_k: float,
           attack: bool, t_limit_c: float | None) -> tuple[RaceSetup, PlannedLaps, int, dict]:
    """Set-up, DP with the SOC map taken along the plan, polish: (set-up, laps, lap count, polish summary).
    Without a plan, a NoPlanError saying which limit makes the race infeasible, with numbers."""
    setup = make_setup(spec, sur, start, energy_step_kwh, temperature_step_k, attack, t_limit_c)
    try:
        setup, laps, n = plan_with_soc_map(setup)
    except NoPlanError as exc:
        verdict = no_plan_verdict(setup)
        raise NoPlanError(f"{exc}: {verdict.text}; raise the usable energy or the temperature limit, or widen the "
                          "surrogate's domain", verdict) from None
    laps, summary = polish(setup, laps, n)
    return setup, laps, n, summary


def _notes(setup: RaceSetup, laps: PlannedLaps) -> list[str]:
    """The set-up's notes, and why the plan is what it is: a pack that cannot deliver the usable energy, a
    temperature limit that binds."""
    notes = list(setup.notes)
    coarse = setup.surrogate.meta.get("coarse")
    if coarse:
        notes.append(f"the surrogate is a coarse build (`surrogate build --coarse`: {coarse['mesh_intervals']} mesh "
                     f"intervals, energy caps {', '.join(f'{e:g}' for e in coarse['energy_caps_kwh'])} kWh): for "
                     "tests and quick looks, not for the race's numbers")
    if setup.energy_floor_kwh > 0:
        notes.append(pack_note(setup, open_circuit_kwh(setup)))
    hot = [lap.lap for lap in laps if setup.t_batt_limit_c is not None
           and lap.t_batt_end_c > setup.t_batt_high_c - BINDING_LIMIT_K]
    if hot:
        notes.append(f"the battery temperature limit {setup.t_batt_high_c:g} degC binds at the end of lap(s) "
                     f"{', '.join(map(str, hot))}: the plan lowers the energy of the laps before it to stay below it")
    return notes


def _refinement(plan: RacePlan, laps: PlannedLaps, n: int, summary: dict, fine: tuple) -> dict:
    """The refinement check: the plan made again on grids twice as fine; the race-time change must be below
    REFINE_TOL_S."""
    _, laps_f, n_f, summary_f = fine
    change = (laps_f[-1].crossing_s - plan.race_time_s) if n_f == n else math.nan
    dp_change = (summary_f["dp_race_time_s"] - summary["dp_race_time_s"]) if n_f == n else math.nan
    return {"energy_step_kwh": plan.grid["energy_step_kwh"] / 2,
            "temperature_step_k": plan.grid["temperature_step_k"] / 2, "laps": n_f,
            "race_time_s": laps_f[-1].crossing_s, "race_time_change_s": change, "dp_race_time_change_s": dp_change,
            "same_attack_laps": [lap.lap for lap in laps_f if lap.attack_start] ==
            [lap.lap for lap in laps if lap.attack_start],
            "ok": n_f == n and abs(change) < REFINE_TOL_S}


def plan_race_dp(spec, sur: Surrogate, start: PlanState | None = None, *, attack: bool = True,
                 t_limit_c: float | None = None, no_limit: bool = False, energy_step_kwh: float | None = None,
                 temperature_step_k: float | None = None, refine: bool | None = None) -> RacePlan:
    """Most laps, then the least race time, by DP over laps (``fe_strategy.strategy.race``); ``start``: re-plan
    from there.

    ``attack=False`` forbids attack mode; ``t_limit_c`` overrides the temperature limit, ``no_limit`` drops it.
    """
    t_begin = time.perf_counter()
    start = start or PlanState()
    if start.lap < 1:
        raise OptionError("from_lap", f"{{option}} {start.lap}: laps count from 1")
    energy_step = energy_step_kwh or spec.dp.energy_step_kwh
    temperature_step = temperature_step_k or spec.dp.temperature_step_k
    if no_limit:
        spec = spec.model_copy(update={"race": spec.race.model_copy(update={"t_batt_limit_c": None})})
    setup, laps, n, summary = _solve(spec, sur, start, energy_step, temperature_step, attack, t_limit_c)
    margins = laps.margins
    plan = RacePlan(n, laps[-1].crossing_s if laps else start.time_s, spec.race.usable_energy_kwh,
                    setup.t_batt_limit_c, laps, start.lap, start.time_s, _notes(setup, laps),
                    grid={"energy_step_kwh": energy_step, "temperature_step_k": temperature_step,
                          "attack_laps_per_activation": setup.laps_per_attack,
                          "dp_margin_below_limit_k": margins[0], "dp_margin_above_floor_soc": margins[1],
                          "polish": summary},
                    soc_floor=spec.race.soc_floor,
                    limit=plan_verdict(setup, laps, margins, summary.get("polished", False)))
    if refine if refine is not None else spec.dp.refine_check:
        fine = _solve(spec, sur, start, energy_step / 2, temperature_step / 2, attack, t_limit_c)
        plan.refinement = _refinement(plan, laps, n, summary, fine)
        if not plan.refinement["ok"]:
            plan.notes.append(f"refining the DP grids changed the result ({fine[2]} laps, "
                              f"{plan.refinement['race_time_change_s']:+.3f} s): use finer [dp] steps")
    plan.solve_time_s = time.perf_counter() - t_begin
    return plan
