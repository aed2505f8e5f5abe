"""Independent accuracy check of a collocated lap: re-integrate the model between nodes with scipy.

On each chosen mesh interval the car's dynamics (in s, eq. 4-10, 28-31, 43) are integrated with an
implicit, stiffly stable method (scipy's Radau, restarted at the interval's first node from the
collocated state), with the driver inputs taken from the solution's collocation polynomial on that
interval and the normal loads solved from eq. 37-40 at every evaluation (a Newton root finder, not the
solution's values).  The integrated states at the interval's end are compared with the collocated
ones, in the scaled units of ``variables`` (u in 50 m/s, a wheel speed in 50 m/s / R, dT in 1 K ...).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
from scipy.integrate import solve_ivp

from fe_strategy.ocp import variables
from fe_strategy.ocp.collocation import radau_scheme
from fe_strategy.ocp.conditions import LapConditions

N_LOAD_RESIDUALS = 4     # the first path outputs of the node function are eq. 37-40


def _lagrange(tau_nodes: np.ndarray, values: np.ndarray, tau: float) -> np.ndarray:
    """Value at tau of the polynomial through (tau_nodes, values[:, j])."""
    out = np.zeros(values.shape[0])
    for r, tr in enumerate(tau_nodes):
        basis = 1.0
        for m, tm in enumerate(tau_nodes):
            if m != r:
                basis *= (tau - tm) / (tr - tm)
        out += basis * values[:, r]
    return out


def integrate_intervals(problem, solution, intervals: list[int], rtol: float = 1e-8) -> list[dict]:
    """Re-integrate ``solution`` (of ``problem``'s full 7-DOF NLP) over the given mesh intervals.

    Returns one dict per interval: ``interval``, ``s_start_m``, ``s_end_m``, ``max_error_scaled`` (the
    largest end-state difference in scaled units), ``worst_state`` and ``errors`` (state -> scaled error).
    """
    if solution.primal is None:
        raise ValueError("the solution carries no NLP vector (solve it in this process to verify it)")
    tr = problem.transcription("full")
    nf = tr.node_functions
    values = tr.unpack(solution.primal)
    names = nf.state_names
    inputs = list(variables.INPUT_STATES)
    dyn = [n for n in names if n not in inputs]
    idx_dyn = [names.index(n) for n in dyn]
    x_scale, z_scale = nf.x_scale, nf.z_scale
    p = solution_params(problem, solution)
    grid = problem.grid
    d = grid.degree
    tau = radau_scheme(d).tau

    xs_sym = ca.MX.sym("xs", len(names))
    zs_sym = ca.MX.sym("zs", len(nf.alg_names))
    curv_sym = ca.MX.sym("c")
    ws_zero = ca.DM.zeros(len(variables.CONTROLS))
    dx, g, _, _ = nf.rhs(xs_sym, ws_zero, zs_sym, p, curv_sym)
    loads = ca.Function("loads", [zs_sym, ca.vertcat(xs_sym, curv_sym)], [g[:N_LOAD_RESIDUALS]])
    solve_loads = ca.rootfinder("solve_loads", "newton", loads, {"error_on_fail": True})
    f_dx = ca.Function("dx", [xs_sym, zs_sym, curv_sym], [dx])

    out = []
    for k in intervals:
        if not 0 <= k < grid.n_intervals:
            raise ValueError(f"interval {k} outside 0..{grid.n_intervals - 1}")
        s0, s1 = grid.interval_edges_m[k], grid.interval_edges_m[k + 1]
        nodes = np.arange(k * d, k * d + d + 1)
        in_idx = [names.index(n) for n in inputs]
        u_nodes = np.stack([values[n][nodes] for n in inputs]) / x_scale[in_idx, None]
        z0 = np.stack([values[n][nodes[-1]] for n in nf.alg_names]) / z_scale
        y0 = np.array([values[n][nodes[0]] for n in dyn]) / x_scale[idx_dyn]
        rhs = _interval_rhs(problem.track, f_dx, solve_loads, (s0, s1), tau, u_nodes, z0, len(names), idx_dyn,
                            in_idx)
        res = solve_ivp(rhs, (s0, s1), y0, method="Radau", rtol=rtol, atol=rtol)
        y_end = res.y[:, -1]
        y_col = np.array([values[n][nodes[-1]] for n in dyn]) / x_scale[idx_dyn]
        err = np.abs(y_end - y_col)
        worst = int(np.argmax(err))
        out.append({"interval": int(k), "s_start_m": float(s0), "s_end_m": float(s1),
                    "max_error_scaled": float(err[worst]), "worst_state": dyn[worst],
                    "errors": {n: float(e) for n, e in zip(dyn, err, strict=True)}, "success": bool(res.success)})
    return out


def _interval_rhs(track, f_dx, solve_loads, span, tau, u_nodes, z0, n_states, idx_dyn, in_idx):
    """d(dynamic states)/ds on one interval, inputs from the collocation polynomial, loads solved."""
    s0, s1 = span
    z_last = {"z": z0}

    def rhs(s, y_dyn):
        xs = np.zeros(n_states)
        xs[idx_dyn] = y_dyn
        xs[in_idx] = _lagrange(tau, u_nodes, (s - s0) / (s1 - s0))
        c = float(track.curvature(np.array([s]))[0])
        z = np.asarray(solve_loads(z_last["z"], np.concatenate([xs, [c]]))).ravel()
        z_last["z"] = z
        return np.asarray(f_dx(xs, z, c)).ravel()[idx_dyn]

    return rhs


def solution_params(problem, solution) -> np.ndarray:
    """The NLP parameter vector the solution was solved with."""
    return LapConditions(**solution.conditions).params(problem.car)
