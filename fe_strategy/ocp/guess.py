"""Initial guesses: a quasi-steady speed profile, never zeros.

``quasi_steady_profile`` is the classic forward-backward integration of a point mass with the car's
tyre peaks (eq. 21-26 at the quasi-static loads), downforce (eq. 41), drag (eq. 42), rolling
resistance and the power and motor-torque limits.  ``quasi_static_guess`` turns it into every state
of the quasi-static lap problem (speed, yaw rate, steer, torques, loads from eq. 37-40, slips from
the tyres' small-slip stiffness).  The full 7-DOF guess is built from the quasi-static *solution*
(``full_guess_from_quasi_static``): wheel speeds rebuilt from its slips, R omega = (1 + kappa) v_wheel.
"""

from __future__ import annotations

import math

import numpy as np

from fe_strategy.data.cars import Car
from fe_strategy.model.body import aero_downforce, aero_drag, rolling_resistance
from fe_strategy.model.loads import loads_for_forces
from fe_strategy.model.powertrain import motor_wheel_speed_limit_rads, motor_wheel_torque_limit_nm
from fe_strategy.model.tyre import peak_parameter, shape_gain

MU_SHARE = 1.0    # peak friction at the static loads (the guess only needs to be close)
LINE_MARGIN_M = 0.5   # the racing-line guess keeps this inside the usable edges


def min_curvature_line(track, car: Car, ds_m: float = 2.0) -> dict[str, np.ndarray]:
    """A minimum-curvature racing line: the lateral offsets n(s) within the edges that minimise the
    squared second differences of the path's positions (a sparse bounded least-squares problem).

    Not the minimum-time line, but close to it in corners, which is where the centreline guess is
    furthest from the optimum (the car uses the whole width).  Returns s, n, path curvature and
    heading relative to the centreline (xi).
    """
    import casadi as ca
    from scipy.sparse import diags, vstack

    length = float(track.length_m)
    m = max(200, int(math.ceil(length / ds_m)))
    s = np.linspace(0.0, length, m, endpoint=False)
    h = length / m
    x, y = track.xy(s)
    psi = np.asarray(track.heading(s), dtype=float)
    nx, ny = -np.sin(psi), np.cos(psi)
    d2 = diags([np.ones(m - 1), -2.0 * np.ones(m), np.ones(m - 1), [1.0], [1.0]],
               [-1, 0, 1, m - 1, -(m - 1)], shape=(m, m), format="csr")
    a = vstack([d2 @ diags(nx), d2 @ diags(ny)]).tocoo()
    b = -np.concatenate([d2 @ x, d2 @ y])
    half_car = 0.5 * car.body.car_width_m + LINE_MARGIN_M
    lo = -np.asarray(track.w_right(s), dtype=float) + half_car
    hi = np.asarray(track.w_left(s), dtype=float) - half_car
    bad = lo >= hi
    lo[bad], hi[bad] = -1e-3, 1e-3
    # The banded least-squares problem as a sparse QP, solved by IPOPT (a fraction of a second).
    a_dm = ca.DM.triplet(a.row.tolist(), a.col.tolist(), a.data.tolist(), 2 * m, m)
    nv = ca.MX.sym("n", m)
    r = ca.mtimes(a_dm, nv) - b
    qp = ca.nlpsol("min_curvature_line", "ipopt", {"x": nv, "f": ca.dot(r, r)},
                   {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
                    "ipopt.hessian_constant": "yes", "ipopt.jac_c_constant": "yes", "ipopt.tol": 1e-10})
    sol = qp(x0=np.zeros(m), lbx=lo, ubx=hi)
    res = {"x": np.asarray(sol["x"]).ravel()}
    n = np.clip(res["x"], lo, hi)
    # Path geometry by periodic central differences.
    px, py = x + n * nx, y + n * ny
    dx = (np.roll(px, -1) - np.roll(px, 1)) / (2 * h)
    dy = (np.roll(py, -1) - np.roll(py, 1)) / (2 * h)
    ddx = (np.roll(px, -1) - 2 * px + np.roll(px, 1)) / (h * h)
    ddy = (np.roll(py, -1) - 2 * py + np.roll(py, 1)) / (h * h)
    speed = np.hypot(dx, dy)
    kappa_path = (dx * ddy - dy * ddx) / speed**3
    xi = np.unwrap(np.arctan2(dy, dx)) - psi
    xi = (xi + np.pi) % (2 * np.pi) - np.pi
    return {"s": s, "n": n, "curvature": kappa_path, "xi": xi, "ds_path_ds": speed}


def centreline(track, ds_m: float = 2.0) -> dict[str, np.ndarray]:
    """The centreline as a line of the same form as ``min_curvature_line``: n = 0, the track's curvature,
    heading along the centreline."""
    length = float(track.length_m)
    m = max(200, int(math.ceil(length / ds_m)))
    s = np.linspace(0.0, length, m, endpoint=False)
    return {"s": s, "n": np.zeros(m), "curvature": np.asarray(track.curvature(s), dtype=float), "xi": np.zeros(m),
            "ds_path_ds": np.ones(m)}


#: The lines a cold start may follow: the quasi-steady profile and every guess are built along it.
START_LINES = {"racing_line": min_curvature_line, "centreline": lambda track, car: centreline(track)}


def _static_peaks(car: Car) -> tuple[float, float, float]:
    """Peak lateral, rear longitudinal and mean longitudinal friction at the static loads."""
    a, b = car.body.cg_to_front_axle_m, car.body.cg_to_rear_axle_m
    w = car.body.mass_kg * car.body.gravity_ms2
    fz_f, fz_r = 0.5 * w * b / (a + b), 0.5 * w * a / (a + b)
    tf, tr = car.tyre_front, car.tyre_rear
    mu_yf = peak_parameter(fz_f, tf.mu_y_max1, tf.mu_y_max2, tf.fz_ref1_n, tf.fz_ref2_n)
    mu_yr = peak_parameter(fz_r, tr.mu_y_max1, tr.mu_y_max2, tr.fz_ref1_n, tr.fz_ref2_n)
    mu_xf = peak_parameter(fz_f, tf.mu_x_max1, tf.mu_x_max2, tf.fz_ref1_n, tf.fz_ref2_n)
    mu_xr = peak_parameter(fz_r, tr.mu_x_max1, tr.mu_x_max2, tr.fz_ref1_n, tr.fz_ref2_n)
    mu_y = min(mu_yf, mu_yr) * MU_SHARE
    return mu_y, mu_xr * MU_SHARE, 0.5 * (mu_xf + mu_xr) * MU_SHARE


def quasi_steady_profile(track, car: Car, power_limit_kw: float, ds_m: float = 2.0,
                         speed_cap_ms: np.ndarray | None = None, line: dict | None = None) -> dict[str, np.ndarray]:
    """Speed against distance by forward-backward integration (periodic lap), along the centreline
    or along a racing line (``line``: the output of ``min_curvature_line``, on its own s grid)."""
    length = float(track.length_m)
    if line is None:
        n = max(200, int(math.ceil(length / ds_m)))
        s = np.linspace(0.0, length, n, endpoint=False)
        curv_signed = np.asarray(track.curvature(s), dtype=float)
        stretch = np.ones(n)
    else:
        s = line["s"]
        n = len(s)
        curv_signed = line["curvature"]
        stretch = line["ds_path_ds"]
    ds_c = length / n
    curv = np.abs(curv_signed)
    m = car.body.mass_kg
    g = car.body.gravity_ms2
    mu_y, mu_x_rear, mu_x_mean = _static_peaks(car)
    k_aero = float(aero_downforce(car, 1.0)) / m          # downforce per unit u^2 per unit mass
    dl = car.driveline
    w_lim = motor_wheel_speed_limit_rads(dl.gear_ratio_rear, dl.motor_rear_max_speed_rpm)
    v_top = 0.97 * w_lim * car.wheels.wheel_radius_m
    t_wheel = motor_wheel_torque_limit_nm(dl.gear_ratio_rear, dl.motor_rear_max_torque_nm)
    f_motor = 2.0 * t_wheel / car.wheels.wheel_radius_m
    rear_share = car.body.cg_to_front_axle_m / car.wheelbase_m
    p_w = power_limit_kw * 1e3 * dl.powertrain_efficiency

    with np.errstate(divide="ignore", invalid="ignore"):
        denom = curv - mu_y * k_aero
        u_lat = np.where(denom > 1e-9, np.sqrt(mu_y * g / np.maximum(denom, 1e-12)), v_top)
    u_max = np.minimum(u_lat, v_top)
    if speed_cap_ms is not None:
        u_max = np.minimum(u_max, speed_cap_ms)

    def lat_use(u, i):
        ay = u * u * curv[i]
        ay_max = mu_y * (g + k_aero * u * u)
        return min(ay / ay_max, 1.0)

    def drive_accel(u, i):
        grip = math.sqrt(max(0.0, 1.0 - lat_use(u, i) ** 2))
        traction = mu_x_rear * (rear_share * m * g + 0.5 * m * k_aero * u * u) * grip
        force = min(traction, f_motor, p_w / max(u, 1.0))
        return (force - float(aero_drag(car, u)) - float(rolling_resistance(car, u))) / m

    def brake_decel(u, i):
        grip = math.sqrt(max(0.0, 1.0 - lat_use(u, i) ** 2))
        return mu_x_mean * (g + k_aero * u * u) * grip + (float(aero_drag(car, u))
                                                          + float(rolling_resistance(car, u))) / m

    start = int(np.argmin(u_max))   # begin both passes at the slowest point, where u = u_max holds
    order = np.roll(np.arange(n), -start)
    u_fwd = u_max.copy()
    for _ in range(2):
        for a_i, b_i in zip(order, np.roll(order, -1), strict=True):
            ds = ds_c * stretch[a_i]
            u_next = math.sqrt(max(u_fwd[a_i] ** 2 + 2.0 * drive_accel(u_fwd[a_i], a_i) * ds, 1.0))
            u_fwd[b_i] = min(u_max[b_i], u_next)
    u = u_fwd.copy()
    rev = order[::-1]
    for _ in range(2):
        for a_i, b_i in zip(rev, np.roll(rev, -1), strict=True):
            ds = ds_c * stretch[b_i]
            u_prev = math.sqrt(max(u[a_i] ** 2 + 2.0 * brake_decel(u[a_i], a_i) * ds, 1.0))
            u[b_i] = min(u[b_i], u_prev)
    u = np.maximum(u, 5.0)
    ax = np.gradient(0.5 * u * u, ds_c) / stretch
    return {"s": s, "u": u, "ax": ax, "ay": u * u * curv_signed, "path_curvature": curv_signed}


def _small_slip_stiffness(car: Car, fz: np.ndarray, front: bool) -> np.ndarray:
    """dF_x / dkappa at zero slip: mu_max Q k F_z / kappa_max (eq. 13, 21-25 linearised)."""
    t = car.tyre_front if front else car.tyre_rear
    mu = peak_parameter(fz, t.mu_x_max1, t.mu_x_max2, t.fz_ref1_n, t.fz_ref2_n)
    kmax = peak_parameter(fz, t.kappa_max1, t.kappa_max2, t.fz_ref1_n, t.fz_ref2_n)
    return mu * t.shape_x * shape_gain(t.shape_x) * fz / kmax


def quasi_static_guess(track, car: Car, s_nodes: np.ndarray, power_limit_kw: float,
                       speed_cap_ms: np.ndarray | None = None, line_name: str = "racing_line") -> dict[str, np.ndarray]:
    """Every variable of the quasi-static lap problem at the nodes, unscaled, by name, along a line of
    ``START_LINES`` (the minimum-curvature racing line by default)."""
    line = START_LINES[line_name](track, car)
    prof = quasi_steady_profile(track, car, power_limit_kw, line=line)
    period = float(track.length_m)
    u = np.interp(s_nodes, prof["s"], prof["u"], period=period)
    ax = np.interp(s_nodes, prof["s"], prof["ax"], period=period)
    if speed_cap_ms is not None:
        u = np.minimum(u, speed_cap_ms)
    curv = np.interp(s_nodes, line["s"], line["curvature"], period=period)   # the path's curvature
    n_line = np.interp(s_nodes, line["s"], line["n"], period=period)
    xi_line = np.interp(s_nodes, line["s"], line["xi"], period=period)
    stretch = np.interp(s_nodes, line["s"], line["ds_path_ds"], period=period)
    m = car.body.mass_kg
    r_w = car.wheels.wheel_radius_m
    resist = np.array([float(aero_drag(car, ui) + rolling_resistance(car, ui)) for ui in u])
    force = m * ax + resist                      # tyre force needed along the path
    t_motor = np.where(force > 0, 0.5 * force * r_w, 0.0)
    t_brake = np.where(force < 0, 0.5 * force * r_w, 0.0)
    yaw = u * curv
    steer = np.clip(car.wheelbase_m * curv * 1.1, -0.4, 0.4)
    fz = np.array([loads_for_forces(car, m * ax[i], m * u[i] ** 2 * curv[i], u[i]) for i in range(len(u))])
    fz = np.maximum(fz, 200.0)
    kb = car.driveline.brake_bias_front
    fx = np.stack([kb * t_brake / r_w, kb * t_brake / r_w,
                   (t_motor + (1 - kb) * t_brake) / r_w, (t_motor + (1 - kb) * t_brake) / r_w], axis=1)
    kappa = np.empty_like(fx)
    for i in range(4):
        stiff = _small_slip_stiffness(car, fz[:, i], front=i < 2)
        kmax = (car.tyre_front if i < 2 else car.tyre_rear).kappa_max2
        kappa[:, i] = np.clip(fx[:, i] / stiff, -0.6 * kmax, 0.6 * kmax)
    sf = stretch / u
    dt = np.diff(s_nodes) * 0.5 * (sf[1:] + sf[:-1])
    time = np.concatenate([[0.0], np.cumsum(dt)])
    p_ress = 2.0 * t_motor * u / r_w
    denergy = np.diff(s_nodes) * 0.5 * ((p_ress * sf)[1:] + (p_ress * sf)[:-1])
    energy = np.concatenate([[0.0], np.cumsum(denergy)])
    zeros = np.zeros_like(u)
    out = {
        "n": n_line, "xi": xi_line, "u": u, "v": zeros, "yaw_rate": yaw,
        "dt_batt": zeros, "dsoc": zeros, "energy": energy, "time": time,  # time: for reference only
        "steer": steer, "torque_drive": np.maximum(t_motor, 0.0), "torque_regen": np.minimum(t_motor, 0.0),
        "torque_brake": t_brake,
    }
    for i in range(4):
        out[f"fz{i + 1}"] = fz[:, i]
        out[f"kappa{i + 1}"] = kappa[:, i]
    for name in ("steer", "torque_drive", "torque_regen", "torque_brake"):
        out[f"{name}_rate"] = np.gradient(out[name], s_nodes)
    return out
