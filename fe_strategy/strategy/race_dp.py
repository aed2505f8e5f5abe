"""Whole-race strategy: dynamic programming over laps on the lap surrogate (``analysis.surrogate``).

For a lap count N the DP minimises the race time over the laps' decisions, the power mode (race / attack)
and the energy target per lap, with the state at the start of each lap discretised:

* energy remaining e (kWh) on a grid of ``energy_step_kwh``; the decisions are energies on the same grid, so
  e moves from grid point to grid point (no interpolation in e; the net energy of a lap is rounded *up*);
* battery temperature T (degC) on a grid of ``temperature_step_k``, linear interpolation of the value function
  between grid points; the feasible temperatures of each e are T <= Tmax(e), a continuous boundary carried
  through the recursion (so it does not shrink by a grid cell per lap); T above the hard limit (or above the
  surrogate's domain) is infeasible;
* the attack-mode state (activations not started, laps left in the running one), and flags for an unused
  Fanboost and an unused fast-charge stop.

SOC is not a DP dimension: the DP uses a map SOC(energy drawn) made by chaining the surrogate's SOC drop
(the coulomb count of eq. 43 along the lap, pack losses included) over laps at the energy per lap of the
uniform plan the pack allows; the SOC floor becomes a floor on e.  Because the SOC drop per kWh depends on
the mode and energy of each lap (attack laps draw 3-7 % more charge per kWh), the map is then taken along
the plan's own chain and the plan made again (``_plan_mapped``, ``_dp_forward``).  The forward pass chooses
each lap's decision by one-step look-ahead on the value function *at the chained state* (the surrogate's
own SOC drop and temperature rise from the SOC and temperature reached), so every lap of the reported plan
keeps T <= the limit and SOC >= the floor; the DP itself plans MARGINS (0.25 K, 0.005 SOC) inside them.

If the pack as modelled cannot deliver the usable energy above its floor (losses included), the plan uses
what it can deliver and a note says how much and why (``_pack_note``); it never runs the pack below the floor.

The race length: with ``laps`` given, N is fixed.  Otherwise (``duration_min`` + ``extra_laps``, eq. 54b's
window) the most laps N are searched from the uniform-plan estimate downward; a plan with N laps is valid
when its crossing m-1 is at or before T and crossing m after T (m = N - extra_laps).  The DP minimises the
total time, which keeps the early crossings early; when the fastest N-lap plan would cross line m before T
(energy to spare), a uniform lap-time floor on laps 1..m is raised by bisection until it crosses after T, as
the paper's uniform plan does (``raceplan._fastest_lap``'s band).

Polish (``_polish``): with the DP's structure kept (lap count, modes, attack and event laps), the energy of
every race and attack lap is optimised continuously (SLSQP on the surrogate chain) subject to the same limits
on every lap, the energy budget and the window; this removes the DP's energy-grid error.

Rules (defaults: 2019-20 Gen2): an attack activation is started at the start of a lap (the zone loss is added
to that lap) and lasts ``round(minutes * 60 / t_attack)`` laps (lap granularity), none is started under a
full-course yellow or safety car; an activation running into an event keeps counting down.  Event laps run at
the event speed (constant power from drag and rolling resistance) and the usable energy is cut by
``energy_deduction_kwh_per_min`` per *full* minute at the event start.  Fanboost: once, on a lap that is not an
event lap, the lap runs at ``energy + energy_kj`` while only ``energy`` is charged to the race budget.  A
fast-charge stop: once, before a lap, adds its energy and costs its time; the pack heat of charging is
integrated at the charging power.

``refine_check``: the plan is made again on grids twice as fine in e and T; the race-time change is
reported (``RacePlan.refinement``) and should be under 0.1 s.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from fe_strategy.analysis.surrogate import BatteryModel, Surrogate
from fe_strategy.errors import UserError

__all__ = ["LapPlan", "PlanState", "RacePlan", "compare_uniform", "plan_race_dp", "uniform_curve"]

#: The race must end at least this long after T (timing resolution), as in analysis.raceplan.
STRICT_MARGIN_S = 1e-3
#: Refining the grids must change the race time by less than this, s.
REFINE_TOL_S = 0.1
#: Default speeds under a full-course yellow and behind the safety car, km/h.
EVENT_SPEED_KMH = {"fcy": 50.0, "safety_car": 80.0}
INF = math.inf


@dataclass(frozen=True)
class PlanState:
    """A measured state to plan from: before lap ``lap`` (1-based), after ``time_s`` of racing."""

    lap: int = 1
    soc: float | None = None
    t_batt_c: float | None = None
    time_s: float = 0.0
    energy_left_kwh: float | None = None      # default: from the SOC
    attack_left: int | None = None            # activations not started (default: all, or none used yet)
    fanboost_left: bool = True
    fast_charge_left: bool = True


@dataclass
class LapPlan:
    lap: int
    mode: str                     # race, attack, fcy, safety_car
    energy_kwh: float             # net RESS energy of the lap, kWh
    lap_time_s: float
    soc_end: float
    t_batt_end_c: float
    energy_target_kwh: float | None = None
    attack_start: bool = False
    fanboost: bool = False
    fast_charge: bool = False
    crossing_s: float = 0.0       # race time at the line at the end of this lap, s

    def to_dict(self) -> dict:
        return {"lap": self.lap, "mode": self.mode, "energy_kwh": self.energy_kwh, "lap_time_s": self.lap_time_s,
                "soc_end": self.soc_end, "t_batt_end_c": self.t_batt_end_c, "attack_start": self.attack_start,
                "fanboost": self.fanboost, "fast_charge": self.fast_charge}


@dataclass
class RacePlan:
    laps_completed: int
    race_time_s: float
    usable_energy_kwh: float
    t_batt_limit_c: float | None
    plan: list[LapPlan]
    from_lap: int = 1
    start_time_s: float = 0.0
    notes: list[str] = field(default_factory=list)
    refinement: dict | None = None
    grid: dict = field(default_factory=dict)
    solve_time_s: float = 0.0
    soc_floor: float | None = None

    @property
    def peak_t_batt_c(self) -> float:
        return max(lp.t_batt_end_c for lp in self.plan) if self.plan else math.nan

    @property
    def attack_laps(self) -> list[int]:
        return [lp.lap for lp in self.plan if lp.mode == "attack"]

    def to_dict(self) -> dict:
        return {"laps_completed": self.laps_completed, "race_time_s": self.race_time_s,
                "usable_energy_kwh": self.usable_energy_kwh, "t_batt_limit_c": self.t_batt_limit_c,
                "plan": [lp.to_dict() for lp in self.plan], "from_lap": self.from_lap,
                "energy_used_kwh": float(sum(lp.energy_kwh for lp in self.plan)),
                "peak_t_batt_c": self.peak_t_batt_c, "refinement": self.refinement, "grid": self.grid,
                "notes": self.notes, "solve_time_s": self.solve_time_s, "soc_floor": self.soc_floor}


# ----------------------------------------------------------------------------------------------------------
# Set-up shared by every lap count


@dataclass
class _Setup:
    spec: object
    sur: Surrogate
    battery: BatteryModel
    de: float
    dt: float
    e0: float                     # energy remaining at the start, kWh
    soc0: float
    t0: float
    soc_map: tuple                # (kWh drawn from the start, SOC): laps chained at e_ref
    e_ref: float                  # energy per lap of the SOC map, kWh
    floor_soc: float              # the SOC floor (or the surrogate's lowest SOC)
    pack_kwh: float               # energy the pack delivers from soc0 down to floor_soc, kWh
    e_floor: float                # energy remaining at the SOC floor
    t_lo: float
    t_hi: float
    t_limit: float | None
    modes: list[str]
    attack_laps: int
    attack_left: int
    attack_run: int
    zone_loss: float
    start: PlanState
    fanboost_kwh: float
    fanboost_left: bool
    charge_kwh: float
    charge_time_s: float
    charge_dt: float
    charge_left: bool
    events: dict                  # lap -> (kind, lap time s, energy kWh, power W, speed m/s)
    deductions: dict              # lap -> kWh deducted at its start
    notes: list[str]
    t_margin: float = 0.0         # the DP keeps T this far below the limit, K (the plan's chain checks the limit)
    soc_margin: float = 0.0       # and the SOC this far above the floor (on its SOC map)


def _soc_chain(sur: Surrogate, mode: str, e_ref: float, soc_from: float, t_ref: float, s_lo: float,
               max_laps: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    """SOC against the energy drawn: laps at ``e_ref`` chained with the surrogate's SOC drop (the coulomb count
    of eq. 43 along the lap, losses included) from ``soc_from`` until the SOC is below ``s_lo``."""
    net = float(sur.energy_kwh(mode, e_ref))
    drawn, socs, soc = [0.0], [soc_from], soc_from
    while soc >= s_lo and len(socs) < max_laps:
        soc -= float(sur.delta_soc(mode, e_ref, max(soc, s_lo), t_ref))
        drawn.append(drawn[-1] + net)
        socs.append(soc)
    return np.asarray(drawn), np.asarray(socs)


def _drawn_to(soc_map, soc: float) -> float:
    """Energy drawn (kWh) when the SOC map reaches ``soc`` (its end if it never does)."""
    drawn, socs = soc_map
    if soc <= socs[-1]:
        return float(drawn[-1])
    return float(np.interp(soc, socs[::-1], drawn[::-1]))


def _pack_note(s, chem_kwh: float) -> str:
    loss = chem_kwh - s.pack_kwh
    return (f"the pack as modelled delivers only {s.pack_kwh:.1f} of the {s.e0:.1f} kWh usable above its SOC floor: "
            f"from SOC {s.soc0:.3f} to {s.floor_soc:.3f} it holds {chem_kwh:.1f} kWh at open-circuit voltage, and at "
            f"about {s.e_ref:.2f} kWh per lap {loss:.1f} kWh ({100 * loss / chem_kwh:.0f} %) of that is lost as I^2 R "
            "heat in the pack (cars: cell count, capacity, OCV and R(SOC) curves; R and the parallel count are "
            f"estimates). The plan runs the pack down to the floor at most and leaves {s.e0 - s.pack_kwh:.1f} kWh of "
            "the usable energy unused")


def _uniform_estimate(sur: Surrogate, spec, start: PlanState, budget: float) -> tuple[int, float]:
    """(laps, energy per lap) of the uniform race-mode plan with ``budget`` kWh from ``start`` (eq. 54b)."""
    race = spec.race
    lo, hi = sur.energy_domain("race")
    if race.laps is not None:
        return race.laps, float(np.clip(budget / max(1, race.laps - start.lap + 1), lo, hi))
    T = race.duration_min * 60.0
    best, e_best = start.lap, hi
    for n in range(start.lap, 400):
        left = n - start.lap + 1
        e = min(hi, budget / left)
        if e < lo:
            break
        t = float(sur.lap_time_s("race", e))
        if start.time_s + (n - race.extra_laps - start.lap) * t <= T:
            best, e_best = n, e
    return best, float(e_best)


def _setup(spec, sur: Surrogate, start: PlanState, de: float, dt: float, attack: bool,
           t_limit: float | None) -> _Setup:
    race = spec.race
    modes = [m for m in ("race", "attack") if m in sur.models and (m == "race" or attack)]
    if "race" not in modes:
        raise UserError(f"{sur.path}: the surrogate has no race-mode model; add race to [surrogate] modes and rebuild")
    use_attack = attack and spec.attack is not None and spec.attack.activations > 0
    if use_attack and "attack" not in sur.models:
        raise UserError(f"{sur.path}: the race file allows attack mode but the surrogate has no attack-mode model; "
                        "add attack to [surrogate] modes and rebuild (or set [attack] activations = 0)")
    (s_lo, s_hi), (tb_lo, tb_hi) = sur.state_domain("race")
    if use_attack:
        (a_lo, a_hi), (ta_lo, ta_hi) = sur.state_domain("attack")
        s_lo, s_hi, tb_lo, tb_hi = max(s_lo, a_lo), min(s_hi, a_hi), max(tb_lo, ta_lo), min(tb_hi, ta_hi)
    battery = BatteryModel(_car(spec, sur), race.t_ambient_c)
    soc0 = race.soc_start if start.soc is None else float(start.soc)
    t0 = spec.t_batt_start_c if start.t_batt_c is None else float(start.t_batt_c)
    if not s_lo - 1e-9 <= soc0 <= s_hi + 1e-9:
        raise UserError(f"SOC {soc0:g} is outside the surrogate's SOC domain [{s_lo:g}, {s_hi:g}]; widen "
                        "[surrogate] soc0 and rebuild")
    if not tb_lo - 1e-9 <= t0 <= tb_hi + 1e-9:
        raise UserError(f"battery temperature {t0:g} degC is outside the surrogate's domain [{tb_lo:g}, {tb_hi:g}] "
                        "degC; widen [surrogate] t_batt0_c and rebuild")
    lo, hi = sur.energy_domain("race")
    e_mid = 0.5 * (lo + hi)
    deductions: dict[int, float] = {}
    events: dict[int, tuple] = {}
    car = battery.car
    length = float(sur.meta.get("lap_length_m", math.nan))
    for ev in spec.events:
        speed = (ev.speed_kmh or EVENT_SPEED_KMH[ev.kind]) / 3.6
        lap_s = length / speed
        n = max(1, int(round(ev.minutes * 60.0 / lap_s)))
        aero = car.aero
        drag = 0.5 * aero.air_density_kgm3 * aero.drag_coefficient * aero.frontal_area_m2 * speed**2
        power = (drag + aero.rolling_resistance_coeff * car.body.mass_kg * car.body.gravity_ms2) * speed \
            / car.driveline.powertrain_efficiency
        for k in range(ev.start_lap, ev.start_lap + n):
            events[k] = (ev.kind, lap_s, power * lap_s / 3.6e6, power, speed)
        deductions[ev.start_lap] = deductions.get(ev.start_lap, 0.0) + \
            ev.energy_deduction_kwh_per_min * math.floor(ev.minutes + 1e-9)
    usable = race.usable_energy_kwh
    if start.energy_left_kwh is not None:
        e0 = float(start.energy_left_kwh)
    else:
        used = _drawn_to(_soc_chain(sur, "race", e_mid, race.soc_start, t0, s_lo), soc0) if soc0 < race.soc_start \
            else 0.0
        e0 = usable - used - sum(v for k, v in deductions.items() if k < start.lap)
    notes: list[str] = []
    floor = max(race.soc_floor, s_lo)
    if soc0 < floor - 1e-9:
        raise UserError(f"SOC {soc0:g} is below the SOC floor {floor:g}")
    # SOC against the energy drawn, at the energy per lap of the uniform plan the pack allows (three passes:
    # the pack's deliverable energy depends a little on the lap energy through the losses).
    future = sum(v for k, v in deductions.items() if k >= start.lap)
    e_ref = float(np.clip(e0 / 36.0, lo, hi))
    for _ in range(3):
        soc_map = _soc_chain(sur, "race", e_ref, soc0, t0, s_lo)
        pack = _drawn_to(soc_map, floor)
        e_ref = _uniform_estimate(sur, spec, start, max(min(e0 - future, pack), 0.0))[1]
    soc_map = _soc_chain(sur, "race", e_ref, soc0, t0, s_lo)
    pack = _drawn_to(soc_map, floor)
    e_floor = max(0.0, e0 - pack)
    limit = race.t_batt_limit_c if t_limit is None else t_limit
    t_hi = tb_hi if limit is None else min(limit, tb_hi)
    if limit is not None and limit > tb_hi + 1e-9:
        notes.append(f"the surrogate's temperature domain ends at {tb_hi:g} degC, below the limit {limit:g} degC: the "
                     "plan keeps the battery inside the domain")
    if t0 > t_hi + 1e-9:
        raise UserError(f"battery temperature {t0:g} degC is above the limit {t_hi:g} degC")
    att = spec.attack
    attack_laps = 0
    if use_attack:
        t_att = float(sur.lap_time_s("attack", sur.energy_domain("attack")[1]))
        attack_laps = max(1, int(round(att.minutes * 60.0 / t_att)))
    attack_left = (att.activations if start.attack_left is None else int(start.attack_left)) if use_attack else 0
    fb = spec.fanboost
    fc = spec.fast_charge
    charge_dt = 0.0
    if fc is not None:
        dur = fc.energy_kwh * 3.6e6 / (fc.power_kw * 1e3)
        charge_dt = float(battery.constant(dur, -fc.power_kw * 1e3, 0.0, np.array(0.5 * (s_lo + s_hi)),
                                           np.array(t0))[0])
    s = _Setup(spec, sur, battery, de, dt, e0, soc0, t0, soc_map, e_ref, floor, pack, e_floor, tb_lo, t_hi, limit,
               modes, attack_laps, attack_left, 0, att.zone_loss_s if att else 0.0, start,
               (fb.energy_kj / 3600.0) if fb else 0.0, bool(fb) and start.fanboost_left, fc.energy_kwh if fc else 0.0,
               fc.time_s if fc else 0.0, charge_dt, bool(fc) and start.fast_charge_left, events, deductions, notes)
    return s


def _chem_kwh(s: _Setup) -> float:
    """Energy the pack holds at open-circuit voltage between the start SOC and the floor: Q int U_oc dSOC, kWh."""
    b = s.battery
    inside = (b.soc_grid >= s.floor_soc) & (b.soc_grid <= s.soc0)
    return b.capacity_ah * float(np.trapezoid(b.ocv_v[inside], b.soc_grid[inside])) / 1000.0


#: Passes of the SOC map along the plan's own chain (``_remap``).
MAP_PASSES = 2


def _remap(s: _Setup, laps: list[LapPlan]) -> _Setup | None:
    """The set-up with the SOC map taken along ``laps`` (their own chained SOC against the energy drawn, attack and
    event laps where they are), continued at ``e_ref`` below the plan's last SOC; None if the SOC is not monotone
    (a fast-charge stop)."""
    drawn = np.concatenate([[0.0], np.cumsum([lp.energy_kwh for lp in laps])])
    socs = np.concatenate([[s.soc0], [lp.soc_end for lp in laps]])
    if np.any(np.diff(socs) >= 0) or np.any(np.diff(drawn) <= 0):
        return None
    (s_lo, _), _ = s.sur.state_domain("race")
    tail_d, tail_s = _soc_chain(s.sur, "race", s.e_ref, float(socs[-1]), s.t0, s_lo)
    soc_map = (np.concatenate([drawn, drawn[-1] + tail_d[1:]]), np.concatenate([socs, tail_s[1:]]))
    pack = _drawn_to(soc_map, s.floor_soc)
    return replace(s, soc_map=soc_map, pack_kwh=pack, e_floor=max(0.0, s.e0 - pack))


def _plan_mapped(s: _Setup) -> tuple[_Setup, list[LapPlan], int]:
    """``_plan`` with the SOC map iterated along the plan (the SOC drop per kWh depends on the mode and energy of
    each lap, so the DP's SOC(e) is exact along the plan it last made); keeps the best plan found."""
    laps, n = _plan(s)
    s = getattr(laps, "setup", None) or s
    for _ in range(MAP_PASSES):
        s2 = _remap(s, laps)
        if s2 is None:
            break
        try:
            laps2, n2 = _plan(s2)
        except UserError:
            break
        if n2 < n or (n2 == n and laps2[-1].crossing_s >= laps[-1].crossing_s - 1e-6):
            break
        converged = n2 == n and abs(laps2[-1].crossing_s - laps[-1].crossing_s) < 0.01
        s, laps, n = getattr(laps2, "setup", None) or s2, laps2, n2
        if converged:
            break
    return s, laps, n


def _car(spec, sur):
    from fe_strategy.cars import load_car

    return load_car(spec.car)


# ----------------------------------------------------------------------------------------------------------
# The DP for one lap count


@dataclass
class _Grid:
    e: np.ndarray                 # energy remaining, kWh (index i: i * de)
    t: np.ndarray                 # battery temperature, degC
    soc: np.ndarray               # soc(e)
    soc_ok: np.ndarray            # rows inside the surrogate's SOC domain and above the floor


def _grid(s: _Setup) -> _Grid:
    top = s.e0 + s.charge_kwh
    n_e = int(math.floor(top / s.de + 1e-9)) + 1
    e = np.arange(n_e) * s.de
    n_t = max(2, int(math.ceil((s.t_hi - s.t_lo) / s.dt - 1e-9)) + 1)
    t = np.linspace(s.t_lo, s.t_hi, n_t)
    drawn, socs = s.soc_map
    soc = np.interp(s.e0 - e, drawn, socs)
    (s_lo, s_hi), _ = s.sur.state_domain("race")
    ok = (e >= s.e_floor - 1e-9) & (soc >= s_lo - 1e-9)
    return _Grid(e, t, np.clip(soc, s_lo, s_hi), ok)


@dataclass
class _Decision:
    mode: str
    k: int                        # energy target index (E = k de)
    shift: int                    # net energy in grid steps (rounded up)
    lap_time_s: float
    net_kwh: float
    dT: np.ndarray                # (n_e, n_t) temperature rise
    boost: bool = False


def _decisions(s: _Setup, g: _Grid) -> dict[str, list[_Decision]]:
    out: dict[str, list[_Decision]] = {}
    for mode in s.modes:
        lo, hi = s.sur.energy_domain(mode)
        tol = 1e-6 / s.de          # the surrogate accepts its domain edges within DOMAIN_TOL
        ks = np.arange(int(math.ceil(lo / s.de - tol)), int(math.floor(hi / s.de + tol)) + 1)
        if ks.size == 0:
            raise UserError(f"{s.sur.path}: the {mode}-mode energy domain [{lo:g}, {hi:g}] kWh holds no point of the "
                            f"DP energy grid ({s.de:g} kWh); use a finer [dp] energy_step_kwh")
        energies = ks * s.de
        times = np.atleast_1d(s.sur.lap_time_s(mode, energies))
        nets = np.atleast_1d(s.sur.energy_kwh(mode, energies))
        dts = s.sur.model(mode, "delta_t_k").grid(energies, g.soc, g.t)
        lst = [_Decision(mode, int(k), int(math.ceil(nets[j] / s.de - 1e-6)), float(times[j]), float(nets[j]), dts[j])
               for j, k in enumerate(ks)]
        if s.fanboost_kwh > 0:
            boosted = energies + s.fanboost_kwh
            okb = boosted <= hi + 1e-9
            if np.any(okb):
                tb = np.atleast_1d(s.sur.lap_time_s(mode, boosted[okb]))
                dtb = s.sur.model(mode, "delta_t_k").grid(boosted[okb], g.soc, g.t)
                plain = [d for d, o in zip(lst, okb, strict=True) if o]
                for j, d in enumerate(plain):
                    lst.append(_Decision(mode, d.k, d.shift, float(tb[j]), d.net_kwh, dtb[j], boost=True))
        out[mode] = lst
    return out


@dataclass(frozen=True)
class _Disc:
    left: int                     # activations not started
    run: int                      # laps left in the running activation
    fb: bool
    fc: bool


def _discrete_states(s: _Setup) -> list[_Disc]:
    runs = range(max(1, s.attack_laps))
    return [_Disc(a, r, f, c) for a in range(s.attack_left + 1) for r in runs
            for f in ((False, True) if s.fanboost_left else (False,)) for c in ((False, True) if s.charge_left
                                                                                    else (False,))]


def _band(s: _Setup, g: _Grid, dec, lap: int, n_laps: int) -> tuple[int, int]:
    """Rows of e worth computing before ``lap``: reachable from the start and enough left for the rest."""
    e_max = max(d.net_kwh for ds in dec.values() for d in ds)
    e_min = min(d.net_kwh for ds in dec.values() for d in ds)
    ev_min = min((ev[2] for ev in s.events.values()), default=e_min)
    done = lap - s.start.lap
    spent = sum(v for k, v in s.deductions.items() if s.start.lap <= k < lap)
    hi = s.e0 + (s.charge_kwh if s.charge_left else 0.0) - done * min(e_min, ev_min)
    lo = max(s.e0 - done * e_max - spent - 1e-9, s.e_floor - spent + (n_laps - lap + 1) * min(e_min, ev_min) - 1e-9,
             0.0)
    i_hi = min(g.e.size - 1, int(math.floor(hi / s.de + 1e-9)) + 1)
    i_lo = min(max(0, int(math.floor(lo / s.de)) - 1), g.e.size - 1)
    return i_lo, max(i_lo, i_hi)


@dataclass
class _Group:
    """Options of one kind from one discrete state: a batch of energy decisions (or one event lap)."""

    kind: str                     # race, attack or event
    nxt: _Disc
    attack_start: bool
    charge: bool
    boost: bool
    decisions: list               # _Decision, or [None] for an event lap


def _groups(s: _Setup, st: _Disc, dec, ev) -> list[_Group]:
    out: list[_Group] = []
    if ev is not None:
        return [_Group("event", _Disc(st.left, max(0, st.run - 1), st.fb, st.fc), False, False, False, [None])]
    base = []
    if st.run > 0:
        base.append(("attack", _Disc(st.left, st.run - 1, st.fb, st.fc), False))
    else:
        base.append(("race", st, False))
        if st.left > 0 and "attack" in dec:
            base.append(("attack", _Disc(st.left - 1, s.attack_laps - 1, st.fb, st.fc), True))
    for charge in ((False, True) if st.fc else (False,)):
        for boost in ((False, True) if st.fb else (False,)):
            for mode, nxt, att in base:
                ds = [d for d in dec[mode] if d.boost == boost]
                if not ds:
                    continue
                n = replace(nxt, fc=nxt.fc and not charge, fb=nxt.fb and not boost)
                out.append(_Group(mode, n, att, charge, boost, ds))
    return out


def _deducted_steps(s: _Setup, lap: int) -> int:
    """Energy-grid steps deducted (events) before ``lap`` since the start of the plan."""
    return int(round(sum(v for k, v in s.deductions.items() if s.start.lap <= k < lap) / s.de))


def _solve_dp(s: _Setup, g: _Grid, dec, n_laps: int, floor_s: float, floor_laps: int):
    """Backward DP over laps s.start.lap .. n_laps; returns the discrete states, their index, V at the start and
    ``values[lap]``: (V_{lap+1}, Tmax_{lap+1}) per discrete state, which the forward pass looks ahead on.

    Bellman recursion V_j(e, T, a) = min over decisions [t_lap + V_{j+1}(e - E_net, T + dT(E, soc(e), T), a')],
    V_{N+1} = 0 (inf with attack activations left when they are mandatory), inf beyond the limits.

    The feasible temperatures of a row e are T <= Tmax_j(e), carried as a continuous number: Tmax_j(e) is the
    largest T0 with T0 + dT(T0) <= Tmax_{j+1}(e') for some decision (linear interpolation of T + dT between grid
    points), Tmax_{N+1} = the limit.  V is interpolated linearly in T between finite grid values and taken from
    the finite neighbour next to the boundary, so the feasible set does not shrink by a grid cell per lap.
    """
    states = _discrete_states(s)
    index = {st: i for i, st in enumerate(states)}
    shape = (g.e.size, g.t.size)
    mandatory = s.spec.attack is not None and s.spec.attack.mandatory and s.attack_laps > 0
    v_next = [np.zeros(shape) if (st.left == 0 or not mandatory) else np.full(shape, INF) for st in states]
    def bad(lap: int) -> np.ndarray:
        return ~g.soc_ok[np.clip(np.arange(g.e.size) + _deducted_steps(s, lap), 0, g.e.size - 1)]

    for v in v_next:
        v[bad(n_laps + 1)] = INF
    t_top = s.t_hi - s.t_margin
    tmax_next = [np.where(np.isfinite(v[:, 0]), t_top, -INF) for v in v_next]
    values = {}
    charge_shift = int(round(s.charge_kwh / s.de))
    n_t = g.t.size
    step_t = g.t[1] - g.t[0]
    for lap in range(n_laps, s.start.lap - 1, -1):
        ev = s.events.get(lap)
        deduct = int(round(s.deductions.get(lap, 0.0) / s.de))
        i_lo, i_hi = _band(s, g, dec, lap, n_laps)
        rows = np.arange(i_lo, i_hi + 1)
        # A deduction lowers e but draws nothing from the pack: the SOC of row e before this lap is that of
        # e + the deductions so far (rows of the SOC-dependent temperature rise shifted accordingly).
        srows = np.clip(rows + _deducted_steps(s, lap), 0, g.e.size - 1)
        bad_rows = bad(lap)
        values[lap] = ([v.astype(np.float32) for v in v_next], tmax_next)
        v_lap, tmax_lap = [], []
        for st in states:
            best = np.full(shape, INF)
            tmax = np.full(g.e.size, -INF)
            groups = _groups(s, st, dec, ev)
            for grp in groups:
                vn = v_next[index[grp.nxt]]
                tn = tmax_next[index[grp.nxt]]
                if grp.kind == "event":
                    shifts = np.array([int(math.ceil(ev[2] / s.de - 1e-6))])
                    d_t = _event_dt(s, g, ev)[srows][None]
                    costs = np.array([ev[1]])
                else:
                    shifts = np.array([d.shift for d in grp.decisions])
                    d_t = np.stack([d.dT[srows] for d in grp.decisions])
                    costs = np.array([d.lap_time_s for d in grp.decisions]) + (s.zone_loss if grp.attack_start else 0)
                    if lap <= floor_laps:
                        costs = np.where(costs < floor_s, INF, costs)
                if grp.charge:
                    d_t = d_t + s.charge_dt
                    costs = costs + s.charge_time_s
                total = shifts + deduct - (charge_shift if grp.charge else 0)
                src = rows[None, :] - total[:, None]
                valid = src >= 0
                src_c = np.clip(src, 0, g.e.size - 1)
                vg = vn[src_c]                                              # (K, R, n_t)
                tm = np.where(valid & np.isfinite(costs)[:, None], tn[src_c], -INF)      # (K, R)
                t_new = g.t[None, None, :] + d_t
                x = (np.maximum(t_new, g.t[0]) - g.t[0]) / step_t
                j0 = np.clip(np.floor(x).astype(np.int64), 0, n_t - 2)
                w = np.clip(x - j0, 0.0, 1.0)
                va = np.take_along_axis(vg, j0, axis=2)
                vb = np.take_along_axis(vg, j0 + 1, axis=2)
                fa, fb = np.isfinite(va), np.isfinite(vb)
                with np.errstate(invalid="ignore"):
                    val = np.where(fa & fb, (1 - w) * va + w * vb, np.where(fa, va, vb))
                val = np.where(t_new <= tm[:, :, None] + 1e-9, val + costs[:, None, None], INF)
                # The feasibility boundary of this group: the largest T0 with T0 + dT(T0) <= Tmax_{j+1}(e').
                h = t_new - tm[:, :, None]
                over = h > 1e-9
                first = np.where(over.any(axis=2), np.argmax(over, axis=2), n_t)          # (K, R)
                jj = np.clip(first - 1, 0, n_t - 2)
                ha = np.take_along_axis(h, jj[:, :, None], axis=2)[:, :, 0]
                hb = np.take_along_axis(h, (jj + 1)[:, :, None], axis=2)[:, :, 0]
                with np.errstate(invalid="ignore", divide="ignore"):
                    frac = np.clip(np.where(hb > ha, -ha / (hb - ha), 0.0), 0.0, 1.0)
                t_star = np.where(first >= n_t, g.t[-1], np.where(first == 0, -INF, g.t[jj] + frac * step_t))
                t_star = np.minimum(t_star, t_top)
                t_star = np.where(np.isfinite(tm), t_star, -INF)
                tmax[rows] = np.maximum(tmax[rows], t_star.max(axis=0))
                k = np.argmin(val, axis=0)
                vmin = np.take_along_axis(val, k[None], axis=0)[0]
                sub = best[rows]
                better = vmin < sub
                best[rows] = np.where(better, vmin, sub)
            best[bad_rows] = INF
            tmax[bad_rows] = -INF
            best[g.t[None, :] > tmax[:, None] + 1e-9] = INF
            tmax[~np.isfinite(best).any(axis=1)] = -INF
            v_lap.append(best)
            tmax_lap.append(tmax)
        v_next, tmax_next = v_lap, tmax_lap
    return states, index, (v_next, tmax_next), values


_EVENT_CACHE: dict = {}


def _event_dt(s: _Setup, g: _Grid, ev) -> np.ndarray:
    key = (id(s), ev, g.e.size, g.t.size)
    if key not in _EVENT_CACHE:
        _, lap_s, _, power, speed = ev
        S, T = np.meshgrid(g.soc, g.t, indexing="ij")
        _EVENT_CACHE.clear() if len(_EVENT_CACHE) > 64 else None
        _EVENT_CACHE[key] = s.battery.constant(lap_s, power, speed, S, T, steps=20)[0]
    return _EVENT_CACHE[key]


def _value_at(v: np.ndarray, tmax: np.ndarray, g: _Grid, i: int, temp: float, slack: float = 0.0) -> float:
    """V(e_i, T) as in the DP: linear between finite grid values, the finite neighbour at the boundary, inf above
    Tmax(e_i) + ``slack`` (the DP's margin below the limit; V is taken at Tmax there)."""
    if not temp <= tmax[i] + slack + 1e-9:
        return INF
    temp = min(temp, tmax[i])
    n_t = g.t.size
    x = (max(temp, g.t[0]) - g.t[0]) / (g.t[1] - g.t[0])
    j0 = min(max(int(math.floor(x)), 0), n_t - 2)
    w = min(max(x - j0, 0.0), 1.0)
    a, b = float(v[i, j0]), float(v[i, j0 + 1])
    if math.isfinite(a) and math.isfinite(b):
        return (1 - w) * a + w * b
    return a if math.isfinite(a) else b


def _forward(s: _Setup, g: _Grid, dec, states, index, values, n_laps: int, floor_s: float = 0.0,
             floor_laps: int = 0, partial: list | None = None) -> list[LapPlan] | None:
    """The plan from the start state: at each lap the decision minimising lap time + V_{lap+1}, evaluated at the
    chained state (the surrogate's own SOC drop and temperature rise from the SOC and temperature reached, not the
    DP's grid), so that every lap of the plan keeps T at or below the limit and the SOC at or above the floor.
    None when no decision is feasible from the state reached (the laps up to there are put in ``partial``)."""
    e_i = min(int(math.floor(s.e0 / s.de + 1e-9)), g.e.size - 1)
    st = _Disc(s.attack_left, 0, s.fanboost_left, s.charge_left)
    soc, temp, clock = s.soc0, s.t0, s.start.time_s
    (s_lo, s_hi), (tb_lo, tb_hi) = s.sur.state_domain("race")
    charge_shift = int(round(s.charge_kwh / s.de))
    out = []
    for lap in range(s.start.lap, n_laps + 1):
        ev = s.events.get(lap)
        deduct = int(round(s.deductions.get(lap, 0.0) / s.de))
        shift_next = _deducted_steps(s, lap + 1)
        best = None
        for grp in _groups(s, st, dec, ev):
            v_next = values[lap][0][index[grp.nxt]]
            t_next = values[lap][1][index[grp.nxt]]
            t_in = temp + (s.charge_dt if grp.charge else 0.0)
            soc_c, t_c = min(max(soc, s_lo), s_hi), min(max(t_in, tb_lo), tb_hi)
            if grp.kind == "event":
                ev_kind, lap_s, ev_kwh, power, speed = ev
                d_t, d_soc = (np.atleast_1d(np.asarray(x, float)) for x in
                              s.battery.constant(lap_s, power, speed, np.array(soc_c), np.array(t_c)))
                shifts, costs = np.array([int(math.ceil(ev_kwh / s.de - 1e-6))]), np.array([lap_s])
            else:
                ds = grp.decisions
                e_run = np.array([(d.k * s.de + s.fanboost_kwh) if d.boost else d.k * s.de for d in ds])
                d_t = np.atleast_1d(s.sur.delta_t_k(grp.kind, e_run, soc_c, t_c))
                d_soc = np.atleast_1d(s.sur.delta_soc(grp.kind, e_run, soc_c, t_c))
                shifts = np.array([d.shift for d in ds])
                costs = np.array([d.lap_time_s for d in ds]) + (s.zone_loss if grp.attack_start else 0.0)
                if lap <= floor_laps:
                    costs = np.where(costs < floor_s, INF, costs)
            if grp.charge:
                costs = costs + s.charge_time_s
            e_new = e_i - deduct - shifts + (charge_shift if grp.charge else 0)
            t_new = t_in + d_t
            soc_new = soc - d_soc
            for j in range(costs.size):
                ok = (0 <= e_new[j] < g.e.size and g.soc_ok[min(e_new[j] + shift_next, g.e.size - 1)]
                      and t_new[j] <= s.t_hi + 1e-9
                      and soc_new[j] >= s.floor_soc - 1e-9 and math.isfinite(costs[j]))
                if not ok:
                    continue
                val = costs[j] + _value_at(v_next, t_next, g, int(e_new[j]), float(t_new[j]), s.t_margin)
                if math.isfinite(val) and (best is None or val < best[0]):
                    best = (val, grp, j, float(costs[j]), int(e_new[j]), float(t_new[j]), float(soc_new[j]))
        if best is None:
            if partial is not None:
                partial.extend(out)
            return None
        _, grp, j, cost, e_i, temp, soc = best
        if grp.kind == "event":
            ev_kind, lap_s, ev_kwh, _, _ = ev
            lp = LapPlan(lap, ev_kind, ev_kwh, cost, soc, temp)
        else:
            d = grp.decisions[j]
            lp = LapPlan(lap, d.mode, d.net_kwh, cost, soc, temp, energy_target_kwh=d.k * s.de,
                         attack_start=grp.attack_start, fanboost=d.boost)
        lp.fast_charge = grp.charge
        clock += lp.lap_time_s
        lp.crossing_s = clock
        out.append(lp)
        st = grp.nxt
    return out


def _window(s: _Setup, laps: list[LapPlan], n_laps: int) -> tuple[bool, bool]:
    """(crossing m-1 at or before T, crossing m after T) of eq. 54b's window, m = N - extra_laps."""
    race = s.spec.race
    if race.laps is not None:
        return True, True
    T = race.duration_min * 60.0
    m = n_laps - race.extra_laps
    cross = {lp.lap: lp.crossing_s for lp in laps}
    before = cross.get(m - 1, s.start.time_s) if m - 1 >= s.start.lap else (s.start.time_s if m - 1 < 1 else -INF)
    after = cross.get(m, INF) if m >= s.start.lap else s.start.time_s
    return before <= T + 1e-9, after >= T + STRICT_MARGIN_S - 1e-9


#: Margins (K below the temperature limit, SOC above the floor) the DP plans with, tried in turn until the plan's
#: own chain (the surrogate's SOC drop and temperature rise lap by lap) stays within the limits on every lap.
MARGINS = ((0.25, 0.005), (0.5, 0.01), (1.0, 0.02), (2.0, 0.04))


def _with_margins(s: _Setup, g: _Grid, t_margin: float, soc_margin: float) -> tuple[_Setup, _Grid]:
    e_floor = max(0.0, s.e0 - _drawn_to(s.soc_map, s.floor_soc + soc_margin)) if soc_margin > 0 else s.e_floor
    s2 = replace(s, t_margin=t_margin, soc_margin=soc_margin, e_floor=max(e_floor, s.e_floor))
    (s_lo, _), _ = s.sur.state_domain("race")
    ok = (g.e >= s2.e_floor - 1e-9) & (np.interp(s.e0 - g.e, *s.soc_map) >= s_lo - 1e-9)
    return s2, _Grid(g.e, g.t, g.soc, ok)



class _Laps(list):
    """A plan's laps, the DP margins (K, SOC) and the set-up (its SOC map) it was made with."""

    def __init__(self, laps, margins=(0.0, 0.0), setup=None):
        super().__init__(laps)
        self.margins = margins
        self.setup = setup


#: Re-solves of one lap count with the SOC map taken along the forward pass that left the limits.
REMAP_TRIES = 3


def _dp_forward(s: _Setup, g: _Grid, dec, n_laps: int, floor_s: float, floor_laps: int) -> list[LapPlan] | None:
    """DP then forward pass.  The DP's SOC(e) is a map along an assumed lap sequence; where the forward pass's own
    chain leaves the limits, the map is taken along that chain (``_remap``) and the DP solved again; after
    REMAP_TRIES the larger margins of MARGINS are tried."""
    cur_s, cur_g, cur_dec = s, g, dec
    for attempt in range(REMAP_TRIES + 1):
        margins = MARGINS if attempt == REMAP_TRIES else MARGINS[:1]
        partial: list[LapPlan] = []
        for t_margin, soc_margin in margins:
            s2, g2 = _with_margins(cur_s, cur_g, t_margin, soc_margin)
            states, index, (v0, tmax0), values = _solve_dp(s2, g2, cur_dec, n_laps, floor_s, floor_laps)
            e_i = min(int(math.floor(s.e0 / s.de + 1e-9)), g.e.size - 1)
            st = index[_Disc(s.attack_left, 0, s.fanboost_left, s.charge_left)]
            if not math.isfinite(_value_at(v0[st], tmax0[st], g2, e_i, s.t0)):
                return None                     # no plan even on the DP's own model: margins cannot help
            partial = []
            laps = _forward(s2, g2, cur_dec, states, index, values, n_laps, floor_s, floor_laps, partial)
            if laps is not None:
                return _Laps(laps, margins=(t_margin, soc_margin), setup=cur_s)
        if attempt < REMAP_TRIES:
            nxt = _remap(cur_s, partial) if partial else None
            if nxt is None:
                break
            cur_s = nxt
            cur_g = _grid(cur_s)
            cur_dec = _decisions(cur_s, cur_g)
    return None


def _plan_n(s: _Setup, g: _Grid, dec, n_laps: int):
    """The fastest valid N-lap plan (None if there is none)."""
    T = s.spec.race.duration_min * 60.0
    m = n_laps - s.spec.race.extra_laps
    slowest = max(d.lap_time_s for ds in dec.values() for d in ds)
    slowest = max([slowest, *(ev[1] for ev in s.events.values())])
    if s.spec.race.laps is None and s.start.time_s + (m - s.start.lap + 1) * slowest + 30.0 * len(s.events) < T:
        return None          # even the slowest laps cross line m before T: the race is longer than N laps
    laps = _dp_forward(s, g, dec, n_laps, 0.0, 0)
    if laps is None:
        return None
    early, late = _window(s, laps, n_laps)
    if not early:
        return None
    if late or s.spec.race.laps is not None:
        return laps
    # Too fast for N laps: raise a uniform lap-time floor on laps start..m until crossing m is after T.
    done = m - s.start.lap + 1
    lo = (T + STRICT_MARGIN_S - s.start.time_s) / done if done > 0 else 0.0
    # Above the slowest lap of the surrogate no lap is allowed at all: the floor is bisected below it.
    hi = min(lo + 30.0, max(d.lap_time_s for d in dec["race"]))
    if hi < lo:
        return None
    best = None
    for _ in range(14):
        mid = 0.5 * (lo + hi)
        cand = _dp_forward(s, g, dec, n_laps, mid, m)
        ok = cand is not None and all(_window(s, cand, n_laps))
        if ok:
            best, hi = cand, mid
        else:
            lo = mid
    return best


def _estimate_laps(s: _Setup) -> int:
    budget = s.e0 - s.e_floor - sum(v for k, v in s.deductions.items() if k >= s.start.lap)
    return _uniform_estimate(s.sur, s.spec, s.start, budget)[0]


def _plan(s: _Setup) -> tuple[list[LapPlan], int]:
    g = _grid(s)
    dec = _decisions(s, g)
    n = _estimate_laps(s)
    if s.spec.race.laps is not None:
        laps = _plan_n(s, g, dec, n)
        if laps is None:
            raise UserError(f"no plan finishes {n} laps within the energy, SOC floor and battery temperature limits")
        return laps, n
    tried_up = False
    while n >= s.start.lap:
        laps = _plan_n(s, g, dec, n)
        if laps is not None:
            if not tried_up:
                more = _plan_n(s, g, dec, n + 1)
                if more is not None:
                    n, laps, tried_up = n + 1, more, False
                    continue
            return laps, n
        tried_up = True
        n -= 1
    raise UserError("no plan completes the race within the energy, SOC floor and battery temperature limits "
                    "(raise the usable energy or the temperature limit, or widen the surrogate's domain)")


#: Step of the forward differences of the polish (kWh) and its iteration limit.
POLISH_STEP_KWH = 1e-5
POLISH_MAXITER = 200
#: SLSQP's stopping tolerance on the race time, s: far below the 0.1 s the refinement check allows, and
#: 1e-9 (tried first) cost ~1300 chain evaluations, 6.3 s, on a re-plan from lap 20 (1e-6: 0.56 s, the same plan
#: to 0.001 s; 1e-4 left visible jitter of 0.002 kWh between neighbouring laps).
POLISH_FTOL_S = 1e-6
#: SLSQP's constraints lie this far inside the limits (K, SOC x SOC_SCALE, kWh, s), so that its tolerance leaves
#: the result within them.
POLISH_INSIDE = 1e-3
SOC_SCALE = 100.0


def _chain(s: _Setup, laps: list[LapPlan], var: list[int], x: np.ndarray):
    """Lap times, temperatures, SOCs (B, N) and the energy drawn (B,) of ``laps`` with the energies of the laps
    ``var`` set to the columns of x (B, len(var)); modes, attack starts, events and stops as in ``laps``.  The
    state is clipped to the surrogate's domain (the constraints keep the optimum inside it)."""
    (s_lo, s_hi), (tb_lo, tb_hi) = s.sur.state_domain("race")
    b = x.shape[0]
    soc, temp = np.full(b, s.soc0), np.full(b, s.t0)
    times, temps, socs = [], [], []
    drawn = np.zeros(b)
    col = {lap_i: k for k, lap_i in enumerate(var)}
    for i, lp in enumerate(laps):
        if lp.fast_charge:
            temp = temp + s.charge_dt
            drawn = drawn - s.charge_kwh
        soc_c, t_c = np.clip(soc, s_lo, s_hi), np.clip(temp, tb_lo, tb_hi)
        if lp.mode in ("fcy", "safety_car"):
            _, lap_s, ev_kwh, power, speed = s.events[lp.lap]
            d_t, d_soc = s.battery.constant(lap_s, power, speed, soc_c, t_c, steps=20)
            t_lap, net = np.full(b, lap_s), np.full(b, ev_kwh)
        else:
            e = x[:, col[i]] if i in col else np.full(b, lp.energy_target_kwh)
            lo, hi = s.sur.energy_domain(lp.mode)
            e = np.clip(e, lo, hi)
            e_run = np.minimum(e + s.fanboost_kwh, hi) if lp.fanboost else e
            d_t, d_soc = (np.atleast_1d(v) for v in s.sur.battery_step(lp.mode, e_run, soc_c, t_c))
            t_lap = np.atleast_1d(s.sur.lap_time_s(lp.mode, e_run)) + (s.zone_loss if lp.attack_start else 0.0)
            net = np.atleast_1d(s.sur.energy_kwh(lp.mode, e))
        if lp.fast_charge:
            t_lap = t_lap + s.charge_time_s
        drawn = drawn + net + s.deductions.get(lp.lap, 0.0)
        soc, temp = soc - d_soc, temp + d_t
        times.append(t_lap)
        temps.append(temp)
        socs.append(soc)
    return np.stack(times, 1), np.stack(temps, 1), np.stack(socs, 1), drawn


def _polish(s: _Setup, laps: list[LapPlan], n_laps: int) -> tuple[list[LapPlan], dict]:
    """Continuous refinement of the DP plan: with its modes, attack and event laps kept, the energy of every race
    and attack lap is optimised (SLSQP, forward-difference Jacobians of the surrogate chain) for the least race
    time subject to, on every lap, T <= the limit and SOC >= the floor, the energy budget, and eq. 54b's window.
    This removes the DP's energy-grid error; the DP fixes the structure.  Returns the laps (unchanged if the
    polish fails or is not better) and a summary."""
    from scipy.optimize import minimize

    var = [i for i, lp in enumerate(laps) if lp.mode in ("race", "attack")]
    info = {"polished": False, "dp_race_time_s": laps[-1].crossing_s if laps else s.start.time_s}
    if not var:
        return laps, info
    race = s.spec.race
    x0 = np.array([laps[i].energy_target_kwh for i in var])
    bounds = [s.sur.energy_domain(laps[i].mode) for i in var]
    T = race.duration_min * 60.0
    m = n_laps - race.extra_laps
    i_m, i_m1 = m - s.start.lap, m - 1 - s.start.lap          # positions of crossings m and m-1 in laps
    limit = s.t_hi
    budget = s.e0 + (s.charge_kwh if any(lp.fast_charge for lp in laps) else 0.0)
    cache: dict = {}
    best: list = [info["dp_race_time_s"] - 1e-9, None]

    def evaluate(x):
        key = x.tobytes()
        if key not in cache:
            xs = np.vstack([x, x + POLISH_STEP_KWH * np.eye(x.size)])
            times, temps, socs, drawn = _chain(s, laps, var, xs)
            cross = s.start.time_s + np.cumsum(times, axis=1)
            # SLSQP works POLISH_INSIDE inside the limits; a point counts as feasible when it is within them.
            g = [limit - temps, (socs - s.floor_soc) * SOC_SCALE, (budget - drawn)[:, None]]
            if race.laps is None:
                if 0 <= i_m < len(laps):
                    g.append((cross[:, i_m] - T - STRICT_MARGIN_S)[:, None])
                if 0 <= i_m1 < len(laps):
                    g.append((T - cross[:, i_m1])[:, None])
            g = np.concatenate(g, axis=1)
            f = cross[:, -1]
            if np.all(g[0] >= 0.0) and f[0] < best[0]:
                best[:] = [f[0], x.copy()]          # the best feasible point seen (SLSQP may stop outside)
            g = g - POLISH_INSIDE
            cache.clear()
            cache[key] = (f[0], (f[1:] - f[0]) / POLISH_STEP_KWH, g[0], ((g[1:] - g[0]) / POLISH_STEP_KWH).T)
        return cache[key]

    res = minimize(lambda x: evaluate(x)[0], x0, jac=lambda x: evaluate(x)[1], method="SLSQP", bounds=bounds,
                   constraints=[{"type": "ineq", "fun": lambda x: evaluate(x)[2], "jac": lambda x: evaluate(x)[3]}],
                   options={"maxiter": POLISH_MAXITER, "ftol": POLISH_FTOL_S})
    x = np.clip(res.x, [b[0] for b in bounds], [b[1] for b in bounds])
    evaluate(x)
    info.update({"iterations": int(res.nit), "message": str(res.message)})
    if best[1] is None:
        return laps, info
    x = best[1]
    times, temps, socs, _ = _chain(s, laps, var, x[None])
    out, clock = [], s.start.time_s
    for k, lp in enumerate(laps):
        new = replace(lp)
        if k in var:
            e = float(x[var.index(k)])
            new.energy_target_kwh = e
            new.energy_kwh = float(s.sur.energy_kwh(lp.mode, e))
        new.lap_time_s = float(times[0, k])
        clock += new.lap_time_s
        new.crossing_s, new.t_batt_end_c, new.soc_end = clock, float(temps[0, k]), float(socs[0, k])
        out.append(new)
    info.update({"polished": True, "race_time_s": clock, "gain_s": info["dp_race_time_s"] - clock})
    return _Laps(out, getattr(laps, "margins", (0.0, 0.0)), getattr(laps, "setup", None)), info


def plan_race_dp(spec, sur: Surrogate, start: PlanState | None = None, *, attack: bool = True,
                 t_limit_c: float | None = None, no_limit: bool = False, energy_step_kwh: float | None = None,
                 temperature_step_k: float | None = None, refine: bool | None = None) -> RacePlan:
    """Most laps, then the least race time, by DP over laps (module docstring); ``start``: re-plan from there.

    ``attack=False`` forbids attack mode; ``t_limit_c`` overrides the temperature limit, ``no_limit`` drops it.
    """
    t_begin = time.perf_counter()
    start = start or PlanState()
    if start.lap < 1:
        raise UserError(f"--from-lap {start.lap}: laps count from 1")
    de = energy_step_kwh or spec.dp.energy_step_kwh
    dt = temperature_step_k or spec.dp.temperature_step_k
    if no_limit:
        spec = spec.model_copy(update={"race": spec.race.model_copy(update={"t_batt_limit_c": None})})
    s = _setup(spec, sur, start, de, dt, attack, t_limit_c)
    s, laps, n = _plan_mapped(s)
    laps, polish = _polish(s, laps, n)
    notes = list(s.notes)
    if s.e_floor > 0:
        notes.append(_pack_note(s, _chem_kwh(s)))
    hot = [lp.lap for lp in laps if s.t_limit is not None and lp.t_batt_end_c > s.t_hi - 0.05]
    if hot:
        notes.append(f"the battery temperature limit {s.t_hi:g} degC binds at the end of lap(s) "
                     f"{', '.join(map(str, hot))}: the plan lowers the energy of the laps before it to stay below it")
    margins = getattr(laps, "margins", (0.0, 0.0))
    plan = RacePlan(n, laps[-1].crossing_s if laps else start.time_s, spec.race.usable_energy_kwh,
                    s.t_limit, laps, start.lap, start.time_s, notes,
                    grid={"energy_step_kwh": de, "temperature_step_k": dt, "attack_laps_per_activation": s.attack_laps,
                          "dp_margin_below_limit_k": margins[0], "dp_margin_above_floor_soc": margins[1],
                          "polish": polish},
                    soc_floor=spec.race.soc_floor)
    if refine if refine is not None else spec.dp.refine_check:
        fine = _setup(spec, sur, start, de / 2, dt / 2, attack, t_limit_c)
        fine, laps_f, n_f = _plan_mapped(fine)
        laps_f, polish_f = _polish(fine, laps_f, n_f)
        change = (laps_f[-1].crossing_s - plan.race_time_s) if n_f == n else math.nan
        dp_change = (polish_f["dp_race_time_s"] - polish["dp_race_time_s"]) if n_f == n else math.nan
        plan.refinement = {"energy_step_kwh": de / 2, "temperature_step_k": dt / 2, "laps": n_f,
                           "race_time_s": laps_f[-1].crossing_s, "race_time_change_s": change,
                           "dp_race_time_change_s": dp_change,
                           "same_attack_laps": [lp.lap for lp in laps_f if lp.attack_start] ==
                           [lp.lap for lp in laps if lp.attack_start],
                           "ok": n_f == n and abs(change) < REFINE_TOL_S}
        if not plan.refinement["ok"]:
            plan.notes.append(f"refining the DP grids changed the result ({n_f} laps, {change:+.3f} s): use finer "
                              "[dp] steps")
    plan.solve_time_s = time.perf_counter() - t_begin
    return plan


# ----------------------------------------------------------------------------------------------------------
# The paper's uniform plan on the same surrogate


def uniform_curve(sur: Surrogate):
    """The race-mode lap-time model as an ``EnergyCurve`` (eq. 54a: power basis), its top the uncapped lap."""
    from numpy.polynomial import Legendre, Polynomial

    from fe_strategy.analysis.fit import EnergyCurve

    m = sur.model("race", "lap_time_s")
    lo, hi = m.lo[0], m.hi[0]
    poly = Legendre(m.coef, domain=[lo, hi]).convert(kind=Polynomial)
    return EnergyCurve(coefficients=tuple(poly.coef[::-1]), domain_kwh=(lo, hi), unconstrained_lap_s=float(m(hi)),
                       unconstrained_energy_kwh=hi, rmse_s=m.rmse, n_points=m.n_points, source=str(sur.path))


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
    for r in runs:
        laps = str(r["lap"]) if r["last"] == r["lap"] else f"{r['lap']}-{r['last']}"
        d = [x for x in r["deltas"] if x is not None]
        energy = ""
        if d:
            lo, hi = min(d), max(d)
            energy = f"energy {lo:+.3f} kWh" if abs(hi - lo) < 5e-4 else f"energy {r['deltas'][0]:+.3f} to " \
                f"{r['deltas'][-1]:+.3f} kWh"
        out.append({"lap": r["lap"], "laps": laps, "why": ", ".join(x for x in (r["key"], energy) if x)})
    return out


def compare_uniform(spec, sur: Surrogate, plan: RacePlan) -> dict:
    """The uniform plan of `race-plan` (eq. 54b, same race, no thermal limit) against the DP plan, and what the
    uniform plan would do to the modelled pack (SOC and temperature along it on the surrogate)."""
    from fe_strategy.analysis.raceplan import plan_race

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
    for lp in plan.plan:
        why = []
        if lp.mode == "attack":
            why.append("attack mode")
        if lp.mode in ("fcy", "safety_car"):
            why.append(lp.mode.replace("_", " "))
        if lp.fast_charge:
            why.append("fast-charge stop")
        if lp.fanboost:
            why.append("fanboost")
        delta = None
        if abs(lp.energy_kwh - uni.energy_per_lap_kwh) > 0.02 and lp.mode in ("race", "attack"):
            delta = lp.energy_kwh - uni.energy_per_lap_kwh
            if plan.t_batt_limit_c is not None and lp.t_batt_end_c > plan.t_batt_limit_c - 1.0:
                why.append("battery within 1 K of its temperature limit")
        if why or delta is not None:
            items.append((lp.lap, ", ".join(why), delta))
    out["differences"] = _runs(items)
    return out
