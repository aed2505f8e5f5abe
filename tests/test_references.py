"""Independent references for the lap OCP (issue 16, item 2): results the OCP must reproduce, computed
here from the paper's equations and the car's parameters, not from the package's model code.

1. Steady cornering on a circle.  On a constant-radius circle the minimum-time periodic lap is steady
   cornering at the largest speed the car can hold on the radius it drives.  ``SteadyCornering`` below
   writes the steady state of the 7-DOF car from the paper (eq. 8-10 with d/dt = 0, slips eq. 15-20,
   tyres eq. 13-14 and 21-26, wheel spin eq. 27-31 with d omega/dt = 0, normal loads eq. 37-40 solved in
   closed form, aero eq. 41-42, rolling resistance C_rr x the normal load) with the numbers read from
   ``load_car("gen2")``'s attributes; it imports nothing from ``fe_strategy.model`` or ``fe_strategy.ocp``.
   Its largest speed, found by a small NLP (CasADi is only the algebra and IPOPT the solver here),
   gives a lap time 2 pi R / V that the collocated lap must match.
2. Energy on a power-limited circle.  With a power limit below what the grip-limited circle needs, the
   car drives steady at the speed where the motor power equals the limit.  At steady state the shaft
   power is the power of the resistive forces: aero drag, rolling resistance, tyre slip (longitudinal
   and lateral) and the differential, and the RESS energy is that over the powertrain efficiency times
   the lap time; the battery's own I^2 R loss is not RESS energy but shows in the SOC drop.
3. Re-integration.  The collocated lap on test_circuit (40 intervals, under a speed cap that keeps
   every tyre below its friction peak), re-integrated interval by interval with scipy's Radau
   (``fe_strategy.ocp.verify``), ends each interval close to the collocated state: the 95th percentile
   of the error per state is bounded, and re-integrating it with a sign error in eq. 9 (a negative
   control) exceeds the bounds.

docs/testing.md gives the measured numbers and why each tolerance is what it is.
"""

from __future__ import annotations

import dataclasses
import math

import casadi as ca
import numpy as np
import pytest

from fe_strategy.data.cars import load_car
from fe_strategy.data.track import load_track

CIRCLE_RADIUS_M = 50.0
CIRCLE_WIDTH_M = 10.0
CIRCLE_INTERVALS = 20
# The power limit of the energy test, as a share of the power the grip-limited circle needs.
POWER_SHARE = 0.6

CIRCLE_TOML = """\
name = "circle_r{radius:g}"
title = "Constant-radius circle, R = {radius:g} m"
generator = "clothoid_loop"
source = "tests/test_references.py (a single 360 deg corner without ramps)"
licence = "MIT (fe-strategy)"

[width]
total_m = {width:g}
status = "exact"
reason = "Constant width by definition."

[[analytic.segments]]
kind = "corner"
angle_deg = 360.0
radius_m = {radius:g}
transition_m = 0.0
"""


def write_circle(folder, radius_m: float = CIRCLE_RADIUS_M, width_m: float = CIRCLE_WIDTH_M):
    path = folder / f"circle_r{radius_m:g}.toml"
    path.write_text(CIRCLE_TOML.format(radius=radius_m, width=width_m))
    return path


# ---------------------------------------------------------------------------------------------------
# The steady-state reference, written from the paper (no fe_strategy.model / fe_strategy.ocp code).


@dataclasses.dataclass
class SteadyState:
    """A steady left-hand cornering state on a circle of CG path radius ``radius_m``."""

    radius_m: float
    speed_ms: float
    values: dict            # every quantity by name (SI)

    @property
    def lap_time_s(self) -> float:
        return 2.0 * math.pi * self.radius_m / self.speed_ms

    def __getitem__(self, key):
        return self.values[key]


class SteadyCornering:
    """Steady cornering of the paper's 7-DOF car (left turn, constant speed, no brakes, rear drive).

    Unknowns: speed V, body sideslip beta (u = V cos beta, v = V sin beta), road-wheel steer delta,
    the four slip ratios kappa_i (the wheel spins omega_i = (1 + kappa_i) v_long,i / R) and the drive
    torque T_m per rear wheel.  The yaw rate is r = V / R_path: the velocity is tangent to the circle
    of the CG.  Equations (7): eq. 8 and 9 with du/dt = dv/dt = 0, i.e. F_x = -M r v and F_y = M r u;
    eq. 10 with dr/dt = 0 (zero yaw moment); eq. 28-31 with d omega_i/dt = 0 (applied torque = F_xi R).
    """

    def __init__(self, car):
        self.car = car
        bd, ae, wh, dl = car.body, car.aero, car.wheels, car.driveline
        self.m, self.g = bd.mass_kg, bd.gravity_ms2
        self.a, self.b, self.h = bd.cg_to_front_axle_m, bd.cg_to_rear_axle_m, bd.cg_height_m
        self.wf, self.wr = bd.half_track_front_m, bd.half_track_rear_m
        self.q_drag = 0.5 * ae.drag_coefficient * ae.air_density_kgm3 * ae.frontal_area_m2     # eq. 42
        self.q_lift = 0.5 * ae.lift_coefficient * ae.air_density_kgm3 * ae.frontal_area_m2     # eq. 41
        self.a_aero = ae.aero_centre_from_front_axle_m
        self.c_rr = ae.rolling_resistance_coeff
        self.d_front = car.load_transfer.lateral_transfer_front_share
        self.r_wheel, self.eps = wh.wheel_radius_m, wh.tyre_slip_epsilon
        self.kd_front, self.kd_rear = dl.diff_damping_front_nms, dl.diff_damping_rear_nms
        self.eta = dl.powertrain_efficiency
        # Wheels 1 front-left, 2 front-right, 3 rear-right, 4 rear-left (fig. 3): (x, y) from the CG.
        self.pos = ((self.a, self.wf), (self.a, -self.wf), (-self.b, -self.wr), (-self.b, self.wr))
        self.tyres = (car.tyre_front, car.tyre_front, car.tyre_rear, car.tyre_rear)

    # ---- pieces -------------------------------------------------------------------------------
    def loads(self, fx_inertial, fy_inertial, u):
        """Normal loads from eq. 37-40 (h restored in eq. 38, ERRATA), in closed form.

        Axles from eq. 37 and 39, the lateral transfer Delta = F_z,outer - F_z,inner of the axles from
        eq. 38 and its front share D from eq. 40: Delta_f = D Delta, Delta_r = (1 - D) Delta with
        w_f Delta_f + w_r Delta_r = h F_y.  F_x, F_y: the body's inertial forces M a (= the total force).
        """
        downforce = self.q_lift * u * u
        total = self.m * self.g + downforce                                        # eq. 37
        rear = (self.a * total + self.h * fx_inertial + (self.a_aero - self.a) * downforce) / (self.a + self.b)
        front = total - rear                                                       # eq. 39
        delta = self.h * fy_inertial / (self.wf * self.d_front + self.wr * (1.0 - self.d_front))
        df, dr = self.d_front * delta, (1.0 - self.d_front) * delta                # eq. 38, 40
        # A left turn (F_y > 0) loads the right-hand wheels 2 and 3.
        return [0.5 * (front - df), 0.5 * (front + df), 0.5 * (rear + dr), 0.5 * (rear - dr)]

    def tyre(self, tyre, kappa, alpha, fz):
        """(F_x, F_y) in the wheel frame: eq. 13-16 with the load-dependent peaks of eq. 21-24 and the
        friction of eq. 25-26 (epsilon inside every root, ERRATA)."""
        def peak(v1, v2):
            return (fz - tyre.fz_ref1_n) * (v2 - v1) / (tyre.fz_ref2_n - tyre.fz_ref1_n) + v1
        kn = kappa / peak(tyre.kappa_max1, tyre.kappa_max2)
        an = alpha / peak(math.radians(tyre.alpha_max1_deg), math.radians(tyre.alpha_max2_deg))
        rho = ca.sqrt(kn * kn + an * an + self.eps)
        mu_x = peak(tyre.mu_x_max1, tyre.mu_x_max2) * ca.sin(
            tyre.shape_x * ca.atan(math.pi / (2.0 * math.atan(tyre.shape_x)) * rho))
        mu_y = peak(tyre.mu_y_max1, tyre.mu_y_max2) * ca.sin(
            tyre.shape_y * ca.atan(math.pi / (2.0 * math.atan(tyre.shape_y)) * rho))
        return mu_x * fz * kn / rho, mu_y * fz * an / rho

    def state(self, z, radius_m):
        """Every quantity of the steady state z = (V, beta, delta, kappa_1..4, T_m) on radius R."""
        speed, beta, steer = z[0], z[1], z[2]
        kappa, t_motor = [z[3], z[4], z[5], z[6]], z[7]
        u, v = speed * ca.cos(beta), speed * ca.sin(beta)
        r = speed / radius_m
        fx_in, fy_in = -self.m * r * v, self.m * r * u          # M (du/dt - r v), M (dv/dt + r u)
        fz = self.loads(fx_in, fy_in, u)
        out = {"u": u, "v": v, "yaw_rate": r, "fz": fz, "fx": [], "fy": [], "omega": [], "v_long": [],
               "v_lat": [], "alpha": []}
        fxb = fyb = mz = 0.0
        for i, ((x, y), tyre) in enumerate(zip(self.pos, self.tyres, strict=True)):
            d = steer if i < 2 else 0.0
            vx, vy = u - r * y, v + r * x                        # wheel-centre velocity, body axes
            v_long = ca.cos(d) * vx + ca.sin(d) * vy             # in the (steered) wheel frame
            v_lat = -ca.sin(d) * vx + ca.cos(d) * vy
            alpha = d - ca.atan(vy / vx)                         # eq. 17-20
            fx, fy = self.tyre(tyre, kappa[i], alpha, fz[i])
            bx, by = ca.cos(d) * fx - ca.sin(d) * fy, ca.sin(d) * fx + ca.cos(d) * fy
            fxb, fyb, mz = fxb + bx, fyb + by, mz + x * by - y * bx
            for key, val in (("fx", fx), ("fy", fy), ("omega", (1.0 + kappa[i]) * v_long / self.r_wheel),
                             ("v_long", v_long), ("v_lat", v_lat), ("alpha", alpha)):
                out[key].append(val)
        drag = self.q_drag * u * u                                # eq. 42
        rolling = self.c_rr * sum(fz)                             # C_rr x the normal load
        w = out["omega"]
        # Wheel torques (eq. 28-31): each wheel of a differential gets 0.5 k_d (omega_other - omega_own).
        torque = [0.5 * self.kd_front * (w[1] - w[0]), 0.5 * self.kd_front * (w[0] - w[1]),
                  t_motor + 0.5 * self.kd_rear * (w[3] - w[2]), t_motor + 0.5 * self.kd_rear * (w[2] - w[3])]
        weight = self.m * self.g
        residuals = [(fxb - drag - rolling - fx_in) / weight, (fyb - fy_in) / weight,
                     mz / (weight * (self.a + self.b))]
        residuals += [(torque[i] - out["fx"][i] * self.r_wheel) / (weight * self.r_wheel) for i in range(4)]
        p_shaft = t_motor * (w[2] + w[3])
        out.update({
            "residuals": residuals, "drag": drag, "rolling": rolling, "steer": steer, "kappa": kappa,
            "beta": beta, "torque_motor": t_motor, "power_shaft": p_shaft, "power_ress": p_shaft / self.eta,
            "power_drag": drag * u, "power_rolling": rolling * u,
            "power_slip": sum(out["fx"][i] * (self.r_wheel * w[i] - out["v_long"][i]) - out["fy"][i] * out["v_lat"][i]
                              for i in range(4)),
            "power_diff": 0.5 * self.kd_front * (w[0] - w[1]) ** 2 + 0.5 * self.kd_rear * (w[2] - w[3]) ** 2,
        })
        return out

    # ---- solves -------------------------------------------------------------------------------
    def solve(self, radius_m: float, speed_ms: float | None = None, power_ress_w: float | None = None,
              guess_speed_ms: float = 25.0) -> SteadyState:
        """The fastest steady state on radius R (no speed or power given), the steady state at a given
        speed, or the one whose RESS power is ``power_ress_w``."""
        z = ca.SX.sym("z", 8)
        scale = np.array([50.0, 0.05, 0.1, 0.02, 0.02, 0.02, 0.02, 500.0])
        st = self.state(z * scale, radius_m)
        g = list(st["residuals"])
        if power_ress_w is not None:
            g.append(st["power_ress"] / power_ress_w - 1.0)
        lbx = np.array([1.0, -0.5, -0.6, -1.0, -1.0, -1.0, -1.0, -3000.0]) / scale
        ubx = np.array([100.0, 0.5, 0.6, 1.0, 1.0, 1.0, 1.0, 3000.0]) / scale
        if speed_ms is not None:
            lbx[0] = ubx[0] = speed_ms / scale[0]
        cost = -z[0] if speed_ms is None and power_ress_w is None else 0.0 * z[0]
        nlp = {"x": z, "f": cost, "g": ca.vertcat(*g)}
        solver = ca.nlpsol("steady", "ipopt", nlp, {
            "print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.tol": 1e-12,
            "ipopt.constr_viol_tol": 1e-12, "ipopt.nlp_scaling_method": "none", "ipopt.max_iter": 500})
        v0 = guess_speed_ms if speed_ms is None else speed_ms
        x0 = np.array([v0, 0.0, (self.a + self.b) / radius_m, 0.0, 0.0, 0.01, 0.01, 200.0]) / scale
        res = solver(x0=x0, lbx=lbx, ubx=ubx, lbg=0.0, ubg=0.0)
        if solver.stats()["return_status"] != "Solve_Succeeded":
            raise RuntimeError(f"steady state not found: {solver.stats()['return_status']}")
        zopt = np.asarray(res["x"]).ravel() * scale
        values = _evaluate(self.state(ca.DM(zopt), radius_m))
        assert np.max(np.abs(values["residuals"])) < 1e-8, values["residuals"]
        return SteadyState(radius_m, float(zopt[0]), values)


def _evaluate(tree):
    if isinstance(tree, dict):
        return {k: _evaluate(v) for k, v in tree.items()}
    if isinstance(tree, list):
        return np.array([_evaluate(v) for v in tree])
    return float(tree)


def battery_current_a(car, power_w: float, soc: float) -> float:
    """Pack current for terminal power P: the root of P = U_oc I - R I^2 (U_oc, R of the pack from the
    car's battery table, linearly interpolated)."""
    table = car.battery_table
    u_oc = float(np.interp(soc, table["soc"], table["ocv_v"]))
    r = float(np.interp(soc, table["soc"], table["r_ohm"]))
    return (u_oc - math.sqrt(u_oc * u_oc - 4.0 * r * power_w)) / (2.0 * r)


# ---------------------------------------------------------------------------------------------------
# Fast checks of the reference itself (no lap solve).


def test_circle_track_is_a_pure_circle(tmp_path):
    t = load_track(write_circle(tmp_path))
    s = t.s_grid(0.25)
    assert t.length_m == pytest.approx(2 * math.pi * CIRCLE_RADIUS_M, rel=1e-12)
    np.testing.assert_allclose(t.curvature(s), 1.0 / CIRCLE_RADIUS_M, rtol=1e-9)
    np.testing.assert_allclose(t.curvature_rate(s), 0.0, atol=1e-9)
    np.testing.assert_allclose(t.w_left(s) + t.w_right(s), CIRCLE_WIDTH_M, atol=1e-12)
    x, y = t.xy(s)
    np.testing.assert_allclose(np.hypot(x, y - CIRCLE_RADIUS_M), CIRCLE_RADIUS_M, atol=1e-9)


def test_circle_generator_rejects_a_curvature_step_and_an_open_loop(tmp_path):
    from fe_strategy.errors import UserError

    head = CIRCLE_TOML.format(radius=CIRCLE_RADIUS_M, width=CIRCLE_WIDTH_M).split("[[analytic.segments]]")[0]

    def sidecar(name, *segments):
        path = tmp_path / f"{name}.toml"
        path.write_text(head + "".join(f"[[analytic.segments]]\n{seg}\n" for seg in segments))
        return path

    circle = 'kind = "corner"\nangle_deg = 360.0\nradius_m = 50.0\ntransition_m = 0.0'
    with pytest.raises(UserError, match="curvature jumps"):       # no ramps next to a straight
        load_track(sidecar("step", circle, 'kind = "straight"\nlength_m = 10.0'))
    ramped = 'kind = "corner"\nangle_deg = 360.0\nradius_m = 50.0\ntransition_m = 10.0'
    with pytest.raises(UserError, match="from the start"):        # no close = true, and it does not close
        load_track(sidecar("open", ramped, 'kind = "straight"\nlength_m = 10.0'))
    halves = [f'kind = "corner"\nangle_deg = {a}\nradius_m = 50.0\ntransition_m = 0.0' for a in (100.0, 260.0)]
    assert load_track(sidecar("halves", *halves)).length_m == pytest.approx(2 * math.pi * 50.0, rel=1e-12)


def test_steady_state_reference_conserves_energy_and_load():
    """The reference's own consistency: the shaft power equals the resistive powers (work-energy at
    steady state), the loads carry weight and downforce, and a slower steady state needs less power."""
    car = load_car("gen2")
    ref = SteadyCornering(car)
    fast = ref.solve(45.0)
    slow = ref.solve(45.0, speed_ms=0.9 * fast.speed_ms)
    for st in (fast, slow):
        resistive = st["power_drag"] + st["power_rolling"] + st["power_slip"] + st["power_diff"]
        assert st["power_shaft"] == pytest.approx(resistive, rel=1e-9)
        assert st["fz"].sum() == pytest.approx(car.body.mass_kg * car.body.gravity_ms2 + ref.q_lift * st["u"] ** 2,
                                               rel=1e-12)
        assert st["fx"][:2] == pytest.approx([0.0, 0.0], abs=1e-6)     # free-rolling fronts (Gen2)
    assert slow["power_shaft"] < fast["power_shaft"]
    # A plausible grip limit: about 1.6 g at R = 45 m (docs/cars.md: 1.55-1.64 g at 20-30 m/s).
    assert fast.speed_ms**2 / 45.0 / 9.81 == pytest.approx(1.6, abs=0.1)


# ---------------------------------------------------------------------------------------------------
# The OCP on the circle


@pytest.fixture(scope="module")
def circle_problem(tmp_path_factory):
    from fe_strategy.ocp.ipopt import SolverOptions
    from fe_strategy.ocp.mesh import Mesh
    from fe_strategy.ocp.problem import LapProblem

    track = load_track(write_circle(tmp_path_factory.mktemp("circle")))
    # CasADi's VM rather than compiled functions: this small NLP builds in seconds and compiles nothing.
    # IPOPT's tolerance 1e-9 instead of 1e-6: at 1e-6 the cost (lap / 100 s) is converged to 5e-7, and a
    # lap that weaves 3.5 mm inside the edge, 5 ppm faster than the steady one, already passes it
    # (measured 2026-12-16); the steady lap these tests compare with needs the tighter tolerance.
    return LapProblem(track, load_car("gen2"), Mesh(intervals=CIRCLE_INTERVALS),
                      options=SolverOptions(codegen=False, tol=1e-9))


@pytest.fixture(scope="module")
def circle_laps(circle_problem):
    from fe_strategy.ocp.conditions import LapConditions

    free = circle_problem.solve(LapConditions(power_limit_kw=200.0))
    assert free.stats.ok, free.stats.message
    limit_kw = POWER_SHARE * float(np.mean(free["power_ress"])) / 1e3
    limited = circle_problem.solve(LapConditions(power_limit_kw=limit_kw), warm_start=free)
    assert limited.stats.ok, limited.stats.message
    return {"free": free, "limited": limited, "limit_kw": limit_kw}


def _driven_radius(sol) -> float:
    """CG path radius 1/C - n, from the solution's lateral offset (constant on a steady lap)."""
    n = sol["n"]
    assert np.ptp(n) < 1e-3
    return CIRCLE_RADIUS_M - float(np.mean(n))


def _speed(sol) -> np.ndarray:
    return np.hypot(sol["u"], sol["v"])


@pytest.mark.slow
def test_free_circle_lap_is_steady_cornering_at_the_grip_limit(circle_problem, circle_laps):
    sol = circle_laps["free"]
    car = circle_problem.car
    # The fastest lap runs at the inside edge: at the grip limit V^2 = mu g R / (1 - mu C_l' R / M), so
    # the lap time 2 pi R / V grows with R below R ~ 280 m for this car.
    assert np.all(sol["n"] > CIRCLE_WIDTH_M / 2 - car.body.car_width_m / 2 - 1e-3)
    radius = _driven_radius(sol)
    speed = _speed(sol)
    assert np.ptp(speed) < 1e-3 * speed.mean()                      # steady
    # Power is not what limits this lap.
    assert np.max(sol["power_ress"]) < 0.5 * 200e3
    ref = SteadyCornering(car).solve(radius)
    # Measured: equal to 1e-8.  0.2 % (ten times tighter than issue 16 asks) still leaves room for solver
    # tolerances and catches, e.g., D = 0.6 instead of 0.5 (-1.2 % in speed), a CG 10 % higher (-0.7 %),
    # a front mu_y_max1 2 % higher (+0.8 %) or C_l 10 % higher (+0.4 %).
    assert sol.lap_time_s == pytest.approx(ref.lap_time_s, rel=2e-3)
    assert speed.mean() == pytest.approx(ref.speed_ms, rel=2e-3)


@pytest.mark.slow
def test_power_limited_circle_energy_is_the_resistive_work(circle_problem, circle_laps):
    sol, limit_w = circle_laps["limited"], circle_laps["limit_kw"] * 1e3
    car = circle_problem.car
    radius = _driven_radius(sol)
    speed = _speed(sol)
    assert np.ptp(speed) < 1e-3 * speed.mean()
    np.testing.assert_allclose(sol["power_ress"], limit_w, rtol=1e-3)     # the limit binds everywhere
    ref = SteadyCornering(car)
    at_speed = ref.solve(radius, speed_ms=float(speed.mean()))
    resistive = at_speed["power_drag"] + at_speed["power_rolling"] + at_speed["power_slip"] + at_speed["power_diff"]
    # Tyre slip is most of the loss on a circle: the reference must include it.
    assert at_speed["power_slip"] > 0.3 * resistive
    energy_ref_j = resistive / car.driveline.powertrain_efficiency * sol.lap_time_s
    # Measured: equal to 4e-6.  0.1 % catches a missing rolling resistance (8 % of the power), a drag
    # 10 % off (3 %) or a tyre-slip term 1 % off (0.6 %); the differential's 23 W (0.08 %) is below it.
    assert sol["energy_j"][-1] == pytest.approx(energy_ref_j, rel=1e-3)
    # The speed at which the resistive power equals the limit, and its lap time (measured: 1e-6).
    at_limit = ref.solve(radius, power_ress_w=limit_w, guess_speed_ms=float(speed.mean()))
    assert speed.mean() == pytest.approx(at_limit.speed_ms, rel=1e-3)
    assert sol.lap_time_s == pytest.approx(at_limit.lap_time_s, rel=1e-3)
    # Battery losses are not RESS energy: the charge drawn (SOC drop) is the current of the terminal power
    # P = U_oc I - R I^2, so U_oc x charge = RESS energy + I^2 R t.
    soc0 = sol["soc"][0]
    drop = soc0 - sol["soc"][-1]
    current = battery_current_a(car, limit_w, soc0 - 0.5 * drop)
    capacity_as = car.battery.cells_parallel * car.battery.cell_capacity_ah * 3600.0
    # Measured: equal to 2e-5; without the I^2 R loss (I = P / U_oc) the charge would be 0.69 % less.
    assert drop * capacity_as == pytest.approx(current * sol.lap_time_s, rel=1e-3)


# ---------------------------------------------------------------------------------------------------
# Re-integration of the collocated lap (test_circuit, coarse mesh)
#
# The lap is driven under a 30 km/h speed cap over the whole lap, which keeps every tyre well below its
# friction peak (lateral acceleration at most 0.99 g, on the inside line of the 12 m hairpin; combined
# slip at most 0.53 of the peak's 0.756).  On the racing lap about one interval in ten, where a tyre
# runs past its friction peak or braking starts inside a long interval, is not an ODE solution to any
# useful accuracy (re-integrated, the car spins: the p95 of v is 6-11 scaled units, 12-22 m/s), so a
# p95 bound there cannot tell a correct transcription from a broken one.  docs/testing.md has the
# distributions and the experiment behind the bounds below.

VERIFY_INTERVALS = 40
VERIFY_CAP_KMH = 30.0
# 95th percentile of the end-of-interval error per dynamic state, scaled units (u in 50 m/s, n in 5 m,
# xi in 0.2 rad, v in 2 m/s, yaw rate in 1 rad/s, a wheel in 50 m/s / R, dT in 1 K, SOC in 0.05,
# energy in 5 MJ): about three times the measured p95 (docs/testing.md).  n and xi are set by the
# curvature ramps inside the coarse intervals (the NLP sees C at three points of a 15-60 m interval),
# the others by the collocation of the speed, slip and battery dynamics.
P95_BOUNDS = {
    "n": 0.25, "xi": 0.4, "u": 4e-4, "v": 2.5e-3, "yaw_rate": 2e-3,
    "omega1": 4e-4, "omega2": 4e-4, "omega3": 4e-4, "omega4": 4e-4,
    "dt_batt": 1.5e-6, "dsoc": 5e-6, "energy": 1e-5,
}


def _p95(checks) -> dict[str, float]:
    return {name: float(np.percentile([c["errors"][name] for c in checks], 95)) for name in checks[0]["errors"]}


@pytest.fixture(scope="module")
def capped_lap():
    from fe_strategy.ocp.conditions import LapConditions, Phase
    from fe_strategy.ocp.mesh import Mesh
    from fe_strategy.ocp.problem import LapProblem

    track = load_track("test_circuit")
    phases = [Phase(0.0, track.length_m, speed_cap_kmh=VERIFY_CAP_KMH, name="speed cap")]
    problem = LapProblem(track, load_car("gen2"), Mesh(intervals=VERIFY_INTERVALS), phases=phases)
    sol = problem.solve(LapConditions(power_limit_kw=200.0))
    assert sol.stats.ok, sol.stats.message
    return problem, sol


@pytest.mark.slow
def test_reintegrated_lap_closes_at_the_95th_percentile(capped_lap):
    from fe_strategy.ocp.verify import integrate_intervals

    problem, sol = capped_lap
    assert np.max(sol["u"]) <= VERIFY_CAP_KMH / 3.6 + 1e-6
    # Every tyre below its friction peak: eq. 25 peaks where Q atan(k rho) = pi / 2, k = pi / (2 atan Q).
    q = problem.car.tyre_front.shape_x
    peak = math.tan(math.pi / (2 * q)) * 2 * math.atan(q) / math.pi
    assert np.max(sol["combined_slip"]) < 0.8 * peak
    checks = integrate_intervals(problem, sol, list(range(problem.grid.n_intervals)))
    assert all(c["success"] for c in checks)
    p95 = _p95(checks)
    assert set(p95) == set(P95_BOUNDS)
    over = {name: value for name, value in p95.items() if value > P95_BOUNDS[name]}
    assert not over, f"95th percentiles above their bounds: {over}"


@pytest.mark.slow
def test_reintegration_bound_catches_a_sign_error(capped_lap, monkeypatch):
    """Negative control: re-integrate the same collocated lap with eq. 9 written with the wrong sign of
    the Coriolis term (dv/dt = +r u + F_y / M).  The bounds above must reject it."""
    import fe_strategy.model.body as body
    from fe_strategy.ocp.ipopt import SolverOptions
    from fe_strategy.ocp.problem import LapProblem
    from fe_strategy.ocp.verify import integrate_intervals

    problem, sol = capped_lap
    right = body.body_accelerations

    def wrong(car, u, v, yaw_rate, fx_total, fy_total, mz):
        du, dv, dr = right(car, u, v, yaw_rate, fx_total, fy_total, mz)
        return du, dv + 2.0 * yaw_rate * u, dr

    with monkeypatch.context() as patch:
        patch.setattr(body, "body_accelerations", wrong)
        broken = LapProblem(problem.track, problem.car, problem.mesh, phases=problem.phases,
                            options=SolverOptions(codegen=False))
        broken.transcription("full")          # the node functions are built here, with the wrong eq. 9
    checks = integrate_intervals(broken, sol, list(range(problem.grid.n_intervals)))
    p95 = _p95(checks)
    assert p95["v"] > 10 * P95_BOUNDS["v"]
    assert p95["u"] > 10 * P95_BOUNDS["u"]
