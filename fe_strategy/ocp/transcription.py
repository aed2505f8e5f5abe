"""One NLP of the lap: LGR collocation of a model variant on the problem's node grid (paper sec. 3).

Variables (scaled, in the order of ``fe_strategy.ocp.variables``): states X (nx x N nodes), input rates
W (nw x K d collocation points), algebraic Z (nz x K d).  Parameters: the conditions' NLP parameters
(``conditions.PARAMETERS``), the pedal-overlap penalty weight, and the circuit (curvature and interval
length at each collocation point).  The NLP is built once and re-solved with new parameter values and
bounds; its compiled code depends on the car, the mesh size and the degree, not on the circuit.
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np

from fe_strategy.model.tyre import peak_normalised_slip
from fe_strategy.ocp import codegen, variables
from fe_strategy.ocp.collocation import radau_scheme
from fe_strategy.ocp.conditions import PARAMETERS, LapConditions
from fe_strategy.ocp.dynamics import POWER_SCALE_W, NodeFunctions, build_node_functions
from fe_strategy.ocp.ipopt import STOP, USER_STOP, SolverOptions, base_options
from fe_strategy.ocp.solution import SolveStage

# Regulariser weight epsilon of eq. 53 on the scaled input rates, per metre of lap
# (decisions.md, "Regulariser weight").
REGULARISATION = 1.0e-4
# Exact-penalty weight of the pedal overlap T_d (T_b + T_p) (scaled, per metre of lap, in units of the
# scaled cost); a solution that still overlaps is repeated with ten times the weight.
OVERLAP_PENALTY = 10.0
OVERLAP_TOL = 1.0e-4          # (1 % of T_max)^2 in scaled units: a solution above it is not accepted
TIME_SCALE_S = 100.0          # the cost is the lap time in units of 100 s


class Transcription:
    """The NLP of one model variant ("full" or "quasi_static") of a LapProblem."""

    def __init__(self, problem, variant: str, options: SolverOptions):
        self.problem = problem
        self.variant = variant
        self.options = options
        self.node_functions: NodeFunctions = build_node_functions(problem.car, variant)
        nf = self.node_functions
        grid = problem.grid
        self.n_nodes, self.n_colloc_points, self.n_intervals = grid.n_nodes, grid.n_collocation, grid.n_intervals
        self.n_states, self.n_controls, self.n_algebraic = len(nf.state_names), len(variables.CONTROLS), \
            len(nf.alg_names)
        self.n_path = len(nf.path_names)
        self.state_row = {n: i for i, n in enumerate(nf.state_names)}

        t0 = time.perf_counter()
        N, Kd = self.n_nodes, self.n_colloc_points
        Xs = ca.MX.sym("X", self.n_states, N)
        Ws = ca.MX.sym("W", self.n_controls, Kd)   # one rate per collocation point (decisions.md)
        Zs = ca.MX.sym("Z", self.n_algebraic, Kd)
        P = ca.MX.sym("P", len(PARAMETERS))
        # The overlap penalty weight is a parameter too, so a solve can be repeated with a larger one.
        rho = ca.MX.sym("overlap_penalty")
        # The circuit is a parameter as well (curvature and interval length at each collocation point):
        # one compiled NLP per (car, mesh size, degree) serves every circuit (decisions.md, "Track as NLP
        # parameters").
        curv = ca.MX.sym("curvature", 1, Kd)
        h = ca.MX.sym("interval_m", 1, Kd)
        p_all = ca.vertcat(P, rho, curv.T, h.T)
        mapped = nf.rhs.map(Kd, "serial")
        F, G, SF, OV = mapped(Xs[:, 1:], Ws, Zs, ca.repmat(P, 1, Kd), curv)
        colloc = ca.mtimes(Xs, problem.diff_matrix) - F * ca.repmat(h, self.n_states, 1)
        periodic_rows = [self.state_row[n] for n in variables.PERIODIC if n in self.state_row]
        periodic = Xs[periodic_rows, N - 1] - Xs[periodic_rows, 0]
        # Cost (eq. 53): lap time = integral of S_f ds by Radau quadrature, plus epsilon u_dot' W u_dot
        # with the rates scaled to order one (W = identity in scaled units), per metre of lap.
        quad_m = h * ca.DM(np.tile(radau_scheme(grid.degree).weights, self.n_intervals)).T
        length_m = ca.sum2(quad_m)
        lap_time = ca.sum2(quad_m * SF)
        reg = ca.sum2(quad_m * ca.sum1(Ws * Ws)) / length_m
        overlap = ca.sum2(quad_m * OV) / length_m
        cost = lap_time / TIME_SCALE_S + REGULARISATION * reg + rho * overlap
        # Last row: the lap time itself, bounded only when a lap-time requirement is given.
        g = ca.vertcat(ca.vec(colloc), ca.vec(G), periodic, lap_time / TIME_SCALE_S)
        x = ca.vertcat(ca.vec(Xs), ca.vec(Ws), ca.vec(Zs))
        self._symbols = (x, p_all, cost, g)
        self._dl_dp: ca.Function | None = None
        self.n_x, self.n_g = x.numel(), g.numel()
        self.n_colloc, self.n_periodic = colloc.numel(), periodic.numel()
        opts = {**base_options(options), **options.extra}
        nlp = {"x": x, "p": p_all, "f": cost, "g": g}
        self._solver: ca.Function | None = None
        self._library: codegen.PendingLibrary | None = None
        if options.codegen and codegen.enabled():
            # The prototype has the same options, so it generates every function IPOPT will ask for.
            proto = ca.nlpsol(f"lap_{variant}", "ipopt", nlp, opts)
            self._library = codegen.start_library(proto, f"fe_lap_{variant}")
            self._opts = opts
        else:
            self._solver = ca.nlpsol(f"lap_{variant}", "ipopt", nlp, {"expand": True, **opts})
        self._construct_s = time.perf_counter() - t0

    @property
    def solver(self) -> ca.Function:
        """IPOPT on this NLP; with compiled functions, made (waiting for gcc if it still runs) on first use."""
        if self._solver is None:
            lib = self._library.path()
            self._solver = ca.nlpsol(f"lap_{self.variant}", "ipopt", str(lib), self._opts)
        return self._solver

    @property
    def build_s(self) -> float:
        """Seconds to build this NLP: its construction, and the wait for its compile once it was needed."""
        return self._construct_s + (self._library.wait_s if self._library is not None else 0.0)

    def parameters(self, cond: LapConditions, overlap_penalty: float | None = None) -> np.ndarray:
        """The NLP's parameter vector: the conditions', the overlap weight, the circuit at the points."""
        rho = OVERLAP_PENALTY if overlap_penalty is None else overlap_penalty
        pb = self.problem
        return np.concatenate([cond.params(pb.car), [rho], pb.curvature_nodes[1:], pb.grid.collocation_widths_m])

    def lagrangian_gradient_p(self, cond: LapConditions, xopt: np.ndarray, lam_g: np.ndarray) -> np.ndarray:
        """d(f + lam_g' g)/dp of the conditions' parameters at a solution: by the envelope theorem the
        derivative of the optimal cost (lap time / TIME_SCALE_S) with respect to each (``PARAMETERS``).
        Evaluated by CasADi's virtual machine: one reverse sweep, nothing compiled.  The overlap weight does
        not enter these derivatives (it multiplies no term that depends on them)."""
        if self._dl_dp is None:
            x, p_all, cost, g = self._symbols
            lam = ca.MX.sym("lam_g", g.numel())
            grad = ca.gradient(cost + ca.dot(lam, g), p_all)[:len(PARAMETERS)]
            self._dl_dp = ca.Function("dL_dp", [x, p_all, lam], [grad])
        return np.asarray(self._dl_dp(xopt, self.parameters(cond), lam_g)).ravel()

    # ---- bounds -------------------------------------------------------------------------------
    def variable_bounds(self, cond: LapConditions) -> tuple[np.ndarray, np.ndarray]:
        """(lbx, ubx), scaled, from the variables' table."""
        pb, nf = self.problem, self.node_functions
        ctx = pb.bound_context(cond)
        lx, ux = variables.node_bounds(nf.state_names, ctx, self.n_nodes)
        lw, uw = variables.node_bounds(variables.CONTROLS, ctx, self.n_colloc_points, at_nodes=False)
        lz, uz = variables.node_bounds(nf.alg_names, ctx, self.n_colloc_points, at_nodes=False)
        xs, ws, zs = nf.x_scale[:, None], nf.w_scale[:, None], nf.z_scale[:, None]
        lbx = np.concatenate([(lx / xs).flatten("F"), (lw / ws).flatten("F"), (lz / zs).flatten("F")])
        ubx = np.concatenate([(ux / xs).flatten("F"), (uw / ws).flatten("F"), (uz / zs).flatten("F")])
        return lbx, ubx

    def constraint_bounds(self, cond: LapConditions) -> tuple[np.ndarray, np.ndarray]:
        """(lbg, ubg): collocation = 0, the path constraints at every collocation point, periodicity = 0,
        the lap-time requirement."""
        pb, car = self.problem, self.problem.car
        dl = car.driveline
        names = self.node_functions.path_names
        row = {n: i for i, n in enumerate(names)}
        lower = np.full((self.n_path, self.n_colloc_points), -np.inf)
        upper = np.full((self.n_path, self.n_colloc_points), np.inf)
        for name in names:
            if name.startswith("load_") or name.startswith("wheel_balance"):
                lower[row[name]] = upper[row[name]] = 0.0
        upper[row["power_ress"]] = pb.power_limit_at_points_kw(cond) * 1e3 / POWER_SCALE_W
        lower[row["power_motor_rear"]] = -dl.regen_rear_max_kw * 1e3 / POWER_SCALE_W
        upper[row["battery_power_margin"]] = 0.0
        upper[row["motor_speed_rear"]] = 1.0
        if car.has_front_motor:
            upper[row["motor_speed_front"]] = 1.0
        for i in range(4):
            name = f"combined_slip_{i + 1}"
            if name in row:
                tyre = car.tyre_front if i < 2 else car.tyre_rear
                upper[row[name]] = peak_normalised_slip(tyre.shape_x)
        t_max = np.inf if cond.lap_time_max_s is None else cond.lap_time_max_s / TIME_SCALE_S
        zeros_c, zeros_p = np.zeros(self.n_colloc), np.zeros(self.n_periodic)
        lbg = np.concatenate([zeros_c, lower.flatten("F"), zeros_p, [0.0]])
        ubg = np.concatenate([zeros_c, upper.flatten("F"), zeros_p, [t_max]])
        return lbg, ubg

    # ---- packing ------------------------------------------------------------------------------
    def pack(self, values: dict[str, np.ndarray]) -> np.ndarray:
        """Scaled NLP vector from unscaled values by name: states at the N nodes, algebraics at the nodes
        (node 0 ignored), rates per collocation point (K d values) or per node (node 0 ignored)."""
        nf = self.node_functions
        X = np.stack([np.asarray(values[n], dtype=float) for n in nf.state_names]) / nf.x_scale[:, None]
        rates = []
        for n in variables.CONTROLS:
            r = np.asarray(values[n], dtype=float)
            rates.append(r[1:] if len(r) == self.n_nodes else r)
        W = np.stack(rates) / nf.w_scale[:, None]
        Z = np.stack([np.asarray(values[n], dtype=float)[1:] for n in nf.alg_names]) / nf.z_scale[:, None]
        return np.concatenate([X.flatten("F"), W.flatten("F"), Z.flatten("F")])

    def unpack(self, xopt: np.ndarray) -> dict[str, np.ndarray]:
        """Unscaled values by name: states at the nodes, rates per collocation point, algebraics at the
        nodes (node 0 from the last node: the lap is periodic)."""
        nf = self.node_functions
        nX, nW = self.n_states * self.n_nodes, self.n_controls * self.n_colloc_points
        X = xopt[:nX].reshape((self.n_states, self.n_nodes), order="F") * nf.x_scale[:, None]
        W = xopt[nX:nX + nW].reshape((self.n_controls, self.n_colloc_points), order="F") * nf.w_scale[:, None]
        Z = xopt[nX + nW:].reshape((self.n_algebraic, self.n_colloc_points), order="F") * nf.z_scale[:, None]
        out = {n: X[i] for i, n in enumerate(nf.state_names)}
        for i, n in enumerate(variables.CONTROLS):
            out[n] = W[i]
        for i, n in enumerate(nf.alg_names):
            out[n] = np.concatenate([[Z[i, -1]], Z[i]])
        return out

    def overlap_free(self, xopt: np.ndarray) -> bool:
        """True when the drive torque and the braking torques never overlap by more than 1 % of T_max."""
        v = self.unpack(xopt)
        t_s = self.node_functions.x_scale[self.state_row["torque_drive"]]
        overlap = -v["torque_drive"] * (v["torque_brake"] + v["torque_regen"]) / t_s**2
        return float(np.max(overlap)) <= OVERLAP_TOL

    # ---- solve --------------------------------------------------------------------------------
    def run(self, cond: LapConditions, x0: np.ndarray, stage: str, warm: bool,
            duals: tuple[np.ndarray, np.ndarray] | None = None,
            overlap_penalty: float | None = None) -> tuple[np.ndarray, SolveStage, tuple]:
        """One IPOPT run from ``x0`` (clipped into the bounds): (solution, its stage record, multipliers)."""
        lbx, ubx = self.variable_bounds(cond)
        lbg, ubg = self.constraint_bounds(cond)
        x0 = np.clip(x0, lbx, ubx)
        args = {"x0": x0, "p": self.parameters(cond, overlap_penalty), "lbx": lbx, "ubx": ubx, "lbg": lbg, "ubg": ubg}
        if duals is not None:
            args["lam_x0"], args["lam_g0"] = duals
        solver = self.solver        # before the clock: a first solve may wait for the NLP's compile
        t0 = time.perf_counter()
        res = solver(**args)
        wall = time.perf_counter() - t0
        st = solver.stats()
        f_time = sum(float(st.get(k, 0.0) or 0.0) for k in
                     ("t_wall_nlp_f", "t_wall_nlp_g", "t_wall_nlp_grad_f", "t_wall_nlp_jac_g", "t_wall_nlp_hess_l"))
        status = USER_STOP if STOP.requested else st.get("return_status", "unknown")
        record = SolveStage(stage=stage, ipopt_status=status,
                            iterations=int(st.get("iter_count", 0)), wall_s=wall, functions_s=f_time,
                            solver_s=max(wall - f_time, 0.0), warm=warm, n_intervals=self.n_intervals)
        return (np.asarray(res["x"]).ravel(), record,
                (np.asarray(res["lam_x"]).ravel(), np.asarray(res["lam_g"]).ravel()))

