"""Lap-time sensitivities of a solved lap, from the NLP's multipliers at no extra solve.

By the envelope theorem the derivative of the optimal cost with respect to a parameter p is the partial
derivative of the Lagrangian at the optimum: for an NLP parameter, d(f + lam_g' g)/dp; for a bound b,
-lam (the bound's multiplier, in CasADi's sign convention: positive at an active upper bound, negative at
an active lower one).  The cost is the lap time / ``TIME_SCALE_S`` plus a small regulariser that does not
depend on these parameters, so each derivative times ``TIME_SCALE_S`` is d(lap time)/dp.  It holds while
the active set stays the same and the solver stays in the same local optimum (docs/correlation.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fe_strategy.ocp import variables
from fe_strategy.ocp.conditions import PARAMETERS, LapConditions
from fe_strategy.ocp.dynamics import POWER_SCALE_W
from fe_strategy.ocp.transcription import TIME_SCALE_S


@dataclass(frozen=True)
class Sensitivity:
    """One parameter's lap-time sensitivity: its unit and a typical change (for sorting by effect)."""

    name: str
    unit: str             # of the parameter
    typical_change: float
    typical_text: str     # the typical change in words

    @property
    def sensitivity_unit(self) -> str:
        return "s" if self.unit == "-" else f"s/{self.unit}"


SENSITIVITIES: tuple[Sensitivity, ...] = (
    Sensitivity("mass_kg", "kg", 10.0, "10 kg"),
    Sensitivity("mu_scale", "-", 0.01, "1 % of friction"),
    Sensitivity("lift_area_m2", "m^2", 0.1, "0.1 m^2 of C_l A"),
    Sensitivity("drag_area_m2", "m^2", 0.1, "0.1 m^2 of C_d A"),
    Sensitivity("width_offset_m", "m", 0.5, "0.5 m of width"),
    Sensitivity("rolling_resistance", "-", 0.001, "0.001 of C_rr"),
    Sensitivity("driveline_efficiency", "-", 0.01, "1 % of efficiency"),
    Sensitivity("power_limit_kw", "kW", 10.0, "10 kW"),
    Sensitivity("energy_cap_kwh", "kWh", 0.1, "0.1 kWh"),
    Sensitivity("delta_t_cap_k", "K", 0.1, "0.1 K"),
    Sensitivity("resistance_scale", "-", 0.1, "10 % of R"),
    Sensitivity("cooling_scale", "-", 0.1, "0.1 of the cooling scale"),
    Sensitivity("regen_share", "-", 0.1, "0.1 of the regen share k_r"),
    Sensitivity("brake_bias_front", "-", 0.02, "2 % of front brake bias"),
    Sensitivity("entropic_scale", "-", 0.1, "10 % of dU/dT"),
    Sensitivity("low_soc_resistance_factor", "-", 0.1, "10 % of R at low SOC"),
    Sensitivity("paddle_torque_share", "-", 0.1, "0.1 of the paddle's torque share"),
)
BY_NAME: dict[str, Sensitivity] = {s.name: s for s in SENSITIVITIES}
SENSITIVITY_UNITS: dict[str, str] = {s.name: s.sensitivity_unit for s in SENSITIVITIES}


def lap_time_sensitivities(tr, cond: LapConditions, xopt: np.ndarray, lam_x: np.ndarray,
                           lam_g: np.ndarray) -> dict[str, float]:
    """d(lap time)/d(parameter), s per unit, of every name in ``SENSITIVITIES`` at a full-model solution."""
    dl_dp = tr.lagrangian_gradient_p(cond, xopt, lam_g)
    out = {name: TIME_SCALE_S * float(dl_dp[PARAMETERS.index(name)])
           for name in SENSITIVITY_UNITS if name in PARAMETERS}
    lam_state = _state_multipliers(tr, lam_x)
    nf = tr.node_functions
    for name in ("energy_cap_kwh", "delta_t_cap_k"):
        var = next(v for v in variables.VARIABLES if v.cap == name)
        scale = nf.x_scale[tr.state_row[var.name]]
        bound_moves = var.cap_factor / scale if getattr(cond, name) is not None else 0.0
        out[name] = -TIME_SCALE_S * float(lam_state[tr.state_row[var.name], -1]) * bound_moves
    out["width_offset_m"] = _width_sensitivity(tr, cond, lam_state)
    out["power_limit_kw"] = _power_limit_sensitivity(tr, cond, lam_g)
    out["paddle_torque_share"] = _paddle_sensitivity(tr, lam_state)
    return {name: out[name] for name in SENSITIVITY_UNITS}


def _state_multipliers(tr, lam_x: np.ndarray) -> np.ndarray:
    n = tr.n_states * tr.n_nodes
    return np.asarray(lam_x[:n]).reshape((tr.n_states, tr.n_nodes), order="F")


def _width_sensitivity(tr, cond: LapConditions, lam_state: np.ndarray) -> float:
    """The offset moves the upper bound of n up and its lower bound down wherever the track edge (not a
    phase's window) sets them: d(lap time)/d(offset) = -sum over those bounds of |lam| / n_scale."""
    pb = tr.problem
    ctx = pb.bound_context(cond)
    half_car = 0.5 * pb.car.body.car_width_m
    at_edge_hi = np.isclose(ctx.n_max_m, pb.w_left_nodes + cond.width_offset_m - half_car)
    at_edge_lo = np.isclose(ctx.n_min_m, -(pb.w_right_nodes + cond.width_offset_m) + half_car)
    lam_n = lam_state[tr.state_row["n"]]
    moved = np.where(lam_n > 0, at_edge_hi, at_edge_lo)   # which bound a multiplier belongs to, by its sign
    scale = tr.node_functions.x_scale[tr.state_row["n"]]
    return -TIME_SCALE_S * float(np.sum(np.abs(lam_n) * moved)) / scale


def _paddle_sensitivity(tr, lam_state: np.ndarray) -> float:
    """The paddle's share sets the lower bound of the paddle torque at every node, -share x the motor's limit:
    d(lap time)/d(share) = sum of that bound's multipliers (negative where it is active) x limit / scale."""
    lam = lam_state[tr.state_row["torque_regen"]]
    limit_nm = variables.motor_torque_scale_nm(tr.problem.car)
    scale = tr.node_functions.x_scale[tr.state_row["torque_regen"]]
    return TIME_SCALE_S * float(np.sum(np.minimum(lam, 0.0))) * limit_nm / scale


def _power_limit_sensitivity(tr, cond: LapConditions, lam_g: np.ndarray) -> float:
    """The case's power limit is the upper bound of the RESS-power path constraint at the points outside
    phases with their own limit: d(lap time)/d(limit) = -sum of their multipliers, per kW."""
    pb = tr.problem
    row = tr.node_functions.path_names.index("power_ress")
    path = np.asarray(lam_g[tr.n_colloc:tr.n_colloc + tr.n_path * tr.n_colloc_points])
    lam_power = path.reshape((tr.n_path, tr.n_colloc_points), order="F")[row]
    own = np.isclose(pb.power_limit_at_points_kw(cond), cond.power_limit_kw)
    return -TIME_SCALE_S * float(np.sum(lam_power[own])) * 1e3 / POWER_SCALE_W
