"""The polish of the DP plan: every race and attack lap's energy optimised continuously on the surrogate chain.

With the DP's structure kept (lap count, modes, attack and event laps), SLSQP minimises the race time over the
energies subject to, on every lap, T <= the limit and SOC >= the floor, the energy budget and eq. 54b's window
(forward-difference Jacobians of ``chain_laps``).  This removes the DP's energy-grid error; the DP fixes the
structure.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from scipy.optimize import minimize

from fe_strategy.strategy.race.dp import EVENT_STEPS
from fe_strategy.strategy.race.plan import LapPlan, PlannedLaps
from fe_strategy.strategy.race.setup import RaceSetup
from fe_strategy.strategy.stint_plan import STRICT_MARGIN_S

__all__ = ["chain_laps", "polish"]

#: Step of the forward differences of the polish (kWh) and its iteration limit.
POLISH_STEP_KWH = 1e-5
POLISH_MAXITER = 200
#: SLSQP's stopping tolerance on the race time, s: far below the 0.1 s the refinement check allows and far
#: cheaper than tighter ones (docs/decisions.md, "How tight must the polish's SLSQP tolerance be?").
POLISH_FTOL_S = 1e-6
#: SLSQP's constraints lie this far inside the limits (K, SOC x SOC_SCALE, kWh, s), so that its tolerance leaves
#: the result within them.
POLISH_INSIDE = 1e-3
SOC_SCALE = 100.0


def chain_laps(setup: RaceSetup, laps: list[LapPlan], variable: list[int], energies: np.ndarray):
    """Lap times, temperatures, SOCs (B, N) and the energy drawn (B,) of ``laps`` with the energies of the laps
    ``variable`` set to the columns of ``energies`` (B, len(variable)); modes, attack starts, events and stops as
    in ``laps``.  The state is clipped to the surrogate's domain (the constraints keep the optimum inside it)."""
    sur = setup.surrogate
    (s_lo, s_hi), (tb_lo, tb_hi) = sur.state_domain("race")
    batch = energies.shape[0]
    soc, temp = np.full(batch, setup.soc_start), np.full(batch, setup.t_batt_start_c)
    times, temps, socs = [], [], []
    drawn = np.zeros(batch)
    column = {lap_index: k for k, lap_index in enumerate(variable)}
    for i, lap in enumerate(laps):
        if lap.fast_charge:
            temp = temp + setup.charge_rise_k
            drawn = drawn - setup.charge_kwh
        soc_c, t_c = np.clip(soc, s_lo, s_hi), np.clip(temp, tb_lo, tb_hi)
        if lap.mode in ("fcy", "safety_car"):
            event = setup.events[lap.lap]
            d_t, d_soc = setup.battery.constant(event.lap_time_s, event.power_w, event.speed_ms, soc_c, t_c,
                                                steps=EVENT_STEPS)
            t_lap, net = np.full(batch, event.lap_time_s), np.full(batch, event.energy_kwh)
        else:
            e = energies[:, column[i]] if i in column else np.full(batch, lap.energy_target_kwh)
            lo, hi = sur.energy_domain(lap.mode)
            e = np.clip(e, lo, hi)
            e_run = np.minimum(e + setup.fanboost_kwh, hi) if lap.fanboost else e
            d_t, d_soc = (np.atleast_1d(v) for v in sur.battery_step(lap.mode, e_run, soc_c, t_c))
            t_lap = np.atleast_1d(sur.lap_time_s(lap.mode, e_run)) + (setup.zone_loss_s if lap.attack_start else 0.0)
            net = np.atleast_1d(sur.energy_kwh(lap.mode, e))
        if lap.fast_charge:
            t_lap = t_lap + setup.charge_time_s
        drawn = drawn + net + setup.deductions.get(lap.lap, 0.0)
        soc, temp = soc - d_soc, temp + d_t
        times.append(t_lap)
        temps.append(temp)
        socs.append(soc)
    return np.stack(times, 1), np.stack(temps, 1), np.stack(socs, 1), drawn


class _PolishProblem:
    """The race time and the constraints of the polish with their forward-difference Jacobians, evaluated once
    per point; remembers the best feasible point seen (SLSQP may stop outside the limits)."""

    def __init__(self, setup: RaceSetup, laps: list[LapPlan], variable: list[int], n_laps: int, dp_time_s: float):
        race = setup.spec.race
        self.setup, self.laps, self.variable = setup, laps, variable
        self.fixed_laps = race.laps is not None
        self.duration_s = race.duration_min * 60.0
        m = n_laps - race.extra_laps
        self.i_m, self.i_m1 = m - setup.start.lap, m - 1 - setup.start.lap   # crossings m and m-1 in laps
        self.budget = setup.energy_start_kwh + (setup.charge_kwh if any(lap.fast_charge for lap in laps) else 0.0)
        self.cache: dict = {}
        self.best_time_s, self.best_x = dp_time_s - 1e-9, None

    def evaluate(self, x: np.ndarray):
        """(race time, its gradient, constraints g >= 0, their Jacobian) at energies ``x``."""
        key = x.tobytes()
        if key not in self.cache:
            setup = self.setup
            xs = np.vstack([x, x + POLISH_STEP_KWH * np.eye(x.size)])
            times, temps, socs, drawn = chain_laps(setup, self.laps, self.variable, xs)
            cross = setup.start.time_s + np.cumsum(times, axis=1)
            parts = [setup.t_batt_high_c - temps, (socs - setup.soc_floor) * SOC_SCALE,
                     (self.budget - drawn)[:, None]]
            if not self.fixed_laps:
                if 0 <= self.i_m < len(self.laps):
                    parts.append((cross[:, self.i_m] - self.duration_s - STRICT_MARGIN_S)[:, None])
                if 0 <= self.i_m1 < len(self.laps):
                    parts.append((self.duration_s - cross[:, self.i_m1])[:, None])
            g = np.concatenate(parts, axis=1)           # row 0 at x, row 1 + k at x + step in energy k
            race_time = cross[:, -1]
            # SLSQP works POLISH_INSIDE inside the limits; a point counts as feasible when it is within them.
            if np.all(g[0] >= 0.0) and race_time[0] < self.best_time_s:
                self.best_time_s, self.best_x = race_time[0], x.copy()
            g = g - POLISH_INSIDE
            self.cache.clear()
            self.cache[key] = (race_time[0], (race_time[1:] - race_time[0]) / POLISH_STEP_KWH, g[0],
                               ((g[1:] - g[0]) / POLISH_STEP_KWH).T)
        return self.cache[key]


def _polished_laps(setup: RaceSetup, laps: list[LapPlan], variable: list[int], x: np.ndarray) -> list[LapPlan]:
    """``laps`` with the energies ``x`` on the laps ``variable`` and the chain's times and states."""
    times, temps, socs, _ = chain_laps(setup, laps, variable, x[None])
    out, clock = [], setup.start.time_s
    for k, lap in enumerate(laps):
        new = replace(lap)
        if k in variable:
            e = float(x[variable.index(k)])
            new.energy_target_kwh = e
            new.energy_kwh = float(setup.surrogate.energy_kwh(lap.mode, e))
        new.lap_time_s = float(times[0, k])
        clock += new.lap_time_s
        new.crossing_s, new.t_batt_end_c, new.soc_end = clock, float(temps[0, k]), float(socs[0, k])
        out.append(new)
    return out


def polish(setup: RaceSetup, laps: PlannedLaps, n_laps: int) -> tuple[PlannedLaps, dict]:
    """The polished plan (module docstring); ``laps`` unchanged if the polish finds no better feasible point.
    Returns the laps and a summary (the DP's race time, SLSQP's iterations and message, the gain)."""
    variable = [i for i, lap in enumerate(laps) if lap.mode in ("race", "attack")]
    info = {"polished": False, "dp_race_time_s": laps[-1].crossing_s if laps else setup.start.time_s}
    if not variable:
        return laps, info
    x0 = np.array([laps[i].energy_target_kwh for i in variable])
    bounds = [setup.surrogate.energy_domain(laps[i].mode) for i in variable]
    problem = _PolishProblem(setup, laps, variable, n_laps, info["dp_race_time_s"])
    res = minimize(lambda x: problem.evaluate(x)[0], x0, jac=lambda x: problem.evaluate(x)[1], method="SLSQP",
                   bounds=bounds, constraints=[{"type": "ineq", "fun": lambda x: problem.evaluate(x)[2],
                                                "jac": lambda x: problem.evaluate(x)[3]}],
                   options={"maxiter": POLISH_MAXITER, "ftol": POLISH_FTOL_S})
    problem.evaluate(np.clip(res.x, [low for low, _ in bounds], [high for _, high in bounds]))
    info.update({"iterations": int(res.nit), "message": str(res.message)})
    if problem.best_x is None:
        return laps, info
    out = _polished_laps(setup, laps, variable, problem.best_x)
    clock = out[-1].crossing_s if out else setup.start.time_s
    info.update({"polished": True, "race_time_s": clock, "gain_s": info["dp_race_time_s"] - clock})
    return PlannedLaps(out, laps.margins, laps.setup), info
