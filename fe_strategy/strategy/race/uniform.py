"""The paper's uniform plan (`race-plan`, eq. 54b) on the same surrogate, against the DP plan."""

from __future__ import annotations

from numpy.polynomial import Legendre, Polynomial

from fe_strategy.errors import UserError
from fe_strategy.strategy.energy_curve import EnergyCurve
from fe_strategy.strategy.race.plan import RacePlan
from fe_strategy.strategy.stint_plan import plan_race
from fe_strategy.strategy.surrogate import Surrogate

__all__ = ["compare_uniform", "uniform_curve"]

#: A lap whose energy differs from the uniform plan's by more than this is listed as a difference, kWh.
DIFFERENCE_KWH = 0.02
#: A listed lap ending within this of the temperature limit is said to be held by it, K.
NEAR_LIMIT_K = 1.0
#: The energy differences of a run of laps within this of each other are given as one number, kWh.
SAME_DELTA_KWH = 5e-4


def uniform_curve(sur: Surrogate) -> EnergyCurve:
    """The race-mode lap-time model as an ``EnergyCurve`` (eq. 54a: power basis), its top the uncapped lap."""
    fit = sur.model("race", "lap_time_s")
    lo, hi = fit.lo[0], fit.hi[0]
    poly = Legendre(fit.coef, domain=[lo, hi]).convert(kind=Polynomial)
    return EnergyCurve(coefficients=tuple(poly.coef[::-1]), domain_kwh=(lo, hi), unconstrained_lap_s=float(fit(hi)),
                       unconstrained_energy_kwh=hi, rmse_s=fit.rmse, n_points=fit.n_points, source=str(sur.path))


def _uniform_chain(spec, sur: Surrogate, laps: int, energy_kwh: float) -> dict:
    """SOC and battery temperature along the uniform plan (race mode, E per lap) on the surrogate: where it would
    cross the SOC floor and the temperature limit.  Stops at the edge of the surrogate's domain."""
    race = spec.race
    (s_lo, s_hi), (t_lo, t_hi) = sur.state_domain("race")
    e_lo, e_hi = sur.energy_domain("race")
    e = min(max(energy_kwh, e_lo), e_hi)
    floor_lap = limit_lap = None
    peak = spec.t_batt_start_c
    soc, temp, done = race.soc_start, spec.t_batt_start_c, 0
    for lap in range(1, laps + 1):
        if not (s_lo <= soc <= s_hi and t_lo <= temp <= t_hi):
            break
        d_t = float(sur.delta_t_k("race", e, soc, temp))
        soc -= float(sur.delta_soc("race", e, soc, temp))
        temp += d_t
        peak, done = max(peak, temp), lap
        if floor_lap is None and soc < race.soc_floor:
            floor_lap = lap
        if limit_lap is None and race.t_batt_limit_c is not None and temp > race.t_batt_limit_c:
            limit_lap = lap
    return {"laps_evaluated": done, "soc_end": soc, "peak_t_batt_c": peak, "below_floor_from_lap": floor_lap,
            "above_limit_from_lap": limit_lap}


def _runs(items: list[tuple[int, str, float | None]]) -> list[dict]:
    """Consecutive laps with the same reason as one entry {lap, laps ('a-b'), why}; the energy differences of the
    run (kWh against the uniform plan) are given as a range."""
    runs: list[dict] = []
    for lap, key, delta in items:
        if runs and runs[-1]["key"] == key and runs[-1]["last"] == lap - 1:
            runs[-1]["last"] = lap
            runs[-1]["deltas"].append(delta)
        else:
            runs.append({"lap": lap, "last": lap, "key": key, "deltas": [delta]})
    out = []
    for run in runs:
        laps = str(run["lap"]) if run["last"] == run["lap"] else f"{run['lap']}-{run['last']}"
        deltas = [x for x in run["deltas"] if x is not None]
        energy = ""
        if deltas:
            lo, hi = min(deltas), max(deltas)
            energy = f"energy {lo:+.3f} kWh" if abs(hi - lo) < SAME_DELTA_KWH else \
                f"energy {deltas[0]:+.3f} to {deltas[-1]:+.3f} kWh"
        out.append({"lap": run["lap"], "laps": laps, "why": ", ".join(x for x in (run["key"], energy) if x)})
    return out


def _why(plan: RacePlan, lap, uniform_kwh: float) -> tuple[str, float | None]:
    """Why a lap of the DP plan differs from the uniform plan, and its energy difference (None if small)."""
    why = []
    if lap.mode == "attack":
        why.append("attack mode")
    if lap.mode in ("fcy", "safety_car"):
        why.append(lap.mode.replace("_", " "))
    if lap.fast_charge:
        why.append("fast-charge stop")
    if lap.fanboost:
        why.append("fanboost")
    delta = None
    if abs(lap.energy_kwh - uniform_kwh) > DIFFERENCE_KWH and lap.mode in ("race", "attack"):
        delta = lap.energy_kwh - uniform_kwh
        if plan.t_batt_limit_c is not None and lap.t_batt_end_c > plan.t_batt_limit_c - NEAR_LIMIT_K:
            why.append("battery within 1 K of its temperature limit")
    return ", ".join(why), delta


def compare_uniform(spec, sur: Surrogate, plan: RacePlan) -> dict:
    """The uniform plan of `race-plan` (eq. 54b, same race, no thermal limit) against the DP plan, and what the
    uniform plan would do to the modelled pack (SOC and temperature along it on the surrogate)."""
    curve = uniform_curve(sur)
    race = spec.race
    try:
        uni = plan_race(curve, race.usable_energy_kwh, race.duration_min, race.extra_laps)
    except UserError as exc:
        return {"error": str(exc)}
    out = {"laps": uni.laps, "race_time_s": uni.race_time_s, "energy_per_lap_kwh": uni.energy_per_lap_kwh,
           "lap_time_s": uni.lap_time_s, "delta_laps": plan.laps_completed - uni.laps,
           "delta_race_time_s": plan.race_time_s - uni.race_time_s,
           "uniform_on_the_pack": _uniform_chain(spec, sur, uni.laps, uni.energy_per_lap_kwh), "differences": []}
    items = []
    for lap in plan.plan:
        why, delta = _why(plan, lap, uni.energy_per_lap_kwh)
        if why or delta is not None:
            items.append((lap.lap, why, delta))
    out["differences"] = _runs(items)
    return out
