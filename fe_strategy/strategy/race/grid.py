"""The DP's discretisation: the (energy, temperature) grid, the rule states, and the decisions of one lap.

* ``StateGrid``: energy remaining on a grid of ``energy_step_kwh`` (rows) and battery temperature on a grid of
  ``temperature_step_k`` (columns), with the SOC of each row from the SOC map;
* ``RuleState``: the discrete part of the state (attack activations not started, laps left in the running
  one, unused Fanboost, unused fast-charge stop);
* ``LapDecision``: one mode and energy target of a lap (on the energy grid), with its lap time, net energy and
  temperature rise over the grid; ``LapOptions``: the decisions open from one rule state, grouped by kind.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from fe_strategy.errors import UserError
from fe_strategy.strategy.race.setup import EventLap, RaceSetup

__all__ = ["LapDecision", "LapOptions", "RuleState", "StateGrid", "deducted_steps", "energy_band", "lap_decisions",
           "lap_options", "make_grid", "rows_outside_limits", "rule_states", "start_row", "start_rule_state"]


@dataclass
class StateGrid:
    """The DP's state grid: energy-remaining rows and battery-temperature columns."""

    energy_kwh: np.ndarray        # energy remaining, kWh (row i: i * energy_step_kwh)
    t_batt_c: np.ndarray          # battery temperature, degC
    soc: np.ndarray               # SOC of each row (the SOC map)
    row_ok: np.ndarray            # rows inside the surrogate's SOC domain and above the floor


def make_grid(setup: RaceSetup) -> StateGrid:
    """The energy rows from 0 to the start energy (plus a fast charge) and the temperature columns from the grid's
    low end to its top, with the SOC of each row."""
    top = setup.energy_start_kwh + setup.charge_kwh
    n_e = int(math.floor(top / setup.energy_step_kwh + 1e-9)) + 1
    energy = np.arange(n_e) * setup.energy_step_kwh
    n_t = max(2, int(math.ceil((setup.t_batt_high_c - setup.t_batt_low_c) / setup.temperature_step_k - 1e-9)) + 1)
    temperature = np.linspace(setup.t_batt_low_c, setup.t_batt_high_c, n_t)
    drawn, socs = setup.soc_map
    soc = np.interp(setup.energy_start_kwh - energy, drawn, socs)
    (s_lo, s_hi), _ = setup.surrogate.state_domain("race")
    ok = (energy >= setup.energy_floor_kwh - 1e-9) & (soc >= s_lo - 1e-9)
    return StateGrid(energy, temperature, np.clip(soc, s_lo, s_hi), ok)


def start_row(setup: RaceSetup, grid: StateGrid) -> int:
    """The energy row of the start state."""
    return min(int(math.floor(setup.energy_start_kwh / setup.energy_step_kwh + 1e-9)), grid.energy_kwh.size - 1)


@dataclass
class LapDecision:
    """One decision for a lap: a power mode and an energy target on the grid, with what it costs."""

    mode: str
    target_steps: int             # energy target in grid steps (E = target_steps * energy_step_kwh)
    net_steps: int                # net energy in grid steps (rounded up)
    lap_time_s: float
    net_kwh: float
    delta_t_k: np.ndarray         # (rows, columns) temperature rise over the lap
    fanboost: bool = False


def lap_decisions(setup: RaceSetup, grid: StateGrid) -> dict[str, list[LapDecision]]:
    """Per mode, every energy target on the grid inside the surrogate's domain (and, with Fanboost, each target
    run at target + the Fanboost energy while only the target is charged)."""
    sur, step = setup.surrogate, setup.energy_step_kwh
    out: dict[str, list[LapDecision]] = {}
    for mode in setup.modes:
        lo, hi = sur.energy_domain(mode)
        tol = 1e-6 / step          # the surrogate accepts its domain edges within DOMAIN_TOL
        targets = np.arange(int(math.ceil(lo / step - tol)), int(math.floor(hi / step + tol)) + 1)
        if targets.size == 0:
            raise UserError(f"{sur.path}: the {mode}-mode energy domain [{lo:g}, {hi:g}] kWh holds no point of the "
                            f"DP energy grid ({step:g} kWh); use a finer [dp] energy_step_kwh")
        energies = targets * step
        times = np.atleast_1d(sur.lap_time_s(mode, energies))
        nets = np.atleast_1d(sur.energy_kwh(mode, energies))
        rises = sur.model(mode, "delta_t_k").grid(energies, grid.soc, grid.t_batt_c)
        decisions = [LapDecision(mode, int(k), int(math.ceil(nets[j] / step - 1e-6)), float(times[j]),
                                 float(nets[j]), rises[j]) for j, k in enumerate(targets)]
        if setup.fanboost_kwh > 0:
            boosted = energies + setup.fanboost_kwh
            inside = boosted <= hi + 1e-9
            if np.any(inside):
                boosted_times = np.atleast_1d(sur.lap_time_s(mode, boosted[inside]))
                boosted_rises = sur.model(mode, "delta_t_k").grid(boosted[inside], grid.soc, grid.t_batt_c)
                plain = [decision for decision, ok in zip(decisions, inside, strict=True) if ok]
                for j, decision in enumerate(plain):
                    decisions.append(LapDecision(mode, decision.target_steps, decision.net_steps,
                                                 float(boosted_times[j]), decision.net_kwh, boosted_rises[j],
                                                 fanboost=True))
        out[mode] = decisions
    return out


@dataclass(frozen=True)
class RuleState:
    """The discrete part of the DP state: what the sporting rules still allow."""

    attacks_left: int             # activations not started
    attack_laps_left: int         # laps left in the running activation
    fanboost_left: bool
    charge_left: bool


def rule_states(setup: RaceSetup) -> list[RuleState]:
    """Every rule state the race can be in."""
    runs = range(max(1, setup.laps_per_attack))
    return [RuleState(a, r, f, c) for a in range(setup.attacks_left + 1) for r in runs
            for f in ((False, True) if setup.fanboost_left else (False,))
            for c in ((False, True) if setup.charge_left else (False,))]


def start_rule_state(setup: RaceSetup) -> RuleState:
    """The rule state at the start: no activation running."""
    return RuleState(setup.attacks_left, 0, setup.fanboost_left, setup.charge_left)


def energy_band(setup: RaceSetup, grid: StateGrid, decisions, lap: int, n_laps: int) -> tuple[int, int]:
    """Rows of energy worth computing before ``lap``: reachable from the start and enough left for the rest."""
    e_max = max(decision.net_kwh for batch in decisions.values() for decision in batch)
    e_min = min(decision.net_kwh for batch in decisions.values() for decision in batch)
    ev_min = min((event.energy_kwh for event in setup.events.values()), default=e_min)
    done = lap - setup.start.lap
    spent = sum(v for k, v in setup.deductions.items() if setup.start.lap <= k < lap)
    hi = setup.energy_start_kwh + (setup.charge_kwh if setup.charge_left else 0.0) - done * min(e_min, ev_min)
    lo = max(setup.energy_start_kwh - done * e_max - spent - 1e-9,
             setup.energy_floor_kwh - spent + (n_laps - lap + 1) * min(e_min, ev_min) - 1e-9, 0.0)
    i_hi = min(grid.energy_kwh.size - 1, int(math.floor(hi / setup.energy_step_kwh + 1e-9)) + 1)
    i_lo = min(max(0, int(math.floor(lo / setup.energy_step_kwh)) - 1), grid.energy_kwh.size - 1)
    return i_lo, max(i_lo, i_hi)


@dataclass
class LapOptions:
    """Options of one kind from one rule state: a batch of energy decisions (or one event lap)."""

    kind: str                     # race, attack or event
    next_state: RuleState
    attack_start: bool
    charge: bool
    fanboost: bool
    decisions: list               # LapDecision, or [None] for an event lap


def lap_options(setup: RaceSetup, state: RuleState, decisions, event: EventLap | None) -> list[LapOptions]:
    """The options of a lap from ``state``: the event lap under an event; else race (or the running attack) laps,
    an attack start, each with or without the fast-charge stop and Fanboost still unused."""
    if event is not None:
        after = RuleState(state.attacks_left, max(0, state.attack_laps_left - 1), state.fanboost_left,
                          state.charge_left)
        return [LapOptions("event", after, False, False, False, [None])]
    kinds = []
    if state.attack_laps_left > 0:
        kinds.append(("attack", RuleState(state.attacks_left, state.attack_laps_left - 1, state.fanboost_left,
                                          state.charge_left), False))
    else:
        kinds.append(("race", state, False))
        if state.attacks_left > 0 and "attack" in decisions:
            kinds.append(("attack", RuleState(state.attacks_left - 1, setup.laps_per_attack - 1, state.fanboost_left,
                                              state.charge_left), True))
    out: list[LapOptions] = []
    for charge in ((False, True) if state.charge_left else (False,)):
        for boost in ((False, True) if state.fanboost_left else (False,)):
            for mode, after, attack_start in kinds:
                batch = [decision for decision in decisions[mode] if decision.fanboost == boost]
                if not batch:
                    continue
                after_stop = replace(after, charge_left=after.charge_left and not charge,
                                     fanboost_left=after.fanboost_left and not boost)
                out.append(LapOptions(mode, after_stop, attack_start, charge, boost, batch))
    return out


def deducted_steps(setup: RaceSetup, lap: int) -> int:
    """Energy-grid steps deducted (events) before ``lap`` since the start of the plan."""
    return int(round(sum(v for k, v in setup.deductions.items() if setup.start.lap <= k < lap)
                     / setup.energy_step_kwh))


def rows_outside_limits(setup: RaceSetup, grid: StateGrid, lap: int) -> np.ndarray:
    """Rows whose state before ``lap`` is below the floor or outside the SOC domain: a deduction lowers the energy
    but draws nothing from the pack, so the SOC of a row is that of the row plus the deductions so far."""
    rows = np.clip(np.arange(grid.energy_kwh.size) + deducted_steps(setup, lap), 0, grid.energy_kwh.size - 1)
    return ~grid.row_ok[rows]
