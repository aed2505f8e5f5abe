"""What limits a race plan, with numbers (``RacePlan.limit``), and, when there is none, what makes the race
infeasible (``NoPlanError.verdict``).

A plan's verdict (``plan_verdict``) is the first of these that binds:

* ``rules``: the usable energy (the race file's, less the deductions of full-course yellows and safety cars,
  plus a fast-charge stop's energy) is used to within ``energy_margin_kwh``;
* ``pack``: the SOC reaches the floor (within ``soc_margin``), with the energy the pack as modelled delivers
  above it, what it holds at open-circuit voltage and the I^2 R loss (the numbers of the pack note);
* ``temperature``: a lap ends within ``temperature_margin_k`` of the battery temperature limit (or of the top of
  the surrogate's temperature domain, if that is lower), with the usable energy left unused;
* ``window``: none of them binds, and the race-length window of the rules does: line m (m = N - extra_laps) is
  crossed within ``window_margin_s`` after the race time, so more energy would finish lap m before it and need a
  lap more, which does not fit;
* ``power``: none of them binds, and every lap runs the uncapped lap (the car's power limit, the top of the
  surrogate's energy domain);
* ``none``: nothing binds that the verdict knows of.

The margins are the polish's (its constraints lie ``POLISH_INSIDE`` inside the limits); a plan the polish did
not improve is the DP's, which plans its margins (``search.MARGINS``) and its energy grid inside the limits, so
those are added.  ``binding`` lists every limit that binds, the verdict's first.

With no plan (``no_plan_verdict``) the verdict comes from the *coolest lap chain*: every race lap at the lowest
energy of the surrogate's domain, the mandatory attack laps (if any) first, at attack mode's lowest energy, and
the event laps as the race file has them, chained on the surrogate from the start state until the race is
complete.  Its kind is the limit it passes first (``rules``: the energy drawn exceeds the usable energy,
``pack``: the SOC falls below the floor, ``temperature``: the battery goes above the limit), or ``domain`` when
it stays within all three (the DP found no plan inside the surrogate's domain for another reason).  It is the
least energy a finished race can draw inside the surrogate's domain, so a limit it passes is the one to raise; it
is a diagnosis, not a proof (attack laps placed later could, for instance, run a little cooler).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from fe_strategy.strategy.race.plan import LapPlan
from fe_strategy.strategy.race.setup import RaceSetup, open_circuit_kwh
from fe_strategy.strategy.stint_plan import STRICT_MARGIN_S

__all__ = ["ENERGY_MARGIN_KWH", "KINDS", "SOC_MARGIN", "TEMPERATURE_MARGIN_K", "LimitVerdict", "no_plan_verdict",
           "plan_verdict"]

#: The verdicts of a plan, in the order they are tried; ``domain`` is only a no-plan verdict.
KINDS = ("rules", "pack", "temperature", "window", "power", "none")
#: A polished plan binds a limit when it is this close to it (kWh of usable energy, SOC, K).
ENERGY_MARGIN_KWH = 0.01
SOC_MARGIN = 0.001
TEMPERATURE_MARGIN_K = 0.05
#: The race-length window binds when line m is crossed this soon after the race time, s (the DP's lap-time floor
#: is bisected to a few ms per lap).
WINDOW_MARGIN_S = 0.1
#: A lap whose energy target is this close to the top of the surrogate's energy domain runs the uncapped lap, and
#: one this close to its bottom sits on the domain's edge (a lower energy cap might give a better plan), kWh.
EDGE_LAP_KWH = 1e-3


@dataclass
class LimitVerdict:
    """What limits a plan (``kind``, one of KINDS, or ``domain`` without a plan), every limit that binds, one
    line saying so with its numbers, and the numbers (kWh, SOC, degC, lap)."""

    kind: str
    text: str
    binding: list[str] = field(default_factory=list)
    numbers: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"kind": self.kind, "text": self.text, "binding": list(self.binding), **self.numbers}


def _temperature_label(setup: RaceSetup) -> str:
    """The temperature limit the plan keeps, as text: the race file's, or the surrogate's domain top below it."""
    limit = setup.t_batt_limit_c
    if limit is None:
        return f"the top of the surrogate's temperature domain, {setup.t_batt_high_c:g} degC (no limit set)"
    if setup.t_batt_high_c < limit - 1e-9:
        return f"the top of the surrogate's temperature domain, {setup.t_batt_high_c:g} degC (limit {limit:g} degC)"
    return f"the limit {limit:g} degC"


def _available_kwh(setup: RaceSetup, laps: list[LapPlan]) -> tuple[float, float]:
    """(energy the laps may use: the energy left at the start, plus a stop's, less the deductions to come;
    the deductions), kWh."""
    deducted = sum(v for k, v in setup.deductions.items() if k >= setup.start.lap)
    charge = setup.charge_kwh if any(lap.fast_charge for lap in laps) else 0.0
    return setup.energy_start_kwh + charge - deducted, deducted


def _window_and_edges(setup: RaceSetup, laps: list[LapPlan]) -> dict:
    """The lap m whose line crossing must follow the race time T and how long after T it is (None for a fixed lap
    count), whether every lap runs the uncapped lap, and the laps at the bottom of the surrogate's energy domain."""
    race = setup.spec.race
    m = len(laps) + setup.start.lap - 1 - race.extra_laps
    crossing = {lap.lap: lap.crossing_s for lap in laps}.get(m)
    after_s = None if race.laps is not None or crossing is None else crossing - race.duration_min * 60.0
    driven = [lap for lap in laps if lap.mode in ("race", "attack") and lap.energy_target_kwh is not None]
    domain = {lap.mode: setup.surrogate.energy_domain(lap.mode) for lap in driven}
    return {"window_lap": m if after_s is not None else None, "window_after_s": after_s,
            "window_margin_s": WINDOW_MARGIN_S,
            "laps_at_top": bool(driven) and all(lap.energy_target_kwh >= domain[lap.mode][1] - EDGE_LAP_KWH
                                                for lap in driven),
            "laps_at_bottom": [lap.lap for lap in driven
                               if lap.energy_target_kwh <= domain[lap.mode][0] + EDGE_LAP_KWH]}


def plan_verdict(setup: RaceSetup, laps: list[LapPlan], margins: tuple[float, float] = (0.0, 0.0),
                 polished: bool = True) -> LimitVerdict:
    """The verdict of a plan (module docstring); ``margins``: the DP's (K, SOC), added with its energy step when
    the plan is not ``polished``."""
    available, deducted = _available_kwh(setup, laps)
    used = float(sum(lap.energy_kwh for lap in laps))
    unused = available - used
    e_tol = ENERGY_MARGIN_KWH + (0.0 if polished else setup.energy_step_kwh)
    soc_tol = SOC_MARGIN + (0.0 if polished else margins[1])
    t_tol = TEMPERATURE_MARGIN_K + (0.0 if polished else margins[0])
    soc_min = min(lap.soc_end for lap in laps)
    peak = max(laps, key=lambda lap: lap.t_batt_end_c)
    hot = [lap.lap for lap in laps if lap.t_batt_end_c >= setup.t_batt_high_c - t_tol]
    chem = open_circuit_kwh(setup)
    numbers = {"energy_used_kwh": used, "energy_available_kwh": available, "energy_unused_kwh": unused,
               "usable_energy_kwh": float(setup.spec.race.usable_energy_kwh), "deducted_kwh": deducted,
               "pack_delivers_kwh": setup.pack_kwh, "pack_open_circuit_kwh": chem,
               "pack_loss_kwh": chem - setup.pack_kwh, "pack_lap_energy_kwh": setup.lap_energy_ref_kwh,
               "soc_end": laps[-1].soc_end, "soc_min": soc_min, "soc_floor": setup.soc_floor,
               "peak_t_batt_c": peak.t_batt_end_c, "peak_lap": peak.lap, "t_batt_limit_c": setup.t_batt_high_c,
               "limit_laps": hot, "energy_margin_kwh": e_tol, "soc_margin": soc_tol, "temperature_margin_k": t_tol}
    numbers.update(_window_and_edges(setup, laps))
    after_s = numbers["window_after_s"]
    binding = [kind for kind, on in (("rules", unused <= e_tol), ("pack", soc_min - setup.soc_floor <= soc_tol),
                                     ("temperature", bool(hot))) if on]
    if not binding:
        binding = ["window"] if after_s is not None and after_s <= WINDOW_MARGIN_S else \
            ["power"] if numbers["laps_at_top"] else []
    kind = binding[0] if binding else "none"
    return LimitVerdict(kind, _plan_text(setup, kind, binding, numbers), binding, numbers)


def _plan_text(setup: RaceSetup, kind: str, binding: list[str], n: dict) -> str:
    """The verdict's line: the kind, then its numbers (``n``: ``plan_verdict``'s), then the other limits that
    bind and the laps at the bottom of the surrogate's energy domain."""
    used, available, unused, chem = n["energy_used_kwh"], n["energy_available_kwh"], n["energy_unused_kwh"], \
        n["pack_open_circuit_kwh"]
    limit = _temperature_label(setup)
    parts = {
        "rules": f"rules: the plan uses {used:.2f} of the {available:.2f} kWh usable"
                 + (f" ({n['deducted_kwh']:.2f} kWh deducted under full-course yellow / safety car)"
                    if n["deducted_kwh"] else ""),
        "pack": f"pack: the SOC reaches the floor {n['soc_floor']:g} (SOC {n['soc_min']:.3f}); the pack as modelled "
                f"delivers {n['pack_delivers_kwh']:.2f} kWh above it ({available:.2f} kWh usable), holds {chem:.2f} "
                f"kWh at open-circuit voltage and loses {n['pack_loss_kwh']:.2f} kWh of that as I^2 R heat at about "
                f"{n['pack_lap_energy_kwh']:.2f} kWh per lap; the plan uses {used:.2f} kWh",
        "temperature": f"temperature: the battery reaches {n['peak_t_batt_c']:.2f} degC on lap {n['peak_lap']}, "
                       f"{limit}, with {unused:.2f} of the {available:.2f} kWh usable unused"
                       + (f" ({n['pack_delivers_kwh'] - used:.2f} kWh of what the pack delivers above its floor)"
                          if n["pack_delivers_kwh"] < available - n["energy_margin_kwh"] else ""),
    }
    slack = (f"{unused:.2f} of the {available:.2f} kWh usable unused, SOC {n['soc_min']:.3f} (floor "
             f"{n['soc_floor']:g}), peak {n['peak_t_batt_c']:.2f} degC ({limit})")
    if kind == "window":
        text = (f"window: the race-length window of the rules: line {n['window_lap']} is crossed "
                f"{n['window_after_s']:.3f} s after the {setup.spec.race.duration_min:g} min, so a faster plan would "
                f"need a lap more, which does not fit; {slack}")
    elif kind == "power":
        text = (f"power: every lap runs the uncapped lap (the car's power limit, the top of the surrogate's energy "
                f"domain); {slack}")
    elif kind == "none":
        text = f"none: no limit binds: {slack}"
    else:
        text = parts[kind] + "".join(f"; {parts[other].replace(':', ' binds too:', 1)}" for other in binding[1:])
    if n["laps_at_bottom"]:
        text += (f"; {len(n['laps_at_bottom'])} lap(s) run at the lowest energy of the surrogate's domain "
                 f"({setup.surrogate.energy_domain('race')[0]:.2f} kWh): a lower energy cap in [surrogate] may give a "
                 "better plan")
    return text


@dataclass
class _Chain:
    """The coolest lap chain: its laps, the lap each limit is first passed on, and where it stops."""

    laps: int = 0
    drawn_kwh: float = 0.0
    peak_t_batt_c: float = -math.inf
    peak_lap: int = 0
    soc_min: float = math.inf
    passed: dict = field(default_factory=dict)     # kind -> first lap past it
    left_domain_lap: int | None = None
    complete: bool = False


def _chain_modes(setup: RaceSetup) -> dict[int, str]:
    """The mode of each lap of the coolest chain: event laps as the race file has them, the mandatory attack laps
    first (on the first laps that are not event laps), race mode otherwise."""
    attack = setup.spec.attack
    n_attack = setup.attacks_left * setup.laps_per_attack if attack is not None and attack.mandatory else 0
    modes, lap = {}, setup.start.lap
    while n_attack > 0:
        if lap not in setup.events:
            modes[lap] = "attack"
            n_attack -= 1
        lap += 1
    return modes


def _coolest_chain(setup: RaceSetup, max_laps: int = 400) -> tuple[_Chain, dict[str, float]]:
    """Chain the coolest laps (module docstring) until the race is complete, or the chain leaves the surrogate's
    domain; (the chain, the energy per lap of each mode)."""
    sur, race = setup.surrogate, setup.spec.race
    (s_lo, s_hi), (tb_lo, tb_hi) = sur.state_domain("race")
    energy = {mode: sur.energy_domain(mode)[0] for mode in setup.modes}
    modes = _chain_modes(setup)
    duration_s = race.duration_min * 60.0
    soc, temp, clock = setup.soc_start, setup.t_batt_start_c, setup.start.time_s
    chain, laps_after_t = _Chain(), None
    available = setup.energy_start_kwh
    starts = {lap for i, lap in enumerate(sorted(modes)) if i % max(1, setup.laps_per_attack) == 0}
    for lap in range(setup.start.lap, setup.start.lap + max_laps):
        if not (s_lo - 1e-9 <= soc <= s_hi + 1e-9 and tb_lo - 1e-9 <= temp <= tb_hi + 1e-9):
            chain.left_domain_lap = lap - 1
            break
        event = setup.events.get(lap)
        if event is not None:
            d_t, d_soc = (float(x) for x in setup.battery.constant(event.lap_time_s, event.power_w, event.speed_ms,
                                                                    soc, temp))
            t_lap, net = event.lap_time_s, event.energy_kwh
        else:
            mode = modes.get(lap, "race")
            e = energy[mode]
            d_t, d_soc = (float(x) for x in sur.battery_step(mode, e, soc, temp))
            t_lap = float(sur.lap_time_s(mode, e)) + (setup.zone_loss_s if lap in starts else 0.0)
            net = float(sur.energy_kwh(mode, e))
        soc, temp, clock = soc - d_soc, temp + d_t, clock + t_lap
        chain.drawn_kwh += net + setup.deductions.get(lap, 0.0)
        chain.laps = lap
        if temp > chain.peak_t_batt_c:
            chain.peak_t_batt_c, chain.peak_lap = temp, lap
        chain.soc_min = min(chain.soc_min, soc)
        for kind, past in (("rules", chain.drawn_kwh > available + 1e-9), ("pack", soc < setup.soc_floor - 1e-9),
                           ("temperature", temp > setup.t_batt_high_c + 1e-9)):
            if past:
                chain.passed.setdefault(kind, lap)
        if race.laps is not None:
            if lap >= race.laps:
                chain.complete = True
                break
        elif laps_after_t is None and clock >= duration_s + STRICT_MARGIN_S:
            laps_after_t = 0
        elif laps_after_t is not None:
            laps_after_t += 1
        if laps_after_t is not None and laps_after_t >= race.extra_laps:
            chain.complete = True
            break
    return chain, energy


def no_plan_verdict(setup: RaceSetup) -> LimitVerdict:
    """Why no plan exists: the first limit the coolest lap chain passes (module docstring)."""
    chain, energy = _coolest_chain(setup)
    available = setup.energy_start_kwh
    laps_text = f"race laps at {energy['race']:.2f} kWh, the lowest of the surrogate's domain" + (
        f", the mandatory attack laps first at {energy['attack']:.2f} kWh" if "attack" in _chain_modes(setup).values()
        else "")
    end = (f"it finishes the race after lap {chain.laps}" if chain.complete else
           f"it leaves the surrogate's domain after lap {chain.left_domain_lap}" if chain.left_domain_lap is not None
           else f"it does not finish within {chain.laps} laps")
    numbers = {"chain_energy_per_lap_kwh": energy, "chain_laps": chain.laps, "chain_complete": chain.complete,
               "chain_left_domain_after_lap": chain.left_domain_lap, "chain_energy_kwh": chain.drawn_kwh,
               "energy_available_kwh": available, "peak_t_batt_c": chain.peak_t_batt_c, "peak_lap": chain.peak_lap,
               "t_batt_limit_c": setup.t_batt_high_c, "soc_min": chain.soc_min, "soc_floor": setup.soc_floor,
               "pack_delivers_kwh": setup.pack_kwh, "passed_on_lap": dict(chain.passed)}
    said = {
        "rules": f"rules: even the coolest lap chain ({laps_text}) draws more than the {available:.2f} kWh usable "
                 f"on lap {chain.passed.get('rules')} ({chain.drawn_kwh:.2f} kWh by lap {chain.laps}; {end})",
        "pack": f"pack: even the coolest lap chain ({laps_text}) runs the SOC below the floor {setup.soc_floor:g} on "
                f"lap {chain.passed.get('pack')} (SOC {chain.soc_min:.3f} by lap {chain.laps}; the pack as modelled "
                f"delivers {setup.pack_kwh:.2f} kWh above its floor; {end})",
        "temperature": f"temperature: even the coolest lap chain ({laps_text}) heats the battery past "
                       f"{_temperature_label(setup)} on lap {chain.passed.get('temperature')} and reaches "
                       f"{chain.peak_t_batt_c:.2f} degC on lap {chain.peak_lap} ({end})",
    }
    binding = sorted(chain.passed, key=lambda kind: (chain.passed[kind], KINDS.index(kind)))
    if binding:
        kind = binding[0]
        text = said[kind] + "".join(f"; {said[other].split(': ', 1)[0]} too on lap {chain.passed[other]}"
                                    for other in binding[1:])
    else:
        kind = "domain"
        text = (f"domain: the coolest lap chain ({laps_text}) stays within the limits (peak {chain.peak_t_batt_c:.2f} "
                f"degC, SOC {chain.soc_min:.3f}, {chain.drawn_kwh:.2f} of {available:.2f} kWh; {end}), yet no lap "
                "sequence inside the surrogate's domain finishes the race")
    return LimitVerdict(kind, text, binding, numbers)
