"""The minimum-lap-time optimal control problem (paper sec. 3), built once and re-solved.

``LapProblem(track, car, mesh, phases)`` transcribes the lap into one NLP with LGR collocation
(``collocation``) on a curvature-adapted mesh (``mesh``), scaled to order one (``scaling``), with the
model's right-hand side mapped over the nodes (``dynamics``).  ``solve(conditions, warm_start)``
re-solves it for new parameter values (power limits, energy and temperature caps, SOC, temperatures,
resistance and cooling scales): these enter as NLP parameters or as bounds, so nothing is rebuilt.

A cold solve runs an automatic homotopy: the same car with quasi-static wheels first (slip ratios
algebraic), started from a quasi-steady speed profile; then the full 7-DOF car started from that
solution with wheel speeds rebuilt from its slips.  A warm start goes straight to the full problem.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import casadi as ca
import numpy as np

from fe_strategy.cars import SOC_HEADROOM, Car
from fe_strategy.model.powertrain import motor_wheel_speed_limit_rads, motor_wheel_torque_limit_nm
from fe_strategy.model.tyre import peak_normalised_slip
from fe_strategy.ocp import codegen, scaling
from fe_strategy.ocp.collocation import NodeGrid
from fe_strategy.ocp.dynamics import NodeFunctions, build_node_functions
from fe_strategy.ocp.guess import quasi_static_guess
from fe_strategy.ocp.mesh import Mesh, node_grid
from fe_strategy.ocp.solution import LapSolution, SolveStats

KWH_J = 3.6e6
# Bounds that keep every iterate where the model is defined; estimated, none binds on a racing lap:
MIN_SPEED_MS = 5.0            # S_f = 1/u finite; slower than any corner of a street circuit
MIN_LOAD_N = 50.0             # a wheel may nearly lift, never pull the car down (eq. 37-40)
MAX_STEER_RAD = 0.5           # road-wheel angle: beyond a hairpin's ~0.2 rad
MAX_BRAKE_PEDAL_NM = 6000.0   # per front/rear split, above the tyres' grip at the highest downforce
MAX_XI_RAD = 0.7              # heading to the centreline: 40 deg
MAX_LATERAL_SPEED_MS = 6.0    # sideslip of about 7 deg at 50 m/s
MAX_YAW_RATE_RADS = 3.0       # about 2.5 times the yaw rate of the tightest corner at its speed

# Regulariser weight epsilon of eq. 53 on the scaled input rates, per metre of lap.
REGULARISATION = 1.0e-4
# Bounds on the input rates with respect to distance: steering 0.05 rad/m (a fast driver's
# 0.5 rad/s of road-wheel angle at 10 m/s), torques the full motor torque in 1 m (fractions of t_max).
RATE_LIMITS = {"steer_rate": 0.05, "torque_drive_rate": 1.0, "torque_paddle_rate": 1.0, "torque_brake_rate": 1.0}
# Exact-penalty weight of the pedal overlap T_d (T_b + T_p) (scaled, per metre of lap, in units of the
# scaled cost).  Estimated; it removes overlap in almost every solve, and a solution that still
# overlaps is repeated with ten times the weight (``LapProblem.solve``).
OVERLAP_PENALTY = 10.0
OVERLAP_TOL = 1.0e-4          # (1 % of T_max)^2 in scaled units: a solution above it is not accepted


@dataclass(frozen=True)
class Phase:
    """A section of the lap [s_start_m, s_end_m) with its own limits (multi-phase problem)."""

    s_start_m: float
    s_end_m: float
    power_limit_kw: float | None = None       # None: the case's power limit
    n_min_m: float | None = None              # lateral window (n > 0 left), e.g. an attack-mode zone
    n_max_m: float | None = None
    speed_cap_kmh: float | None = None        # e.g. a yellow-flag section
    name: str = ""


@dataclass(frozen=True)
class LapConditions:
    """The values a solve may change without rebuilding the NLP."""

    power_limit_kw: float
    energy_cap_kwh: float | None = None
    delta_t_cap_k: float | None = None
    soc0: float = 1.0
    t_batt0_c: float = 25.0
    t_ambient_c: float = 25.0
    resistance_scale: float = 1.0
    cooling_scale: float | None = None         # None: the car's
    lap_time_max_s: float | None = None        # optional requirement (infeasibility tests, targets)

    def params(self, car: Car) -> np.ndarray:
        cs = car.cooling.cooling_scale if self.cooling_scale is None else self.cooling_scale
        return np.array([self.t_ambient_c + 273.15, self.resistance_scale, cs, self.t_batt0_c + 273.15,
                         self.soc0])


@dataclass
class SolverOptions:
    max_iter: int = 1500
    tol: float = 1e-6
    acceptable_tol: float = 1e-4
    print_level: int = 0
    mu_init_cold: float = 0.1
    # Primal-dual warm start.  The cost is lap time / 100 s, so its gradient per variable is tiny next
    # to a barrier term of mu / slack: at mu = 1e-2 a warm start was thrown far from the solution (the
    # lap went to 120-160 s in the first 60 iterations of the 2.0 -> 1.9 kWh step, 239 iterations in
    # all).  IPOPT's objective scaling by 100 with mu = 1e-4 and bound pushes of 1e-4 measured the most
    # even of five settings over the Marrakesh sweep steps (README, "Warm starts"): iteration counts are
    # erratic from step to step with every setting, this one halved the worst chain.
    warm_mu_init: float = 1e-4
    warm_bound_push: float = 1e-4
    warm_objective_scaling: float = 100.0
    # IPOPT's filter accepts any trial point whose constraint violation stays under theta_max =
    # theta_max_fact * max(1, theta(start)); at its default of 1e4 the slow warm steps (1.6 -> 1.5 and
    # 1.9 -> 1.8 kWh, 166 and 211 iterations) each took a full step from a violation of 3e-3 to 12 at
    # the point of convergence and spent 90 iterations returning.  A warm start begins close to the
    # solution, so its filter is kept within 10 times the start's violation (README, "Warm starts").
    warm_theta_max_fact: float = 10.0
    # Pedal-overlap penalty weight of warm solves.  The penalty T_d (T_b + T_p) is bilinear: its weight
    # is negative curvature that IPOPT regularises away at every iteration (2-4 factorisations each).
    # A warm start begins overlap-free, where weight 1 keeps it so (the result is checked as every
    # solve is, and a lap that overlaps is re-solved from itself at the full weight); over ten Marrakesh
    # sweep steps it took 866 iterations against 1,077 at weight 10, the slowest 141 against 223
    # (README, "Warm starts").
    warm_overlap_penalty: float = 1.0
    # A warm start that has not converged by then is abandoned for the cold homotopy (measured warm
    # solves took 28-336 iterations; one that wanders would otherwise burn max_iter).
    warm_max_iter: int = 600
    codegen: bool = True          # compiled NLP functions (cached on disk); False: CasADi's VM
    extra: dict = field(default_factory=dict)


def _ipopt_status(return_status: str) -> tuple[str, str]:
    if return_status == "Solve_Succeeded":
        return "optimal", "IPOPT converged to the requested tolerance"
    if return_status == "Solved_To_Acceptable_Level":
        return "acceptable", "IPOPT converged only to its acceptable tolerance"
    if return_status in ("Infeasible_Problem_Detected",):
        return "infeasible", ("IPOPT detected local infeasibility: the limits (energy, temperature, "
                              "speed, lap time, track) cannot all be met")
    explain = {
        "Maximum_Iterations_Exceeded": "IPOPT stopped at its iteration limit without converging",
        "Restoration_Failed": "IPOPT's feasibility restoration failed (often an infeasible or badly "
                              "started problem)",
        "Maximum_CpuTime_Exceeded": "IPOPT ran out of time",
        "Invalid_Number_Detected": "the model produced NaN or Inf at an iterate",
        "Search_Direction_Becomes_Too_Small": "IPOPT's steps became too small to progress",
        "Error_In_Step_Computation": "IPOPT could not compute a step (singular KKT system)",
        "User_Requested_Stop": "the solve was interrupted",
    }
    return "failed", explain.get(return_status, f"IPOPT stopped with status {return_status}")


USER_STOP = "User_Requested_Stop"


def _stats(status: str, ipopt_status: str, message: str, stages: list[dict], t_start: float,
           tr: _Transcription | None = None) -> SolveStats:
    """Solve statistics summed over the stages run since ``t_start`` (sizes from ``tr``, 0 without an NLP)."""
    return SolveStats(status=status, ipopt_status=ipopt_status, message=message,
                      iterations=sum(st["iterations"] for st in stages), solve_time_s=time.perf_counter() - t_start,
                      time_in_functions_s=sum(st["functions_s"] for st in stages),
                      time_in_solver_s=sum(st["solver_s"] for st in stages),
                      n_variables=tr.n_x if tr is not None else 0, n_constraints=tr.n_g if tr is not None else 0,
                      stages=stages)


def _final(info: dict) -> bool:
    """A stage result to return as it is: converged, or interrupted by the user (no fallback then)."""
    return info["ipopt_status"] == USER_STOP or _ipopt_status(info["ipopt_status"])[0] in ("optimal", "acceptable")


class _Transcription:
    """One NLP: the lap on the node grid for one model variant (full or quasi-static).

    Variables (scaled): states X (nx x N nodes), input rates W (nw x K d collocation points, or one
    per interval), algebraic Z (nz x K d).  Parameters: the five conditions of ``scaling.PARAMS``.
    """

    def __init__(self, problem: LapProblem, variant: str, options: SolverOptions):
        self.problem = problem
        self.variant = variant
        self.nf: NodeFunctions = build_node_functions(problem.car, variant)
        grid = problem.grid
        self.N, self.Kd, self.K = grid.n_nodes, grid.n_collocation, grid.n_intervals
        # One rate value per collocation point (rates constant per interval stalled IPOPT in trials).
        self.nr = self.Kd
        nf = self.nf
        self.nx, self.nw, self.nz = len(nf.state_names), len(scaling.CONTROLS), len(nf.alg_names)
        self.ng_path = len(nf.path_names)
        self.sidx = {n: i for i, n in enumerate(nf.state_names)}

        t0 = time.perf_counter()
        Xs = ca.MX.sym("X", self.nx, self.N)
        Ws = ca.MX.sym("W", self.nw, self.nr)
        Zs = ca.MX.sym("Z", self.nz, self.Kd)
        P = ca.MX.sym("P", len(scaling.PARAMS))
        # Track data are constants of this NLP (the compiled library is cached per circuit and mesh).
        curv = ca.DM(problem.curvature_nodes[1:]).T
        h = ca.DM(grid.collocation_widths_m).T
        # The overlap penalty weight is a parameter too, so a solve can be repeated with a larger one.
        rho = ca.MX.sym("overlap_penalty")
        p_all = ca.vertcat(P, rho)
        self.n_p = p_all.numel()
        mapped = nf.rhs.map(self.Kd, "serial")
        F, G, SF, OV = mapped(Xs[:, 1:], Ws, Zs, ca.repmat(P, 1, self.Kd), curv)
        colloc = ca.mtimes(Xs, problem.diff_matrix) - F * ca.repmat(h, self.nx, 1)
        per_idx = [self.sidx[n] for n in scaling.VEHICLE_PERIODIC if n in self.sidx]
        periodic = Xs[per_idx, self.N - 1] - Xs[per_idx, 0]
        # Cost (eq. 53): lap time = integral of S_f ds by Radau quadrature, plus epsilon u_dot' W u_dot
        # with the rates scaled to order one (W = identity in scaled units), per metre of lap.
        quad_m = ca.DM(grid.quadrature_weights_m).T          # Radau weights times interval widths
        length_m = float(np.sum(grid.quadrature_weights_m))
        lap_time = ca.sum2(quad_m * SF)
        # Regulariser and pedal-overlap penalty: integrals over s, per metre of lap.
        reg = ca.sum2(quad_m * ca.sum1(Ws * Ws)) / length_m
        overlap = ca.sum2(quad_m * OV) / length_m
        cost = lap_time / scaling.TIME_SCALE_S + REGULARISATION * reg + rho * overlap
        # Last row: the lap time itself, bounded only when a lap-time requirement is given.
        g = ca.vertcat(ca.vec(colloc), ca.vec(G), periodic, lap_time / scaling.TIME_SCALE_S)
        x = ca.vertcat(ca.vec(Xs), ca.vec(Ws), ca.vec(Zs))
        self.n_x = x.numel()
        self.n_g = g.numel()
        self.n_colloc = colloc.numel()
        self.n_per = periodic.numel()
        self.options = options
        opts = {
            "ipopt.linear_solver": "mumps",
            # AMD ordering: measured 25 % faster factorisations than MUMPS' automatic choice here.
            "ipopt.mumps_pivot_order": 0,
            "ipopt.max_iter": options.max_iter,
            "ipopt.tol": options.tol,
            "ipopt.acceptable_tol": options.acceptable_tol,
            "ipopt.acceptable_iter": 10,
            "ipopt.print_level": options.print_level,
            "ipopt.sb": "yes",
            "print_time": False,
            # No multipliers of the parameters: their gradient function would be large and unused.
            "calc_lam_p": False,
            "ipopt.nlp_scaling_method": "gradient-based",
            **options.extra,
        }
        nlp = {"x": x, "p": p_all, "f": cost, "g": g}
        if options.codegen and codegen.enabled():
            # The prototype has the same options, so it generates every function IPOPT will ask for.
            proto = ca.nlpsol(f"lap_{variant}", "ipopt", nlp, opts)
            lib = codegen.compiled_library(proto, f"fe_lap_{variant}")
            self.solver = ca.nlpsol(f"lap_{variant}", "ipopt", str(lib), opts)
        else:
            self.solver = ca.nlpsol(f"lap_{variant}", "ipopt", nlp, {"expand": True, **opts})
        self.build_s = time.perf_counter() - t0

    def parameters(self, cond: LapConditions, overlap_penalty: float | None = None) -> np.ndarray:
        rho = OVERLAP_PENALTY if overlap_penalty is None else overlap_penalty
        return np.concatenate([cond.params(self.problem.car), [rho]])

    # ---- bounds ---------------------------------------------------------------------------
    def bounds(self, cond: LapConditions) -> tuple[np.ndarray, ...]:
        pb = self.problem
        car = pb.car
        nf = self.nf
        N, Kd = self.N, self.Kd
        inf = np.inf
        lx = np.full((self.nx, N), -inf)
        ux = np.full((self.nx, N), inf)
        si = self.sidx
        half_car = 0.5 * car.body.car_width_m
        n_lo = -pb.w_right_nodes + half_car
        n_hi = pb.w_left_nodes - half_car
        speed_hi = np.full(N, inf)
        for ph, mask in zip(pb.phases, pb.phase_node_masks, strict=True):
            if ph.n_min_m is not None:
                n_lo[mask] = np.maximum(n_lo[mask], ph.n_min_m)
            if ph.n_max_m is not None:
                n_hi[mask] = np.minimum(n_hi[mask], ph.n_max_m)
            if ph.speed_cap_kmh is not None:
                speed_hi[mask] = np.minimum(speed_hi[mask], ph.speed_cap_kmh / 3.6)
        lx[si["n"]], ux[si["n"]] = n_lo, n_hi
        # Generous physical ranges that also keep every iterate where the model is defined
        # (positive contact speeds, finite S_f): heading to the centreline, sideslip, yaw rate.
        lx[si["xi"]], ux[si["xi"]] = -MAX_XI_RAD, MAX_XI_RAD
        lx[si["u"]], ux[si["u"]] = MIN_SPEED_MS, speed_hi
        lx[si["v"]], ux[si["v"]] = -MAX_LATERAL_SPEED_MS, MAX_LATERAL_SPEED_MS
        lx[si["yaw_rate"]], ux[si["yaw_rate"]] = -MAX_YAW_RATE_RADS, MAX_YAW_RATE_RADS
        if "omega1" in si:
            for i in range(1, 5):
                lx[si[f"omega{i}"]] = 0.0
        dl = car.driveline
        t_max = motor_wheel_torque_limit_nm(dl.gear_ratio_rear, dl.motor_rear_max_torque_nm)
        lx[si["steer"]], ux[si["steer"]] = -MAX_STEER_RAD, MAX_STEER_RAD
        lx[si["torque_drive"]], ux[si["torque_drive"]] = 0.0, t_max
        lx[si["torque_paddle"]], ux[si["torque_paddle"]] = -t_max, 0.0
        lx[si["torque_brake"]], ux[si["torque_brake"]] = -MAX_BRAKE_PEDAL_NM, 0.0
        lx[si["dt_batt"]], ux[si["dt_batt"]] = -30.0, 30.0
        # SOC stays within the curves' range: 0 .. 1 + headroom (a full pack regenerating, see cars).
        lx[si["dsoc"]], ux[si["dsoc"]] = -cond.soc0 + 1e-3, 1.0 + SOC_HEADROOM - cond.soc0 - 1e-3
        for name in ("dt_batt", "dsoc", "energy"):
            lx[si[name], 0] = ux[si[name], 0] = 0.0
        # The caps bound the last node.  (Tried as constraint rows instead, so a warm start from a lap
        # that used more is not clipped: no fewer iterations over a 10-cap sweep, and the cold 2.1 kWh
        # lap landed in a slower local optimum.)
        if cond.energy_cap_kwh is not None:
            ux[si["energy"], N - 1] = cond.energy_cap_kwh * KWH_J
        if cond.delta_t_cap_k is not None:
            ux[si["dt_batt"], N - 1] = cond.delta_t_cap_k
        # Input rates: generous actuator limits (not binding in practice) that keep Newton steps sane.
        rate_max = np.array([RATE_LIMITS["steer_rate"]] + [RATE_LIMITS[f"{n}_rate"] * t_max for n in
                            ("torque_drive", "torque_paddle", "torque_brake")])[:, None]
        lw = np.repeat(-rate_max, self.nr, axis=1).astype(float)
        uw = np.repeat(rate_max, self.nr, axis=1).astype(float)
        lz = np.full((self.nz, Kd), -inf)
        uz = np.full((self.nz, Kd), inf)
        for i in range(4):
            lz[i] = MIN_LOAD_N
            uz[i] = 6.0 * car.body.mass_kg * car.body.gravity_ms2
        if self.variant == "quasi_static":
            for i in range(4):
                t = car.tyre_front if i < 2 else car.tyre_rear
                lz[4 + i], uz[4 + i] = -t.kappa_max1, t.kappa_max1
        xs, ws, zs = nf.x_scale[:, None], nf.w_scale[:, None], nf.z_scale[:, None]
        lbx = np.concatenate([(lx / xs).flatten("F"), (lw / ws).flatten("F"), (lz / zs).flatten("F")])
        ubx = np.concatenate([(ux / xs).flatten("F"), (uw / ws).flatten("F"), (uz / zs).flatten("F")])

        # constraint bounds: collocation = 0, path (per collocation point), periodicity = 0
        ps = scaling.POWER_SCALE_W
        lg_path = np.full((self.ng_path, Kd), -inf)
        ug_path = np.full((self.ng_path, Kd), inf)
        pi = {n: i for i, n in enumerate(nf.path_names)}
        for name in nf.path_names:
            if name.startswith("load_") or name.startswith("wheel_balance"):
                lg_path[pi[name]] = ug_path[pi[name]] = 0.0
        power_col = np.full(Kd, cond.power_limit_kw)
        for ph, mask in zip(pb.phases, pb.phase_node_masks, strict=True):
            if ph.power_limit_kw is not None:
                power_col[mask[1:]] = ph.power_limit_kw
        ug_path[pi["power_ress"]] = power_col * 1e3 / ps
        lg_path[pi["power_motor_rear"]] = -dl.regen_rear_max_kw * 1e3 / ps
        ug_path[pi["battery_power_margin"]] = 0.0
        ug_path[pi["motor_speed_rear"]] = 1.0
        if car.has_front_motor:
            ug_path[pi["motor_speed_front"]] = 1.0
        for i in range(4):
            name = f"combined_slip_{i + 1}"
            if name in pi:
                t = car.tyre_front if i < 2 else car.tyre_rear
                ug_path[pi[name]] = peak_normalised_slip(t.shape_x)
        t_max_lap = inf if cond.lap_time_max_s is None else cond.lap_time_max_s / scaling.TIME_SCALE_S
        lbg = np.concatenate([np.zeros(self.n_colloc), lg_path.flatten("F"), np.zeros(self.n_per), [0.0]])
        ubg = np.concatenate([np.zeros(self.n_colloc), ug_path.flatten("F"), np.zeros(self.n_per), [t_max_lap]])
        return lbx, ubx, lbg, ubg

    # ---- packing ----------------------------------------------------------------------------
    def pack(self, values: dict[str, np.ndarray]) -> np.ndarray:
        """Scaled NLP vector from unscaled values by name: states at the N nodes, algebraics at the
        nodes (node 0 ignored), rates either per interval (K values) or per node (averaged)."""
        nf = self.nf
        X = np.stack([np.asarray(values[n], dtype=float) for n in nf.state_names]) / nf.x_scale[:, None]
        rates = []
        for n in scaling.CONTROLS:
            r = np.asarray(values[n], dtype=float)
            rates.append(r[1:] if len(r) == self.N else r)
        W = np.stack(rates) / nf.w_scale[:, None]
        Z = np.stack([np.asarray(values[n], dtype=float)[1:] for n in nf.alg_names]) / nf.z_scale[:, None]
        return np.concatenate([X.flatten("F"), W.flatten("F"), Z.flatten("F")])

    def unpack(self, xopt: np.ndarray) -> dict[str, np.ndarray]:
        """Unscaled values by name: states at the nodes, rates per interval, algebraics at the nodes
        (node 0 from the last node: the lap is periodic)."""
        nf = self.nf
        nX, nW = self.nx * self.N, self.nw * self.nr
        X = xopt[:nX].reshape((self.nx, self.N), order="F") * nf.x_scale[:, None]
        W = xopt[nX:nX + nW].reshape((self.nw, self.nr), order="F") * nf.w_scale[:, None]
        Z = xopt[nX + nW:].reshape((self.nz, self.Kd), order="F") * nf.z_scale[:, None]
        out = {n: X[i] for i, n in enumerate(nf.state_names)}
        for i, n in enumerate(scaling.CONTROLS):
            out[n] = W[i]
        for i, n in enumerate(nf.alg_names):
            out[n] = np.concatenate([[Z[i, -1]], Z[i]])
        return out

    # ---- solve ------------------------------------------------------------------------------
    def run(self, cond: LapConditions, x0: np.ndarray, warm: bool,
            duals: tuple[np.ndarray, np.ndarray] | None = None,
            overlap_penalty: float | None = None) -> tuple[np.ndarray, dict, tuple]:
        lbx, ubx, lbg, ubg = self.bounds(cond)
        x0 = np.clip(x0, lbx, ubx)
        args = {"x0": x0, "p": self.parameters(cond, overlap_penalty), "lbx": lbx, "ubx": ubx, "lbg": lbg, "ubg": ubg}
        if duals is not None:
            args["lam_x0"], args["lam_g0"] = duals
        t0 = time.perf_counter()
        res = self.solver(**args)
        wall = time.perf_counter() - t0
        st = self.solver.stats()
        f_time = sum(float(st.get(k, 0.0) or 0.0) for k in
                     ("t_wall_nlp_f", "t_wall_nlp_g", "t_wall_nlp_grad_f", "t_wall_nlp_jac_g", "t_wall_nlp_hess_l"))
        info = {"stage": self.variant, "ipopt_status": st.get("return_status", "unknown"),
                "iterations": int(st.get("iter_count", 0)), "wall_s": wall, "functions_s": f_time,
                "solver_s": max(wall - f_time, 0.0), "warm": warm, "n_intervals": self.K}
        return (np.asarray(res["x"]).ravel(), info,
                (np.asarray(res["lam_x"]).ravel(), np.asarray(res["lam_g"]).ravel()))


class LapProblem:
    """The lap OCP for one (track, car, mesh, phase layout), built once and re-solved."""

    def __init__(self, track, car: Car, mesh: Mesh | None = None, phases: list[Phase] | None = None,
                 options: SolverOptions | None = None):
        self.track = track
        self.car = car
        self.mesh = mesh or Mesh()
        self.phases = list(phases or [])
        self.options = options or SolverOptions()
        length = float(track.length_m)
        for ph in self.phases:
            if not 0.0 <= ph.s_start_m < ph.s_end_m <= length:
                raise ValueError(f"phase {ph.name or ph}: needs 0 <= s_start_m < s_end_m <= {length:.1f}")
        breaks = tuple(sorted({b for ph in self.phases for b in (ph.s_start_m, ph.s_end_m)}))
        self.grid: NodeGrid = node_grid(track, self.mesh, breaks)
        self.s_nodes = self.grid.s_m
        self.curvature_nodes = np.asarray(track.curvature(self.s_nodes), dtype=float)
        self.w_left_nodes = np.asarray(track.w_left(self.s_nodes), dtype=float)
        self.w_right_nodes = np.asarray(track.w_right(self.s_nodes), dtype=float)
        self.diff_matrix = self.grid.differentiation_matrix()
        # A node belongs to a phase by the interval it lies in (node 0 with the first interval).
        edges = self.grid.interval_edges_m
        interval = self.grid.interval_of_node()
        mid = 0.5 * (edges[interval] + edges[interval + 1])
        self.phase_node_masks = [(mid >= ph.s_start_m) & (mid < ph.s_end_m) for ph in self.phases]
        self._transcriptions: dict[tuple[str, str], _Transcription] = {}
        self.builds = 0

    def transcription(self, variant: str, start: str = "cold") -> _Transcription:
        """The NLP of a model variant with IPOPT options for a cold, warm (primal-dual) or primal start.

        The NLP is built once per (variant, start) and reused for every later solve.
        """
        key = (variant, start)
        if key not in self._transcriptions:
            o = self.options
            if start == "warm":
                # Primal-dual warm start from a solution with its multipliers: IPOPT re-enters close to
                # the solution with a small barrier parameter and tiny bound pushes.
                extra = {"ipopt.warm_start_init_point": "yes", "ipopt.mu_init": o.warm_mu_init,
                         "ipopt.warm_start_bound_push": o.warm_bound_push,
                         "ipopt.warm_start_slack_bound_push": o.warm_bound_push,
                         "ipopt.warm_start_mult_bound_push": o.warm_bound_push,
                         "ipopt.obj_scaling_factor": o.warm_objective_scaling,
                         "ipopt.theta_max_fact": o.warm_theta_max_fact,
                         "ipopt.mu_strategy": "adaptive", "ipopt.max_iter": o.warm_max_iter}
            else:
                extra = {"ipopt.mu_init": o.mu_init_cold, "ipopt.mu_strategy": "adaptive"}
            variant_opts = SolverOptions(**{k: getattr(o, k) for k in o.__dataclass_fields__})
            variant_opts.extra = {**extra, **o.extra}
            self._transcriptions[key] = _Transcription(self, variant, variant_opts)
            self.builds += 1
        return self._transcriptions[key]

    @property
    def build_s(self) -> float:
        return sum(t.build_s for t in self._transcriptions.values())

    # ---- solving ----------------------------------------------------------------------------
    def solve(self, conditions: LapConditions, warm_start: LapSolution | None = None, *,
              cold_fallback: bool = True) -> LapSolution:
        """Solve the lap for ``conditions``; from ``warm_start`` (a solution of this or another mesh)
        when given, else by the cold homotopy.  A failed or declined warm start falls back to the cold
        chain, unless ``cold_fallback`` is False: then it is returned as it ended (a re-solve that only
        asks whether this start leads somewhere better has no use for a cold solve)."""
        stages: list[dict] = []
        t_start = time.perf_counter()
        reason = self.provably_infeasible(conditions)
        if reason is not None:
            return self._no_result(conditions, "infeasible", "Not_Solved", reason, stages, t_start)
        result = None
        if warm_start is not None and warm_start.stats.ok and self._warm_startable(warm_start, conditions):
            result = self._warm(conditions, warm_start, stages)
        if result is None and not cold_fallback:
            message = ("the warm start was declined (another power limit)" if not stages else
                       f"the warm start ended with {stages[-1]['ipopt_status']}"
                       + (f" ({stages[-1]['rejected']})" if stages[-1].get("rejected") else ""))
            return self._no_result(conditions, "failed", stages[-1]["ipopt_status"] if stages else "Not_Solved",
                                   message, stages, t_start)
        if result is None:
            result = self._cold(conditions, stages)
        tr, xopt, duals = result
        if (tr.variant == "full" and _ipopt_status(stages[-1]["ipopt_status"])[0] in ("optimal", "acceptable")
                and not self._overlap_free(tr, xopt)):
            # A local optimum that overlaps the pedals: re-solve from it with a ten times larger penalty.
            tr = self.transcription("full")
            xopt, info, duals = tr.run(conditions, xopt, warm=False, overlap_penalty=10.0 * OVERLAP_PENALTY)
            stages.append({**info, "stage": "full-overlap-penalty"})
        final = stages[-1]
        status, message = _ipopt_status(final["ipopt_status"])
        if status in ("optimal", "acceptable") and tr.variant == "full" and not self._overlap_free(tr, xopt):
            status, message = "failed", ("IPOPT converged to a local optimum with pedal overlap (drive and brake "
                                         "torque together), which eq. 32-33 forbid")
        stats = _stats(status, final["ipopt_status"], message, stages, t_start, tr)
        return self._solution(tr, xopt, duals, conditions, stats)

    def _no_result(self, conditions: LapConditions, status: str, ipopt_status: str, message: str,
                   stages: list[dict], t_start: float) -> LapSolution:
        """A solve that ends without a trajectory (presolve infeasible, or a declined or failed warm start
        without the cold fallback): its statistics and no channels."""
        return LapSolution(stats=_stats(status, ipopt_status, message, stages, t_start), channels={},
                           conditions=asdict(conditions), quadrature_weights_m=self.grid.quadrature_weights_m)

    def provably_infeasible(self, cond: LapConditions) -> str | None:
        """Why ``cond`` cannot be met, when bounds that need no solve prove it; None otherwise.

        IPOPT wanders for thousands of iterations on a grossly infeasible lap before it gives up, so
        two certain bounds are checked first.  Both use a lower bound on the car's path length,
        ds_path >= (1 - w |C|) ds with w the larger half-width (the car cannot cut a corner by more).
        - Energy: on a closed lap the kinetic energy returns to its start, so the net RESS energy is at
          least the rolling-resistance and drag work at the lowest speed the problem allows.
        - Time: no lap is shorter than the path length over the top speed the motor speed limit allows
          (with 20 % wheel slip), or over a phase's speed cap in that phase.
        """
        car = self.car
        body, aero = car.body, car.aero
        s = self.s_nodes
        w = np.maximum(self.w_left_nodes, self.w_right_nodes)
        stretch = np.clip(1.0 - w * np.abs(self.curvature_nodes), 0.0, None)
        path_m = self.grid.quadrature_weights_m * stretch[1:]
        if cond.energy_cap_kwh is not None:
            force_n = (aero.rolling_resistance_coeff * body.mass_kg * body.gravity_ms2
                       + 0.5 * aero.drag_coefficient * aero.air_density_kgm3 * aero.frontal_area_m2 * MIN_SPEED_MS**2)
            e_min_kwh = float(np.sum(path_m) * force_n / KWH_J)
            if cond.energy_cap_kwh < e_min_kwh:
                return (f"the energy cap {cond.energy_cap_kwh:g} kWh is below the rolling-resistance and drag work "
                        f"of a lap at the lowest allowed speed ({MIN_SPEED_MS:g} m/s): {e_min_kwh:.4f} kWh")
        if cond.lap_time_max_s is not None:
            dl = car.driveline
            v_top = 1.2 * car.wheels.wheel_radius_m * motor_wheel_speed_limit_rads(
                dl.gear_ratio_rear, dl.motor_rear_max_speed_rpm)
            v_max = np.full(len(s) - 1, v_top)
            for ph, mask in zip(self.phases, self.phase_node_masks, strict=True):
                if ph.speed_cap_kmh is not None:
                    v_max[mask[1:]] = np.minimum(v_max[mask[1:]], ph.speed_cap_kmh / 3.6)
            t_min = float(np.sum(path_m / v_max))
            if cond.lap_time_max_s < t_min:
                return (f"the lap-time requirement {cond.lap_time_max_s:g} s is below the shortest possible lap "
                        f"{t_min:.2f} s (path length over the top speed and the speed caps)")
        return None

    @staticmethod
    def _warm_startable(sol: LapSolution, conditions: LapConditions) -> bool:
        """A warm start pays only when the RESS power limit is the same: measured at Marrakesh, a 200 kW
        lap as the start of the 250 kW one did not converge in 600 iterations, where the cold homotopy
        took about 500 (the power-limited arcs of every straight change)."""
        before = sol.conditions.get("power_limit_kw") if isinstance(sol.conditions, dict) else None
        return before is None or abs(float(before) - conditions.power_limit_kw) < 1e-9

    def _warm(self, conditions: LapConditions, sol: LapSolution, stages: list[dict]):
        same_mesh = (sol.primal is not None and sol.duals is not None
                     and np.array_equal(sol.channels["s"], self.s_nodes))
        if same_mesh:
            tr = self.transcription("full", "warm")
            if len(sol.primal) == tr.n_x:
                x0, duals0 = sol.primal, sol.duals
                # The low warm weight first; if its lap overlaps the pedals, once more from that lap at the
                # full weight (the weight, not the start, may be what let the pedals overlap).
                weights = dict.fromkeys((self.options.warm_overlap_penalty, OVERLAP_PENALTY))
                for weight, stage in zip(weights, ("full-warm", "full-warm-penalty"), strict=False):
                    xopt, info, duals = tr.run(conditions, x0, warm=True, duals=duals0, overlap_penalty=weight)
                    stages.append({**info, "stage": stage})
                    if info["ipopt_status"] == USER_STOP:
                        return tr, xopt, duals
                    if not _final(info):
                        return None     # the primal-dual start failed: the cold homotopy
                    if self._overlap_free(tr, xopt):
                        return tr, xopt, duals
                    stages[-1]["rejected"] = "pedal overlap"
                    x0, duals0 = xopt, duals
                # A local optimum with pedal overlap at the full weight too (seen after large condition
                # steps): the cold homotopy finds the physical lap.
                return None
        # Another mesh: a primal start from the interpolated solution.
        tr = self.transcription("full", "cold")
        xopt, info, duals = tr.run(conditions, self._guess_from_solution(tr, sol), warm=False)
        stages.append({**info, "stage": "full-primal"})
        if _final(info):
            return tr, xopt, duals
        return None

    def _overlap_free(self, tr: _Transcription, xopt: np.ndarray) -> bool:
        """True when the drive torque and the braking torques never overlap by more than 1 % of T_max."""
        v = tr.unpack(xopt)
        t_s = tr.nf.x_scale[tr.sidx["torque_drive"]]
        overlap = -v["torque_drive"] * (v["torque_brake"] + v["torque_paddle"]) / t_s**2
        return float(np.max(overlap)) <= OVERLAP_TOL

    def _cold(self, conditions: LapConditions, stages: list[dict]):
        """Homotopy: quasi-static wheels from the quasi-steady guess, then the 7-DOF car."""
        qs = self.transcription("quasi_static")
        guess = quasi_static_guess(self.track, self.car, self.s_nodes, conditions.power_limit_kw)
        x_qs, info, duals_qs = qs.run(conditions, qs.pack(guess), warm=False)
        stages.append(info)
        if info["ipopt_status"] == USER_STOP or _ipopt_status(info["ipopt_status"])[0] == "infeasible":
            return qs, x_qs, duals_qs    # Ctrl-C or a lap that cannot be driven: stop here
        full = self.transcription("full")
        full_guess = self._full_from_quasi_static(qs, qs.unpack(x_qs), conditions)
        xopt, info, duals = full.run(conditions, full.pack(full_guess), warm=False)
        stages.append(info)
        return full, xopt, duals

    def _node_outputs(self, tr: _Transcription, values: dict, cond: LapConditions) -> dict[str, np.ndarray]:
        nf = tr.nf
        x = np.stack([values[n] for n in nf.state_names])
        z = np.stack([values[n] for n in nf.alg_names])
        res = nf.outputs.map(self.grid.n_nodes)(x, z, cond.params(self.car), self.curvature_nodes[None, :])
        return {name: np.asarray(val) for name, val in zip(nf.outputs.name_out(), res, strict=True)}

    def _full_from_quasi_static(self, qs: _Transcription, values: dict, conditions: LapConditions) -> dict:
        """Wheel speeds rebuilt from the quasi-static slips: R omega = (1 + kappa) v_wheel."""
        omega = self._node_outputs(qs, values, conditions)["omega"]
        guess = dict(values)
        for i in range(4):
            guess[f"omega{i + 1}"] = omega[i]
        return guess

    def _guess_from_solution(self, tr: _Transcription, sol: LapSolution) -> np.ndarray:
        c = sol.channels
        src = {
            "n": c["n"], "xi": c["xi"], "u": c["u"], "v": c["v"], "yaw_rate": c["yaw_rate"],
            "dt_batt": c["t_batt_c"] - c["t_batt_c"][0], "dsoc": c["soc"] - c["soc"][0],
            "energy": c["energy_j"], "steer": c["steer"],
            "torque_drive": c["torque_drive"], "torque_paddle": c["torque_regen"], "torque_brake": c["torque_brake"],
            **{f"{n}_rate": c[f"{n}_rate"] for n in ("steer", "torque_drive", "torque_paddle", "torque_brake")},
        }
        for i in range(4):
            src[f"omega{i + 1}"] = c["wheel_speed"][:, i]
            src[f"fz{i + 1}"] = c["normal_load"][:, i]
        vals = {k: np.interp(self.s_nodes, c["s"], v) for k, v in src.items()}
        return tr.pack(vals)

    def _solution(self, tr: _Transcription, xopt, duals, cond: LapConditions, stats: SolveStats) -> LapSolution:
        v = tr.unpack(xopt)
        o = self._node_outputs(tr, v, cond)
        eta = self.car.driveline.powertrain_efficiency
        p_rear, p_front = o["power_motor_rear"].ravel(), o["power_motor_front"].ravel()
        drive_ress = (np.maximum(p_rear, 0) + np.maximum(p_front, 0)) / eta
        regen_ress = -(np.minimum(p_rear, 0) + np.minimum(p_front, 0)) * eta
        xs, ys = self.track.to_xy(self.s_nodes, v["n"])
        sf = o["sf"].ravel()
        t = self.grid.cumulative_integral(sf[1:])
        # On the node grid each node takes its collocation point's rate (node 0: the last point's).
        rate_idx = np.concatenate([[tr.nr - 1], np.arange(tr.nr)])
        fz = np.stack([v[f"fz{i}"] for i in range(1, 5)], axis=1)
        ch = {
            "s": self.s_nodes.copy(), "t": t, "x": np.asarray(xs), "y": np.asarray(ys),
            "n": v["n"], "xi": v["xi"], "u": v["u"], "v": v["v"], "yaw_rate": v["yaw_rate"],
            "wheel_speed": o["omega"].T.copy(), "steer": v["steer"],
            "torque_drive": v["torque_drive"], "torque_regen": v["torque_paddle"],
            "torque_brake": v["torque_brake"], "normal_load": fz,
            "power_ress": o["power_ress"].ravel(), "power_drive": o["power_drive"].ravel(),
            "power_regen": o["power_regen"].ravel(), "current": o["current"].ravel(),
            "q_irr": o["q_irr"].ravel(), "q_rev": o["q_rev"].ravel(), "q_cool": o["q_cool"].ravel(),
            "t_batt_c": cond.t_batt0_c + v["dt_batt"], "soc": cond.soc0 + v["dsoc"], "energy_j": v["energy"],
            "track_w_left": self.w_left_nodes.copy(), "track_w_right": self.w_right_nodes.copy(),
            # extras
            "curvature": self.curvature_nodes.copy(), "sf": sf,
            "kappa": o["kappa"].T.copy(), "alpha": o["alpha"].T.copy(), "fx": o["fx"].T.copy(),
            "fy": o["fy"].T.copy(), "combined_slip": o["combined_slip"].T.copy(),
            "regen_rear": o["regen_rear"].ravel(), "regen_front": o["regen_front"].ravel(),
            "friction_rear": o["friction_rear"].ravel(), "friction_front": o["friction_front"].ravel(),
            "power_motor_rear": p_rear, "power_motor_front": p_front,
            "power_drive_ress": drive_ress, "power_regen_ress": regen_ress,
            "power_friction_brake": o["power_friction_brake"].ravel(),
            "power_ress_max": o["power_ress_max"].ravel(), "ocv": o["ocv"].ravel(),
            "resistance": o["resistance"].ravel(),
            "ax": o["fx_total"].ravel() / self.car.body.mass_kg,
            "ay": o["fy_total"].ravel() / self.car.body.mass_kg,
            **{name: v[name][rate_idx] for name in scaling.CONTROLS},
            # T_d (T_b + T_p) in N m^2: zero without pedal overlap (eq. 32-33).
            "pedal_overlap": -v["torque_drive"] * (v["torque_brake"] + v["torque_paddle"]),
        }
        return LapSolution(stats=stats, channels=ch, conditions=asdict(cond),
                           quadrature_weights_m=self.grid.quadrature_weights_m, primal=xopt, duals=duals)
