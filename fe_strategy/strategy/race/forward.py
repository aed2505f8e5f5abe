"""The forward pass of the race DP: the plan from the start state, lap by lap, on the value function.

At each lap the decision minimising lap time + V_{lap+1} is chosen, evaluated at the chained state (the
surrogate's own SOC drop and temperature rise from the SOC and temperature reached, not the DP's grid), so
that every lap of the plan keeps T at or below the limit and the SOC at or above the floor.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from fe_strategy.strategy.race.dp import INF, BackwardValues, value_at
from fe_strategy.strategy.race.grid import (
    LapOptions,
    RuleState,
    StateGrid,
    deducted_steps,
    lap_options,
    start_row,
    start_rule_state,
)
from fe_strategy.strategy.race.plan import LapPlan
from fe_strategy.strategy.race.setup import RaceSetup

__all__ = ["forward_pass"]


class _Choice(NamedTuple):
    """The best option of a lap so far: its value, the options and the decision in them, and the state after."""

    value: float
    options: LapOptions
    decision: int
    lap_time_s: float
    row: int
    t_batt_c: float
    soc: float


class _State(NamedTuple):
    """Where the plan is before a lap: energy row, rule state, SOC and battery temperature."""

    row: int
    rules: RuleState
    soc: float
    t_batt_c: float


def forward_pass(setup: RaceSetup, grid: StateGrid, decisions, backward: BackwardValues, n_laps: int,
                 floor_s: float = 0.0, floor_laps: int = 0, partial: list | None = None) -> list[LapPlan] | None:
    """The plan from the start state (module docstring).  None when no decision is feasible from the state
    reached (the laps up to there are put in ``partial``)."""
    state = _State(start_row(setup, grid), start_rule_state(setup), setup.soc_start, setup.t_batt_start_c)
    clock = setup.start.time_s
    out = []
    for lap in range(setup.start.lap, n_laps + 1):
        choice = _best_choice(setup, grid, decisions, backward, lap, state, floor_s, floor_laps)
        if choice is None:
            if partial is not None:
                partial.extend(out)
            return None
        lap_plan = _lap_plan(setup, lap, choice)
        clock += lap_plan.lap_time_s
        lap_plan.crossing_s = clock
        out.append(lap_plan)
        state = _State(choice.row, choice.options.next_state, choice.soc, choice.t_batt_c)
    return out


def _option_outcomes(setup: RaceSetup, options: LapOptions, event, lap: int, soc_in: float, t_in: float,
                     floor_s: float, floor_laps: int):
    """(temperature rise, SOC drop, net energy steps, lap time) of each decision of ``options`` from the chained
    SOC and temperature (clipped to the surrogate's domain)."""
    sur, step = setup.surrogate, setup.energy_step_kwh
    (s_lo, s_hi), (tb_lo, tb_hi) = sur.state_domain("race")
    soc_c, t_c = min(max(soc_in, s_lo), s_hi), min(max(t_in, tb_lo), tb_hi)
    if options.kind == "event":
        d_t, d_soc = (np.atleast_1d(np.asarray(x, float)) for x in
                      setup.battery.constant(event.lap_time_s, event.power_w, event.speed_ms, np.array(soc_c),
                                             np.array(t_c)))
        return d_t, d_soc, np.array([int(math.ceil(event.energy_kwh / step - 1e-6))]), np.array([event.lap_time_s])
    batch = options.decisions
    e_run = np.array([(decision.target_steps * step + setup.fanboost_kwh) if decision.fanboost
                      else decision.target_steps * step for decision in batch])
    d_t = np.atleast_1d(sur.delta_t_k(options.kind, e_run, soc_c, t_c))
    d_soc = np.atleast_1d(sur.delta_soc(options.kind, e_run, soc_c, t_c))
    shifts = np.array([decision.net_steps for decision in batch])
    costs = np.array([decision.lap_time_s for decision in batch]) + (setup.zone_loss_s if options.attack_start else 0.0)
    if lap <= floor_laps:
        costs = np.where(costs < floor_s, INF, costs)
    return d_t, d_soc, shifts, costs


def _best_choice(setup: RaceSetup, grid: StateGrid, decisions, backward: BackwardValues, lap: int, state: _State,
                 floor_s: float, floor_laps: int) -> _Choice | None:
    """The option and decision of ``lap`` with the least lap time + V_{lap+1} whose chained state keeps the
    limits; None if there is none."""
    event = setup.events.get(lap)
    deduct = int(round(setup.deductions.get(lap, 0.0) / setup.energy_step_kwh))
    shift_next = deducted_steps(setup, lap + 1)
    charge_shift = int(round(setup.charge_kwh / setup.energy_step_kwh))
    v_ahead, tmax_ahead = backward.ahead[lap]
    best = None
    for options in lap_options(setup, state.rules, decisions, event):
        v_next = v_ahead[backward.index[options.next_state]]
        t_next = tmax_ahead[backward.index[options.next_state]]
        t_in = state.t_batt_c + (setup.charge_rise_k if options.charge else 0.0)
        d_t, d_soc, shifts, costs = _option_outcomes(setup, options, event, lap, state.soc, t_in, floor_s,
                                                     floor_laps)
        if options.charge:
            costs = costs + setup.charge_time_s
        e_new = state.row - deduct - shifts + (charge_shift if options.charge else 0)
        t_new = t_in + d_t
        soc_new = state.soc - d_soc
        for j in range(costs.size):
            ok = (0 <= e_new[j] < grid.energy_kwh.size
                  and grid.row_ok[min(e_new[j] + shift_next, grid.energy_kwh.size - 1)]
                  and t_new[j] <= setup.t_batt_high_c + 1e-9
                  and soc_new[j] >= setup.soc_floor - 1e-9 and math.isfinite(costs[j]))
            if not ok:
                continue
            value = costs[j] + value_at(v_next, t_next, grid, int(e_new[j]), float(t_new[j]), setup.t_margin_k)
            if math.isfinite(value) and (best is None or value < best.value):
                best = _Choice(value, options, j, float(costs[j]), int(e_new[j]), float(t_new[j]), float(soc_new[j]))
    return best


def _lap_plan(setup: RaceSetup, lap: int, choice: _Choice) -> LapPlan:
    """The planned lap of a choice (its crossing time set by the caller)."""
    options = choice.options
    if options.kind == "event":
        event = setup.events[lap]
        lap_plan = LapPlan(lap, event.kind, event.energy_kwh, choice.lap_time_s, choice.soc, choice.t_batt_c)
    else:
        decision = options.decisions[choice.decision]
        lap_plan = LapPlan(lap, decision.mode, decision.net_kwh, choice.lap_time_s, choice.soc, choice.t_batt_c,
                           energy_target_kwh=decision.target_steps * setup.energy_step_kwh,
                           attack_start=options.attack_start, fanboost=decision.fanboost)
    lap_plan.fast_charge = options.charge
    return lap_plan
