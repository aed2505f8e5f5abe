"""The backward recursion of the race DP for one lap count.

Bellman recursion V_j(e, T, a) = min over decisions [t_lap + V_{j+1}(e - E_net, T + dT(E, soc(e), T), a')],
V_{N+1} = 0 (inf with attack activations left when they are mandatory), inf beyond the limits; e the energy
remaining (grid rows), T the battery temperature (grid columns), a the rule state.

The feasible temperatures of a row e are T <= Tmax_j(e), carried as a continuous number: Tmax_j(e) is the
largest T0 with T0 + dT(T0) <= Tmax_{j+1}(e') for some decision (linear interpolation of T + dT between grid
points), Tmax_{N+1} = the limit.  V is interpolated linearly in T between finite grid values and taken from
the finite neighbour next to the boundary, so the feasible set does not shrink by a grid cell per lap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fe_strategy.strategy.race.grid import (
    LapOptions,
    RuleState,
    StateGrid,
    deducted_steps,
    energy_band,
    lap_options,
    rows_outside_limits,
    rule_states,
)
from fe_strategy.strategy.race.setup import EventLap, RaceSetup

__all__ = ["BackwardValues", "event_rise_k", "solve_backward", "value_at"]

INF = math.inf
#: Event-lap temperature rises over the grid, by (set-up id, event, grid shape); cleared when it grows past
#: EVENT_CACHE_SIZE entries.
_EVENT_CACHE: dict = {}
EVENT_CACHE_SIZE = 64
#: Integration steps of the battery over one event lap in the DP and the polish.
EVENT_STEPS = 20


@dataclass
class BackwardValues:
    """The recursion's result: the rule states and their index, (V, Tmax) per rule state before the first lap,
    and ``ahead[lap]``: (V_{lap+1} as float32, Tmax_{lap+1}) per rule state, which the forward pass looks ahead
    on."""

    states: list[RuleState]
    index: dict[RuleState, int]
    start: tuple[list[np.ndarray], list[np.ndarray]]
    ahead: dict[int, tuple[list[np.ndarray], list[np.ndarray]]]


def solve_backward(setup: RaceSetup, grid: StateGrid, decisions, n_laps: int, floor_s: float,
                   floor_laps: int) -> BackwardValues:
    """Backward DP over laps setup.start.lap .. n_laps; laps up to ``floor_laps`` may not be faster than
    ``floor_s`` (the lap-time floor of the race-length window)."""
    states = rule_states(setup)
    index = {state: i for i, state in enumerate(states)}
    v_next, tmax_next = _terminal_values(setup, grid, states, n_laps)
    ahead = {}
    for lap in range(n_laps, setup.start.lap - 1, -1):
        ahead[lap] = ([v.astype(np.float32) for v in v_next], tmax_next)
        v_next, tmax_next = _values_before_lap(setup, grid, decisions, states, index, v_next, tmax_next, lap,
                                               n_laps, floor_s, floor_laps)
    return BackwardValues(states, index, (v_next, tmax_next), ahead)


def _terminal_values(setup: RaceSetup, grid: StateGrid, states: list[RuleState], n_laps: int):
    """V_{N+1} and Tmax_{N+1} per rule state: 0 and the temperature top (less the DP's margin) where the race may
    end; inf (-inf) with mandatory activations left or outside the limits."""
    shape = (grid.energy_kwh.size, grid.t_batt_c.size)
    attack = setup.spec.attack
    mandatory = attack is not None and attack.mandatory and setup.laps_per_attack > 0
    v_end = [np.zeros(shape) if (state.attacks_left == 0 or not mandatory) else np.full(shape, INF)
             for state in states]
    outside = rows_outside_limits(setup, grid, n_laps + 1)
    for v in v_end:
        v[outside] = INF
    t_top = setup.t_batt_high_c - setup.t_margin_k
    return v_end, [np.where(np.isfinite(v[:, 0]), t_top, -INF) for v in v_end]


def _values_before_lap(setup: RaceSetup, grid: StateGrid, decisions, states, index, v_next, tmax_next, lap: int,
                       n_laps: int, floor_s: float, floor_laps: int):
    """One step of the recursion: (V_lap, Tmax_lap) per rule state from (V_{lap+1}, Tmax_{lap+1})."""
    event = setup.events.get(lap)
    deduct = int(round(setup.deductions.get(lap, 0.0) / setup.energy_step_kwh))
    i_lo, i_hi = energy_band(setup, grid, decisions, lap, n_laps)
    rows = np.arange(i_lo, i_hi + 1)
    # A deduction lowers e but draws nothing from the pack: the SOC of row e before this lap is that of
    # e + the deductions so far (rows of the SOC-dependent temperature rise shifted accordingly).
    soc_rows = np.clip(rows + deducted_steps(setup, lap), 0, grid.energy_kwh.size - 1)
    bad_rows = rows_outside_limits(setup, grid, lap)
    shape = (grid.energy_kwh.size, grid.t_batt_c.size)
    v_lap, tmax_lap = [], []
    for state in states:
        best = np.full(shape, INF)
        tmax = np.full(grid.energy_kwh.size, -INF)
        for options in lap_options(setup, state, decisions, event):
            after = index[options.next_state]
            values, t_star = _option_values(setup, grid, options, event, lap, floor_s, floor_laps, deduct, rows,
                                            soc_rows, v_next[after], tmax_next[after])
            tmax[rows] = np.maximum(tmax[rows], t_star.max(axis=0))
            k = np.argmin(values, axis=0)
            v_min = np.take_along_axis(values, k[None], axis=0)[0]
            sub = best[rows]
            best[rows] = np.where(v_min < sub, v_min, sub)
        best[bad_rows] = INF
        tmax[bad_rows] = -INF
        best[grid.t_batt_c[None, :] > tmax[:, None] + 1e-9] = INF
        tmax[~np.isfinite(best).any(axis=1)] = -INF
        v_lap.append(best)
        tmax_lap.append(tmax)
    return v_lap, tmax_lap


def _option_values(setup: RaceSetup, grid: StateGrid, options: LapOptions, event: EventLap | None, lap: int,
                   floor_s: float, floor_laps: int, deduct: int, rows, soc_rows, v_ahead, tmax_ahead):
    """For each decision of ``options`` (K) and each row (R) and column: lap time + V_{lap+1} at the state
    reached (K, R, n_t), inf where T exceeds Tmax_{lap+1}; and the feasibility boundary T* (K, R)."""
    step = setup.energy_step_kwh
    n_e = grid.energy_kwh.size
    if options.kind == "event":
        shifts = np.array([int(math.ceil(event.energy_kwh / step - 1e-6))])
        d_t = event_rise_k(setup, grid, event)[soc_rows][None]
        costs = np.array([event.lap_time_s])
    else:
        shifts = np.array([decision.net_steps for decision in options.decisions])
        d_t = np.stack([decision.delta_t_k[soc_rows] for decision in options.decisions])
        costs = np.array([decision.lap_time_s for decision in options.decisions]) \
            + (setup.zone_loss_s if options.attack_start else 0)
        if lap <= floor_laps:
            costs = np.where(costs < floor_s, INF, costs)
    if options.charge:
        d_t = d_t + setup.charge_rise_k
        costs = costs + setup.charge_time_s
    total = shifts + deduct - (int(round(setup.charge_kwh / step)) if options.charge else 0)
    source = rows[None, :] - total[:, None]
    valid = source >= 0
    source = np.clip(source, 0, n_e - 1)
    tmax_reached = np.where(valid & np.isfinite(costs)[:, None], tmax_ahead[source], -INF)       # (K, R)
    t_new = grid.t_batt_c[None, None, :] + d_t
    values = _interpolate_in_temperature(v_ahead[source], t_new, grid)
    values = np.where(t_new <= tmax_reached[:, :, None] + 1e-9, values + costs[:, None, None], INF)
    t_top = setup.t_batt_high_c - setup.t_margin_k
    return values, _feasible_boundary(t_new, tmax_reached, grid, t_top)


def _interpolate_in_temperature(v_rows: np.ndarray, t_new: np.ndarray, grid: StateGrid) -> np.ndarray:
    """V at temperatures ``t_new`` (K, R, n_t) of rows ``v_rows`` (K, R, n_t): linear between finite grid values,
    the finite neighbour where only one is finite."""
    t = grid.t_batt_c
    x = (np.maximum(t_new, t[0]) - t[0]) / (t[1] - t[0])
    j0 = np.clip(np.floor(x).astype(np.int64), 0, t.size - 2)
    w = np.clip(x - j0, 0.0, 1.0)
    va = np.take_along_axis(v_rows, j0, axis=2)
    vb = np.take_along_axis(v_rows, j0 + 1, axis=2)
    fa, fb = np.isfinite(va), np.isfinite(vb)
    with np.errstate(invalid="ignore"):
        return np.where(fa & fb, (1 - w) * va + w * vb, np.where(fa, va, vb))


def _feasible_boundary(t_new: np.ndarray, tmax_reached: np.ndarray, grid: StateGrid, t_top: float) -> np.ndarray:
    """The largest T0 with T0 + dT(T0) <= Tmax_{j+1}(e') per decision and row (K, R), by linear interpolation of
    T0 + dT between the columns; -inf where no column is feasible."""
    t = grid.t_batt_c
    n_t, step_t = t.size, t[1] - t[0]
    excess = t_new - tmax_reached[:, :, None]
    over = excess > 1e-9
    first = np.where(over.any(axis=2), np.argmax(over, axis=2), n_t)          # (K, R)
    below = np.clip(first - 1, 0, n_t - 2)
    ha = np.take_along_axis(excess, below[:, :, None], axis=2)[:, :, 0]
    hb = np.take_along_axis(excess, (below + 1)[:, :, None], axis=2)[:, :, 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.clip(np.where(hb > ha, -ha / (hb - ha), 0.0), 0.0, 1.0)
    t_star = np.where(first >= n_t, t[-1], np.where(first == 0, -INF, t[below] + frac * step_t))
    t_star = np.minimum(t_star, t_top)
    return np.where(np.isfinite(tmax_reached), t_star, -INF)


def event_rise_k(setup: RaceSetup, grid: StateGrid, event: EventLap) -> np.ndarray:
    """The battery temperature rise over an event lap from every (SOC of a row, column), cached."""
    key = (id(setup), event, grid.energy_kwh.size, grid.t_batt_c.size)
    if key not in _EVENT_CACHE:
        soc_mesh, t_mesh = np.meshgrid(grid.soc, grid.t_batt_c, indexing="ij")
        if len(_EVENT_CACHE) > EVENT_CACHE_SIZE:
            _EVENT_CACHE.clear()
        _EVENT_CACHE[key] = setup.battery.constant(event.lap_time_s, event.power_w, event.speed_ms, soc_mesh, t_mesh,
                                                   steps=EVENT_STEPS)[0]
    return _EVENT_CACHE[key]


def value_at(v: np.ndarray, tmax: np.ndarray, grid: StateGrid, row: int, temp: float, slack: float = 0.0) -> float:
    """V(e_row, T) as in the DP: linear between finite grid values, the finite neighbour at the boundary, inf above
    Tmax(e_row) + ``slack`` (the DP's margin below the limit; V is taken at Tmax there)."""
    if not temp <= tmax[row] + slack + 1e-9:
        return INF
    temp = min(temp, tmax[row])
    t = grid.t_batt_c
    x = (max(temp, t[0]) - t[0]) / (t[1] - t[0])
    j0 = min(max(int(math.floor(x)), 0), t.size - 2)
    w = min(max(x - j0, 0.0), 1.0)
    a, b = float(v[row, j0]), float(v[row, j0 + 1])
    if math.isfinite(a) and math.isfinite(b):
        return (1 - w) * a + w * b
    return a if math.isfinite(a) else b
