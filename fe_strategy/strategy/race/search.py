"""The search around the DP: margins, re-made SOC maps, the lap-time floor and the lap count.

From the inside out:

* ``dp_then_forward``: DP and forward pass for one lap count; where the forward pass's own chain leaves the
  limits the SOC map is taken along that chain and the DP solved again, then larger margins are tried;
* ``plan_lap_count``: the fastest valid N-lap plan, with a uniform lap-time floor on laps 1..m raised by
  bisection when the fastest plan would cross line m before T;
* ``plan_most_laps``: the most laps N, searched from the uniform-plan estimate downward (and one up);
* ``plan_with_soc_map``: ``plan_most_laps`` with the SOC map re-taken along the plan it made.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from fe_strategy.errors import UserError
from fe_strategy.strategy.race.dp import INF, solve_backward, value_at
from fe_strategy.strategy.race.forward import forward_pass
from fe_strategy.strategy.race.grid import (
    StateGrid,
    lap_decisions,
    make_grid,
    start_row,
    start_rule_state,
)
from fe_strategy.strategy.race.plan import LapPlan, NoPlanError, PlannedLaps
from fe_strategy.strategy.race.setup import RaceSetup, drawn_to, remap_soc, uniform_estimate
from fe_strategy.strategy.stint_plan import STRICT_MARGIN_S  # the race ends this long after T at least

__all__ = ["dp_then_forward", "plan_lap_count", "plan_most_laps", "plan_with_soc_map",
           "window"]

#: Margins (K below the temperature limit, SOC above the floor) the DP plans with, tried in turn until the plan's
#: own chain (the surrogate's SOC drop and temperature rise lap by lap) stays within the limits on every lap.
MARGINS = ((0.25, 0.005), (0.5, 0.01), (1.0, 0.02), (2.0, 0.04))
#: Re-solves of one lap count with the SOC map taken along the forward pass that left the limits.
REMAP_TRIES = 3
#: Passes of the SOC map along the plan's own chain (``plan_with_soc_map``).
MAP_PASSES = 2
#: Time allowed per event lap when ruling out a lap count that even the slowest laps finish before T, s.
EVENT_LAP_ALLOWANCE_S = 30.0
#: The lap-time floor is bisected between the uniform floor and this much above it, s, in FLOOR_BISECTIONS steps.
FLOOR_BRACKET_S = 30.0
FLOOR_BISECTIONS = 14


def window(setup: RaceSetup, laps: list[LapPlan], n_laps: int) -> tuple[bool, bool]:
    """(crossing m-1 at or before T, crossing m after T) of eq. 54b's window, m = N - extra_laps."""
    race = setup.spec.race
    if race.laps is not None:
        return True, True
    duration_s = race.duration_min * 60.0
    m = n_laps - race.extra_laps
    start = setup.start
    cross = {lap.lap: lap.crossing_s for lap in laps}
    before = cross.get(m - 1, start.time_s) if m - 1 >= start.lap else (start.time_s if m - 1 < 1 else -INF)
    after = cross.get(m, INF) if m >= start.lap else start.time_s
    return before <= duration_s + 1e-9, after >= duration_s + STRICT_MARGIN_S - 1e-9


def _with_margins(setup: RaceSetup, grid: StateGrid, t_margin_k: float,
                  soc_margin: float) -> tuple[RaceSetup, StateGrid]:
    """The set-up and grid with the DP's margins: the energy floor raised to the SOC floor + ``soc_margin`` on the
    SOC map, and the temperature top lowered by ``t_margin_k``."""
    if soc_margin > 0:
        e_floor = max(0.0, setup.energy_start_kwh - drawn_to(setup.soc_map, setup.soc_floor + soc_margin))
    else:
        e_floor = setup.energy_floor_kwh
    margined = replace(setup, t_margin_k=t_margin_k, soc_margin=soc_margin,
                       energy_floor_kwh=max(e_floor, setup.energy_floor_kwh))
    (s_lo, _), _ = setup.surrogate.state_domain("race")
    ok = (grid.energy_kwh >= margined.energy_floor_kwh - 1e-9) & \
        (np.interp(setup.energy_start_kwh - grid.energy_kwh, *setup.soc_map) >= s_lo - 1e-9)
    return margined, StateGrid(grid.energy_kwh, grid.t_batt_c, grid.soc, ok)


def dp_then_forward(setup: RaceSetup, grid: StateGrid, decisions, n_laps: int, floor_s: float,
                    floor_laps: int) -> PlannedLaps | None:
    """DP then forward pass.  The DP's SOC(e) is a map along an assumed lap sequence; where the forward pass's own
    chain leaves the limits, the map is taken along that chain (``remap_soc``) and the DP solved again; after
    REMAP_TRIES the larger margins of MARGINS are tried."""
    current, current_grid, current_decisions = setup, grid, decisions
    for attempt in range(REMAP_TRIES + 1):
        margins = MARGINS if attempt == REMAP_TRIES else MARGINS[:1]
        partial: list[LapPlan] = []
        for t_margin_k, soc_margin in margins:
            margined, margined_grid = _with_margins(current, current_grid, t_margin_k, soc_margin)
            backward = solve_backward(margined, margined_grid, current_decisions, n_laps, floor_s, floor_laps)
            v0, tmax0 = backward.start
            first = backward.index[start_rule_state(setup)]
            row = start_row(setup, grid)
            if not math.isfinite(value_at(v0[first], tmax0[first], margined_grid, row, setup.t_batt_start_c)):
                return None                     # no plan even on the DP's own model: margins cannot help
            partial = []
            laps = forward_pass(margined, margined_grid, current_decisions, backward, n_laps, floor_s, floor_laps,
                                partial)
            if laps is not None:
                return PlannedLaps(laps, margins=(t_margin_k, soc_margin), setup=current)
        if attempt < REMAP_TRIES:
            remapped = remap_soc(current, partial) if partial else None
            if remapped is None:
                break
            current = remapped
            current_grid = make_grid(current)
            current_decisions = lap_decisions(current, current_grid)
    return None


def _floor_bisection(setup: RaceSetup, grid: StateGrid, decisions, n_laps: int) -> PlannedLaps | None:
    """Too fast for N laps: the slowest uniform lap-time floor on laps start..m that still crosses line m after T,
    by bisection; None if there is none."""
    race = setup.spec.race
    duration_s = race.duration_min * 60.0
    m = n_laps - race.extra_laps
    done = m - setup.start.lap + 1
    lo = (duration_s + STRICT_MARGIN_S - setup.start.time_s) / done if done > 0 else 0.0
    # Above the slowest lap of the surrogate no lap is allowed at all: the floor is bisected below it.
    hi = min(lo + FLOOR_BRACKET_S, max(decision.lap_time_s for decision in decisions["race"]))
    if hi < lo:
        return None
    best = None
    for _ in range(FLOOR_BISECTIONS):
        mid = 0.5 * (lo + hi)
        candidate = dp_then_forward(setup, grid, decisions, n_laps, mid, m)
        if candidate is not None and all(window(setup, candidate, n_laps)):
            best, hi = candidate, mid
        else:
            lo = mid
    return best


def plan_lap_count(setup: RaceSetup, grid: StateGrid, decisions, n_laps: int) -> PlannedLaps | None:
    """The fastest valid N-lap plan (None if there is none)."""
    race = setup.spec.race
    duration_s = race.duration_min * 60.0
    m = n_laps - race.extra_laps
    slowest = max(decision.lap_time_s for batch in decisions.values() for decision in batch)
    slowest = max([slowest, *(event.lap_time_s for event in setup.events.values())])
    if race.laps is None and setup.start.time_s + (m - setup.start.lap + 1) * slowest \
            + EVENT_LAP_ALLOWANCE_S * len(setup.events) < duration_s:
        return None          # even the slowest laps cross line m before T: the race is longer than N laps
    laps = dp_then_forward(setup, grid, decisions, n_laps, 0.0, 0)
    if laps is None:
        return None
    early, late = window(setup, laps, n_laps)
    if not early:
        return None
    if late or race.laps is not None:
        return laps
    return _floor_bisection(setup, grid, decisions, n_laps)


def _estimate_laps(setup: RaceSetup) -> int:
    """The lap count of the uniform plan on the energy above the floor, less the deductions to come."""
    budget = setup.energy_start_kwh - setup.energy_floor_kwh - sum(
        v for k, v in setup.deductions.items() if k >= setup.start.lap)
    return uniform_estimate(setup.surrogate, setup.spec, setup.start, budget)[0]


def plan_most_laps(setup: RaceSetup) -> tuple[PlannedLaps, int]:
    """The plan with the most laps, then the least race time, on one SOC map: the lap count fixed, or searched
    from the uniform estimate downward (and upward while a plan with one more lap exists)."""
    grid = make_grid(setup)
    decisions = lap_decisions(setup, grid)
    n = _estimate_laps(setup)
    if setup.spec.race.laps is not None:
        laps = plan_lap_count(setup, grid, decisions, n)
        if laps is None:
            raise NoPlanError(f"no plan finishes {n} laps within the energy, SOC floor and battery temperature limits")
        return laps, n
    tried_up = False
    while n >= setup.start.lap:
        laps = plan_lap_count(setup, grid, decisions, n)
        if laps is not None:
            if not tried_up:
                more = plan_lap_count(setup, grid, decisions, n + 1)
                if more is not None:
                    n, laps, tried_up = n + 1, more, False
                    continue
            return laps, n
        tried_up = True
        n -= 1
    raise NoPlanError("no plan completes the race within the energy, SOC floor and battery temperature limits")


def plan_with_soc_map(setup: RaceSetup) -> tuple[RaceSetup, PlannedLaps, int]:
    """``plan_most_laps`` with the SOC map iterated along the plan (the SOC drop per kWh depends on the mode and
    energy of each lap, so the DP's SOC(e) is exact along the plan it last made); keeps the best plan found."""
    laps, n = plan_most_laps(setup)
    setup = laps.setup or setup
    for _ in range(MAP_PASSES):
        remapped = remap_soc(setup, laps)
        if remapped is None:
            break
        try:
            laps2, n2 = plan_most_laps(remapped)
        except UserError:
            break
        if n2 < n or (n2 == n and laps2[-1].crossing_s >= laps[-1].crossing_s - 1e-6):
            break
        converged = n2 == n and abs(laps2[-1].crossing_s - laps[-1].crossing_s) < 0.01
        setup, laps, n = laps2.setup or remapped, laps2, n2
        if converged:
            break
    return setup, laps, n
