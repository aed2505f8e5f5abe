"""A LapSolution from an NLP solution: every channel on the node grid, in SI units.

The variables become their channels by their table (``variables.to_channels``); the model's outputs at
the nodes (powers, heats, slips, forces) give the rest (``solution.DERIVED_CHANNELS``).
"""

from __future__ import annotations

from dataclasses import asdict

import numpy as np

from fe_strategy.ocp import variables
from fe_strategy.ocp.conditions import LapConditions
from fe_strategy.ocp.solution import LapSolution, SolveStats

# Model outputs stored as they are (per node, or N x 4 per wheel).
_OUTPUTS_PER_NODE = ("power_ress", "power_drive", "power_regen", "current", "q_irr", "q_rev", "q_cool",
                     "regen_rear", "regen_front", "friction_rear", "friction_front", "power_friction_brake",
                     "power_ress_max", "ocv", "resistance")
_OUTPUTS_PER_WHEEL = ("kappa", "alpha", "fx", "fy", "combined_slip")


def node_outputs(problem, tr, values: dict, cond: LapConditions) -> dict[str, np.ndarray]:
    """The model's outputs at every node from unscaled variable values there."""
    nf = tr.node_functions
    x = np.stack([values[n] for n in nf.state_names])
    z = np.stack([values[n] for n in nf.alg_names])
    res = nf.outputs.map(problem.grid.n_nodes)(x, z, cond.params(problem.car), problem.curvature_nodes[None, :])
    return {name: np.asarray(val) for name, val in zip(nf.outputs.name_out(), res, strict=True)}


def build_solution(problem, tr, xopt, duals, cond: LapConditions, stats: SolveStats,
                   sensitivity: dict[str, float] | None = None) -> LapSolution:
    values = tr.unpack(xopt)
    out = node_outputs(problem, tr, values, cond)
    nf = tr.node_functions
    car = cond.car(problem.car)
    mass_kg = car.body.mass_kg
    eta = car.driveline.powertrain_efficiency
    p_rear, p_front = out["power_motor_rear"].ravel(), out["power_motor_front"].ravel()
    xs, ys = problem.track.to_xy(problem.s_nodes, values["n"])
    sf = out["sf"].ravel()
    # On the node grid each node takes its collocation point's rate (node 0: the last point's).
    rate_index = np.concatenate([[tr.n_colloc_points - 1], np.arange(tr.n_colloc_points)])
    on_nodes = {**{n: values[n] for n in (*nf.state_names, *nf.alg_names)},
                **{n: values[n][rate_index] for n in variables.CONTROLS}}
    channels = {
        "s": problem.s_nodes.copy(), "t": problem.grid.cumulative_integral(sf[1:]),
        "x": np.asarray(xs), "y": np.asarray(ys),
        **variables.to_channels(on_nodes, cond, (*nf.state_names, *variables.CONTROLS, *nf.alg_names)),
        "wheel_speed": out["omega"].T.copy(),
        **{name: out[name].ravel() for name in _OUTPUTS_PER_NODE},
        **{name: out[name].T.copy() for name in _OUTPUTS_PER_WHEEL},
        "track_w_left": problem.w_left_nodes.copy(), "track_w_right": problem.w_right_nodes.copy(),
        "curvature": problem.curvature_nodes.copy(), "sf": sf,
        "power_motor_rear": p_rear, "power_motor_front": p_front,
        "power_drive_ress": (np.maximum(p_rear, 0) + np.maximum(p_front, 0)) / eta,
        "power_regen_ress": -(np.minimum(p_rear, 0) + np.minimum(p_front, 0)) * eta,
        "ax": out["fx_total"].ravel() / mass_kg, "ay": out["fy_total"].ravel() / mass_kg,
        # T_d (T_b + T_p) in N m^2: zero without pedal overlap (eq. 32-33).
        "pedal_overlap": -values["torque_drive"] * (values["torque_brake"] + values["torque_regen"]),
    }
    return LapSolution(stats=stats, channels=channels, conditions=asdict(cond),
                       quadrature_weights_m=problem.grid.quadrature_weights_m, primal=xopt, duals=duals,
                       sensitivity=dict(sensitivity or {}))
