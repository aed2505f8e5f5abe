"""What every lap count of the race DP shares: the race's rules, start state, limits and SOC map (``RaceSetup``).

``make_setup`` reads the race file and the surrogate into a ``RaceSetup``, one step per function below; the SOC
map (SOC against the energy drawn) is first made by chaining uniform laps (``soc_chain``) and later taken along
a plan's own laps (``remap_soc``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np

from fe_strategy.errors import UserError
from fe_strategy.strategy.battery_integrator import BatteryIntegrator
from fe_strategy.strategy.race.plan import LapPlan, PlanState
from fe_strategy.strategy.surrogate import Surrogate

__all__ = ["EventLap", "RaceSetup", "drawn_to", "make_setup", "open_circuit_kwh", "pack_note", "remap_soc",
           "soc_chain", "uniform_estimate"]

#: Default speeds under a full-course yellow and behind the safety car, km/h.
EVENT_SPEED_KMH = {"fcy": 50.0, "safety_car": 80.0}
#: The first SOC map chains laps at the energy per lap of this many laps (then the uniform plan's), kWh / lap.
FIRST_GUESS_LAPS = 36.0
#: Passes of the SOC map at the uniform plan's energy per lap: the pack's deliverable energy depends a little on
#: the lap energy through the losses.
SOC_MAP_PASSES = 3
#: The uniform estimate of the lap count searches at most this many laps.
MAX_LAPS = 400


class EventLap(NamedTuple):
    """A lap under a full-course yellow or behind the safety car: constant speed and power."""

    kind: str                     # fcy or safety_car
    lap_time_s: float
    energy_kwh: float
    power_w: float                # from drag and rolling resistance at the event speed
    speed_ms: float


@dataclass
class RaceSetup:
    """The race as the DP sees it, shared by every lap count (module docstring of ``fe_strategy.strategy.race``)."""

    spec: object
    surrogate: Surrogate
    battery: BatteryIntegrator
    energy_step_kwh: float        # the DP's energy grid (state and decision)
    temperature_step_k: float     # and its battery temperature grid
    energy_start_kwh: float       # energy remaining at the start, kWh
    soc_start: float
    t_batt_start_c: float
    soc_map: tuple                # (kWh drawn from the start, SOC): laps chained at lap_energy_ref_kwh
    lap_energy_ref_kwh: float     # energy per lap of the SOC map, kWh
    soc_floor: float              # the SOC floor (or the surrogate's lowest SOC)
    pack_kwh: float               # energy the pack delivers from soc_start down to soc_floor, kWh
    energy_floor_kwh: float       # energy remaining at the SOC floor
    t_batt_low_c: float           # the DP's temperature grid spans t_batt_low_c .. t_batt_high_c
    t_batt_high_c: float          # the temperature limit, or the surrogate's domain top below it
    t_batt_limit_c: float | None
    modes: list[str]
    laps_per_attack: int          # laps one attack activation lasts (0: no attack mode)
    attacks_left: int             # activations not started
    zone_loss_s: float
    start: PlanState
    fanboost_kwh: float
    fanboost_left: bool
    charge_kwh: float
    charge_time_s: float
    charge_rise_k: float          # battery temperature rise of the fast-charge stop
    charge_left: bool
    events: dict[int, EventLap]   # lap -> its event
    deductions: dict              # lap -> kWh deducted at its start
    notes: list[str]
    t_margin_k: float = 0.0       # the DP keeps T this far below the limit, K (the plan's chain checks the limit)
    soc_margin: float = 0.0       # and the SOC this far above the floor (on its SOC map)


def soc_chain(sur: Surrogate, mode: str, lap_energy_kwh: float, soc_from: float, t_ref: float, soc_low: float,
              max_laps: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    """SOC against the energy drawn: laps at ``lap_energy_kwh`` chained with the surrogate's SOC drop (the coulomb
    count of eq. 43 along the lap, losses included) from ``soc_from`` until the SOC is below ``soc_low``."""
    net = float(sur.energy_kwh(mode, lap_energy_kwh))
    drawn, socs, soc = [0.0], [soc_from], soc_from
    while soc >= soc_low and len(socs) < max_laps:
        soc -= float(sur.delta_soc(mode, lap_energy_kwh, max(soc, soc_low), t_ref))
        drawn.append(drawn[-1] + net)
        socs.append(soc)
    return np.asarray(drawn), np.asarray(socs)


def drawn_to(soc_map, soc: float) -> float:
    """Energy drawn (kWh) when the SOC map reaches ``soc`` (its end if it never does)."""
    drawn, socs = soc_map
    if soc <= socs[-1]:
        return float(drawn[-1])
    return float(np.interp(soc, socs[::-1], drawn[::-1]))


def uniform_estimate(sur: Surrogate, spec, start: PlanState, budget: float) -> tuple[int, float]:
    """(laps, energy per lap) of the uniform race-mode plan with ``budget`` kWh from ``start`` (eq. 54b)."""
    race = spec.race
    lo, hi = sur.energy_domain("race")
    if race.laps is not None:
        return race.laps, float(np.clip(budget / max(1, race.laps - start.lap + 1), lo, hi))
    duration_s = race.duration_min * 60.0
    best, e_best = start.lap, hi
    for n in range(start.lap, MAX_LAPS):
        left = n - start.lap + 1
        e = min(hi, budget / left)
        if e < lo:
            break
        t = float(sur.lap_time_s("race", e))
        if start.time_s + (n - race.extra_laps - start.lap) * t <= duration_s:
            best, e_best = n, e
    return best, float(e_best)


def _modes(spec, sur: Surrogate, attack: bool) -> tuple[list[str], bool]:
    """Step 1: the power modes the plan may use, and whether attack mode is planned; errors if the surrogate
    lacks one the race needs."""
    modes = [m for m in ("race", "attack") if m in sur.models and (m == "race" or attack)]
    if "race" not in modes:
        raise UserError(f"{sur.path}: the surrogate has no race-mode model; add race to [surrogate] modes and rebuild")
    use_attack = attack and spec.attack is not None and spec.attack.activations > 0
    if use_attack and "attack" not in sur.models:
        raise UserError(f"{sur.path}: the race file allows attack mode but the surrogate has no attack-mode model; "
                        "add attack to [surrogate] modes and rebuild (or set [attack] activations = 0)")
    return modes, use_attack


def _state_domain(sur: Surrogate, use_attack: bool) -> tuple[float, float, float, float]:
    """Step 2: (SOC low, SOC high, T low, T high) where every planned mode's surrogate holds."""
    (s_lo, s_hi), (tb_lo, tb_hi) = sur.state_domain("race")
    if use_attack:
        (a_lo, a_hi), (ta_lo, ta_hi) = sur.state_domain("attack")
        s_lo, s_hi, tb_lo, tb_hi = max(s_lo, a_lo), min(s_hi, a_hi), max(tb_lo, ta_lo), min(tb_hi, ta_hi)
    return s_lo, s_hi, tb_lo, tb_hi


def _start_state(spec, start: PlanState, domain) -> tuple[float, float]:
    """Step 3: the SOC and battery temperature to plan from, inside the surrogate's domain."""
    s_lo, s_hi, tb_lo, tb_hi = domain
    soc0 = spec.race.soc_start if start.soc is None else float(start.soc)
    t0 = spec.t_batt_start_c if start.t_batt_c is None else float(start.t_batt_c)
    if not s_lo - 1e-9 <= soc0 <= s_hi + 1e-9:
        raise UserError(f"SOC {soc0:g} is outside the surrogate's SOC domain [{s_lo:g}, {s_hi:g}]; widen "
                        "[surrogate] soc0 and rebuild")
    if not tb_lo - 1e-9 <= t0 <= tb_hi + 1e-9:
        raise UserError(f"battery temperature {t0:g} degC is outside the surrogate's domain [{tb_lo:g}, {tb_hi:g}] "
                        "degC; widen [surrogate] t_batt0_c and rebuild")
    return soc0, t0


def _events(spec, sur: Surrogate, car) -> tuple[dict[int, EventLap], dict[int, float]]:
    """Step 4: the event laps (constant power from drag and rolling resistance at the event speed) and the energy
    deducted at each event's start (per full minute)."""
    deductions: dict[int, float] = {}
    events: dict[int, EventLap] = {}
    length = float(sur.meta.get("lap_length_m", math.nan))
    for event in spec.events:
        speed = (event.speed_kmh or EVENT_SPEED_KMH[event.kind]) / 3.6
        lap_s = length / speed
        n = max(1, int(round(event.minutes * 60.0 / lap_s)))
        aero = car.aero
        drag = 0.5 * aero.air_density_kgm3 * aero.drag_coefficient * aero.frontal_area_m2 * speed**2
        power = (drag + aero.rolling_resistance_coeff * car.body.mass_kg * car.body.gravity_ms2) * speed \
            / car.driveline.powertrain_efficiency
        for k in range(event.start_lap, event.start_lap + n):
            events[k] = EventLap(event.kind, lap_s, power * lap_s / 3.6e6, power, speed)
        deductions[event.start_lap] = deductions.get(event.start_lap, 0.0) + \
            event.energy_deduction_kwh_per_min * math.floor(event.minutes + 1e-9)
    return events, deductions


def _start_energy(spec, sur: Surrogate, start: PlanState, soc0: float, t0: float, soc_low: float,
                  deductions: dict) -> float:
    """Step 5: the usable energy left at the start: given, or the usable energy less what the SOC says was drawn
    (laps at the middle of the energy domain) and the deductions before the start."""
    race = spec.race
    if start.energy_left_kwh is not None:
        return float(start.energy_left_kwh)
    lo, hi = sur.energy_domain("race")
    e_mid = 0.5 * (lo + hi)
    used = drawn_to(soc_chain(sur, "race", e_mid, race.soc_start, t0, soc_low), soc0) if soc0 < race.soc_start \
        else 0.0
    return race.usable_energy_kwh - used - sum(v for k, v in deductions.items() if k < start.lap)


def _soc_map(spec, sur: Surrogate, start: PlanState, e0: float, soc0: float, t0: float, soc_low: float,
             floor: float, deductions: dict) -> tuple[tuple, float, float]:
    """Step 6: the SOC map at the energy per lap of the uniform plan the pack allows; (map, energy per lap, energy
    the pack delivers down to the floor)."""
    lo, hi = sur.energy_domain("race")
    future = sum(v for k, v in deductions.items() if k >= start.lap)
    e_ref = float(np.clip(e0 / FIRST_GUESS_LAPS, lo, hi))
    for _ in range(SOC_MAP_PASSES):
        soc_map = soc_chain(sur, "race", e_ref, soc0, t0, soc_low)
        pack = drawn_to(soc_map, floor)
        e_ref = uniform_estimate(sur, spec, start, max(min(e0 - future, pack), 0.0))[1]
    soc_map = soc_chain(sur, "race", e_ref, soc0, t0, soc_low)
    return soc_map, e_ref, drawn_to(soc_map, floor)


def _temperature_top(spec, t_limit: float | None, t0: float, t_domain_top: float,
                     notes: list[str]) -> tuple[float | None, float]:
    """Step 7: (the temperature limit, the top of the DP's temperature grid: the limit or the domain's top)."""
    limit = spec.race.t_batt_limit_c if t_limit is None else t_limit
    t_hi = t_domain_top if limit is None else min(limit, t_domain_top)
    if limit is not None and limit > t_domain_top + 1e-9:
        notes.append(f"the surrogate's temperature domain ends at {t_domain_top:g} degC, below the limit {limit:g} "
                     "degC: the plan keeps the battery inside the domain")
    if t0 > t_hi + 1e-9:
        raise UserError(f"battery temperature {t0:g} degC is above the limit {t_hi:g} degC")
    return limit, t_hi


def _attack_rules(spec, sur: Surrogate, start: PlanState, use_attack: bool) -> tuple[int, int]:
    """Step 8: (laps one activation lasts, at the uncapped attack lap time; activations not started)."""
    rules = spec.attack
    laps_per_attack = 0
    if use_attack:
        t_attack = float(sur.lap_time_s("attack", sur.energy_domain("attack")[1]))
        laps_per_attack = max(1, int(round(rules.minutes * 60.0 / t_attack)))
    attacks_left = (rules.activations if start.attack_left is None else int(start.attack_left)) if use_attack else 0
    return laps_per_attack, attacks_left


def _charge_rise_k(spec, battery: BatteryIntegrator, domain, t0: float) -> float:
    """Step 9: the battery temperature rise of the fast-charge stop, integrated at the charging power."""
    stop = spec.fast_charge
    if stop is None:
        return 0.0
    s_lo, s_hi, _, _ = domain
    duration_s = stop.energy_kwh * 3.6e6 / (stop.power_kw * 1e3)
    return float(battery.constant(duration_s, -stop.power_kw * 1e3, 0.0, np.array(0.5 * (s_lo + s_hi)),
                                  np.array(t0))[0])


def make_setup(spec, sur: Surrogate, start: PlanState, energy_step_kwh: float, temperature_step_k: float,
               attack: bool, t_limit: float | None) -> RaceSetup:
    """The race's set-up for the DP from the race file, the surrogate and the state to plan from."""
    from fe_strategy.data.cars import load_car

    race = spec.race
    modes, use_attack = _modes(spec, sur, attack)
    domain = _state_domain(sur, use_attack)
    s_lo, _, tb_lo, tb_hi = domain
    battery = BatteryIntegrator(load_car(spec.car), race.t_ambient_c)
    soc0, t0 = _start_state(spec, start, domain)
    events, deductions = _events(spec, sur, battery.car)
    e0 = _start_energy(spec, sur, start, soc0, t0, s_lo, deductions)
    notes: list[str] = []
    floor = max(race.soc_floor, s_lo)
    if soc0 < floor - 1e-9:
        raise UserError(f"SOC {soc0:g} is below the SOC floor {floor:g}")
    soc_map, e_ref, pack = _soc_map(spec, sur, start, e0, soc0, t0, s_lo, floor, deductions)
    limit, t_hi = _temperature_top(spec, t_limit, t0, tb_hi, notes)
    laps_per_attack, attacks_left = _attack_rules(spec, sur, start, use_attack)
    boost, stop = spec.fanboost, spec.fast_charge
    return RaceSetup(
        spec, sur, battery, energy_step_kwh, temperature_step_k, e0, soc0, t0, soc_map, e_ref, floor, pack,
        max(0.0, e0 - pack), tb_lo, t_hi, limit, modes, laps_per_attack, attacks_left,
        spec.attack.zone_loss_s if spec.attack else 0.0, start, (boost.energy_kj / 3600.0) if boost else 0.0,
        bool(boost) and start.fanboost_left, stop.energy_kwh if stop else 0.0, stop.time_s if stop else 0.0,
        _charge_rise_k(spec, battery, domain, t0), bool(stop) and start.fast_charge_left, events, deductions, notes)


def remap_soc(setup: RaceSetup, laps: list[LapPlan]) -> RaceSetup | None:
    """The set-up with the SOC map taken along ``laps`` (their own chained SOC against the energy drawn, attack and
    event laps where they are), continued at the map's energy per lap below the plan's last SOC; None if the SOC
    is not monotone (a fast-charge stop)."""
    drawn = np.concatenate([[0.0], np.cumsum([lap.energy_kwh for lap in laps])])
    socs = np.concatenate([[setup.soc_start], [lap.soc_end for lap in laps]])
    if np.any(np.diff(socs) >= 0) or np.any(np.diff(drawn) <= 0):
        return None
    (s_lo, _), _ = setup.surrogate.state_domain("race")
    tail_d, tail_s = soc_chain(setup.surrogate, "race", setup.lap_energy_ref_kwh, float(socs[-1]),
                               setup.t_batt_start_c, s_lo)
    soc_map = (np.concatenate([drawn, drawn[-1] + tail_d[1:]]), np.concatenate([socs, tail_s[1:]]))
    pack = drawn_to(soc_map, setup.soc_floor)
    return replace(setup, soc_map=soc_map, pack_kwh=pack, energy_floor_kwh=max(0.0, setup.energy_start_kwh - pack))


def open_circuit_kwh(setup: RaceSetup) -> float:
    """Energy the pack holds at open-circuit voltage between the start SOC and the floor: Q int U_oc dSOC, kWh."""
    return setup.battery.open_circuit_energy_kwh(setup.soc_floor, setup.soc_start)


def pack_note(setup: RaceSetup, chem_kwh: float) -> str:
    """The note when the pack as modelled cannot deliver the usable energy above its floor: how much, and why."""
    loss = chem_kwh - setup.pack_kwh
    return (f"the pack as modelled delivers only {setup.pack_kwh:.1f} of the {setup.energy_start_kwh:.1f} kWh usable "
            f"above its SOC floor: from SOC {setup.soc_start:.3f} to {setup.soc_floor:.3f} it holds {chem_kwh:.1f} "
            f"kWh at open-circuit voltage, and at about {setup.lap_energy_ref_kwh:.2f} kWh per lap {loss:.1f} kWh "
            f"({100 * loss / chem_kwh:.0f} %) of that is lost as I^2 R heat in the pack (cars: cell count, capacity, "
            "OCV and R(SOC) curves; R and the parallel count are estimates). The plan runs the pack down to the floor "
            f"at most and leaves {setup.energy_start_kwh - setup.pack_kwh:.1f} kWh of the usable energy unused")
