"""The lap optimal control problem on the analytic test circuit at a coarse mesh (issue 4).

One LapProblem is built for the module and re-solved for every condition (the NLP is never rebuilt);
each test asserts physics of the solution: integrals that close, constraints that hold, and results
that move the right way when an input moves.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from fe_strategy.data.cars import load_car
from fe_strategy.data.track import load_track
from fe_strategy.model import battery
from fe_strategy.model.battery import thermal_mass_jk
from fe_strategy.model.powertrain import motor_wheel_torque_limit_nm
from fe_strategy.model.vehicle import VehicleModel, default_params
from fe_strategy.ocp.conditions import LapConditions, Phase
from fe_strategy.ocp.ipopt import SolverOptions
from fe_strategy.ocp.mesh import Mesh
from fe_strategy.ocp.problem import LapProblem
from fe_strategy.ocp.solution import Stage
from fe_strategy.ocp.transcription import OVERLAP_PENALTY
from fe_strategy.ocp.verify import integrate_intervals

pytestmark = pytest.mark.slow

POWER_KW = 200.0


@pytest.fixture(scope="module")
def problem():
    return LapProblem(load_track("test_circuit"), load_car("gen2"), Mesh(intervals=40))


@pytest.fixture(scope="module")
def laps(problem):
    """Solutions by name, solved once: cold, then warm-started along a chain of conditions.

    The lap OCP is non-convex and a cold start can end in a local optimum (on this circuit's hairpin
    a lightly loaded front wheel locks); the free lap is therefore also re-solved from its capped
    neighbour, as a sweep does, and the better of the two is the reference.
    """
    cold = problem.solve(LapConditions(power_limit_kw=POWER_KW))
    builds_after_first = problem.builds
    out = {"cold": cold}
    e_cold = cold.energy_kwh
    out["cap90"] = problem.solve(LapConditions(power_limit_kw=POWER_KW, energy_cap_kwh=0.9 * e_cold), warm_start=cold)
    resolved = problem.solve(LapConditions(power_limit_kw=POWER_KW), warm_start=out["cap90"])
    out["free"] = min((cold, resolved), key=lambda sol: sol.lap_time_s if sol.stats.ok else np.inf)
    free = out["free"]
    e_free, dt_free = free.energy_kwh, free.delta_t_k
    chain = {
        "cap80": (LapConditions(power_limit_kw=POWER_KW, energy_cap_kwh=0.8 * e_cold), "cap90"),
        "soc50": (LapConditions(power_limit_kw=POWER_KW, soc0=0.5, t_batt0_c=35.0), "free"),
        "power250": (LapConditions(power_limit_kw=250.0), "free"),
        "dtcap": (LapConditions(power_limit_kw=POWER_KW, delta_t_cap_k=0.6 * dt_free), "free"),
        "dtcap_soc30": (LapConditions(power_limit_kw=POWER_KW, delta_t_cap_k=0.6 * dt_free, soc0=0.3), "dtcap"),
    }
    for name, (cond, start) in chain.items():
        out[name] = problem.solve(cond, warm_start=out[start])
    out["_builds_first"] = builds_after_first
    out["_e_cold"] = e_cold
    assert e_free > 0.9 * e_cold
    return out


def _ok(sol):
    assert sol.stats.ok, f"{sol.stats.status}: {sol.stats.ipopt_status} ({sol.stats.message})"


def test_cold_start_converges_and_reports_statistics(problem, laps):
    free = laps["cold"]
    _ok(free)
    st = free.stats
    assert st.iterations > 0 and st.n_variables > 1000 and st.n_constraints > 1000
    # Every cold start runs the guess stage (quasi-static wheels), and the start of the fastest guess lap the
    # full car (decisions.md, "Multi-start ranked by the guess stage"); a full stage that converged with the
    # pedals overlapping is re-solved from itself at ten times the weight (decisions.md, "Pedal overlap"),
    # which a floating-point path may or may not need.
    starts = problem.options.cold_starts
    assert problem.options.full_stage_starts == 1
    homotopy = [s for s in st.stages if s.stage != Stage.OVERLAP_PENALTY]
    assert [s.stage for s in homotopy] == ["quasi_static"] * len(starts) + ["full"]
    assert [s.start for s in homotopy[:-1]] == list(starts)
    guess_laps = {s["line"]: s["guess_lap_time_s"] for s in st.starts}
    assert homotopy[-1].start == min(guess_laps, key=guess_laps.get)
    for before, stage in zip(st.stages, st.stages[1:], strict=False):
        if stage.stage == Stage.OVERLAP_PENALTY:
            assert before.stage == Stage.FULL and stage.start == before.start
    assert st.time_in_functions_s > 0 and st.time_in_solver_s > 0
    # A 1.47 km circuit with 200 kW: a lap of tens of seconds at a sensible mean speed.
    mean_speed = free["s"][-1] / free.lap_time_s
    assert 20.0 < mean_speed < 60.0
    # A local optimum, if any, is close: within 2 % of the lap re-solved from its capped neighbour.
    assert free.lap_time_s <= 1.02 * laps["free"].lap_time_s


def test_nlp_is_built_once_across_a_sweep_of_conditions(problem, laps):
    # quasi-static + full after the cold solve, + the warm-start variant: nothing rebuilt after that.
    assert laps["_builds_first"] == 2
    assert problem.builds == 3
    before = problem.builds
    problem.solve(LapConditions(power_limit_kw=POWER_KW, energy_cap_kwh=0.85 * laps["_e_cold"]),
                  warm_start=laps["cap90"])
    assert problem.builds == before


def _periodic(s, values):
    """Periodic cubic spline through a node channel (the lap closes: the last node is the first)."""
    values = np.asarray(values, dtype=float).copy()
    values[-1] = values[0]
    return CubicSpline(s, values, bc_type="periodic")


def lap_time_along_the_path(track, channels, points=40001):
    """The time the car takes along the path it drives at the speed it drives it: the integral of
    |dr| / |V|, with r from the track and the lateral offset n (not from S_f) and |V| = sqrt(u^2 + v^2),
    on a fine resampling (splines of the node values)."""
    s = channels["s"]
    fine = np.linspace(0.0, s[-1], points)
    x, y = track.to_xy(fine, _periodic(s, channels["n"])(fine))
    speed = _periodic(s, np.hypot(channels["u"], channels["v"]))(fine)
    return float(np.sum(np.hypot(np.diff(x), np.diff(y)) / (0.5 * (speed[1:] + speed[:-1]))))


def _antiderivative(car, curve):
    """SOC grid and the running integral over SOC of a battery curve (fine trapezoid of the spline)."""
    soc = np.linspace(-0.05, 1.05, 110001)
    values = curve(car, soc)
    return soc, np.concatenate([[0.0], np.cumsum(0.5 * (values[1:] + values[:-1]) * np.diff(soc))])


def chemical_energy_j(car, channels):
    """Open-circuit energy the pack gave up over the lap: Q times the integral of U_oc(SOC) dSOC between the
    SOC at the start and at the end (coulomb counting: I dt = -Q dSOC), from the SOC states alone."""
    soc, f = _antiderivative(car, battery.open_circuit_voltage)
    charge_c = 3600.0 * battery.pack_capacity_ah(car)
    return charge_c * float(np.interp(channels["soc"][0], soc, f) - np.interp(channels["soc"][-1], soc, f))


def reversible_heat_j(car, channels):
    """The integral of Q_2 = s I T dU_oc/dT over the lap (s the car's reversible_heat_sign, eq. 46), as -s Q times
    the integral of T dU_oc/dT(SOC) dSOC along the SOC path (I dt = -Q dSOC), node to node: no time quadrature."""
    soc, f = _antiderivative(car, battery.entropic_coefficient)
    t_k = channels["t_batt_c"] + 273.15
    rise = np.diff(np.interp(channels["soc"], soc, f))
    sign = -car.battery.reversible_heat_sign
    return sign * 3600.0 * battery.pack_capacity_ah(car) * float(np.sum(0.5 * (t_k[1:] + t_k[:-1]) * rise))


@pytest.mark.parametrize("name", ["free", "cap90", "cap80", "soc50", "power250", "dtcap", "dtcap_soc30"])
def test_integrals_close(problem, laps, name):
    """The lap time, energy and temperature rise against integrals that use neither the collocation
    quadrature nor the state they check.  Each tolerance is a few times the largest agreement measured over
    these laps and below what the trapezoid rule on the same nodes gives instead of the Radau weights (0.3 %
    to 0.45 % on t_f, 1.5e-4 to 1.5e-3 on the energy balance, 4e-4 to 2e-2 on the temperature rise)."""
    sol = laps[name]
    _ok(sol)
    c = sol.channels
    car = problem.car
    # Lap time t_f = integral of S_f ds (eq. 4-5) is the time along the car's path at its speed (agrees to
    # 3.6e-4).
    assert sol.lap_time_s == pytest.approx(lap_time_along_the_path(problem.track, c), rel=1e-3)
    # The pack's energy balance: the open-circuit energy released (from the SOC states and U_oc(SOC)) is the
    # net RESS energy (the energy state) plus the Joule heat I^2 R (agrees to 4.5e-6).
    released_j = chemical_energy_j(car, c)
    joule_j = sol.integrate_t(c["q_irr"])
    assert c["energy_j"][-1] + joule_j == pytest.approx(released_j, rel=3e-5)
    # The heat balance (eq. 43): the temperature rise is the Joule heat (from the energy balance), the
    # reversible heat (along the SOC path) less the cooling (smooth: a spline in time) over the thermal mass
    # (agrees to 5e-5).
    cooling_j = CubicSpline(c["t"], c["q_cool"]).integrate(0.0, c["t"][-1])
    heat_j = (released_j - c["energy_j"][-1]) + reversible_heat_j(car, c) - cooling_j
    assert sol.delta_t_k == pytest.approx(heat_j / thermal_mass_jk(car), rel=2e-4)


@pytest.mark.parametrize("name", ["free", "cap90", "cap80", "dtcap", "power250"])
def test_constraints_hold(problem, laps, name):
    sol = laps[name]
    _ok(sol)
    c = sol.channels
    car = problem.car
    cond = sol.conditions
    half_car = 0.5 * car.body.car_width_m
    tol_m = 1e-4
    assert np.all(c["n"] <= c["track_w_left"] - half_car + tol_m)
    assert np.all(c["n"] >= -c["track_w_right"] + half_car - tol_m)
    p_lim = cond["power_limit_kw"] * 1e3
    assert c["power_ress"][1:].max() <= p_lim * (1 + 1e-5)
    assert c["power_motor_rear"][1:].min() >= -car.driveline.regen_rear_max_kw * 1e3 * (1 + 1e-5)
    if cond["energy_cap_kwh"] is not None:
        assert sol.energy_kwh <= cond["energy_cap_kwh"] * (1 + 1e-6)
    if cond["delta_t_cap_k"] is not None:
        assert sol.delta_t_k <= cond["delta_t_cap_k"] + 1e-6
    # No pedal overlap (eq. 32-33): where the drive torque is on, no brake pedal and no paddle.
    t_max = motor_wheel_torque_limit_nm(car.driveline.gear_ratio_rear, car.driveline.motor_rear_max_torque_nm)
    assert c["pedal_overlap"].max() <= (1e-2 * t_max) ** 2
    # Flying lap: vehicle states periodic.
    for ch in ("u", "v", "yaw_rate", "n", "xi", "steer"):
        assert c[ch][-1] == pytest.approx(c[ch][0], abs=1e-6)


# The lap's mechanical losses other than the friction brakes, from the model at the nodes (model.vehicle).
ROAD_LOSSES = ("power_drag", "power_rolling", "power_tyre_slip", "power_diff")


def road_losses_and_kinetic_energy_kwh(car, sol) -> tuple[float, float]:
    """(drag + rolling + tyre-slip + differential losses, the rise of the kinetic energy) over the lap, kWh:
    the model's loss powers and d(KE)/dt (from its state derivatives) at the stored node states, inputs and
    loads, integrated with the lap's quadrature."""
    c = sol.channels
    model = VehicleModel(car)
    x = np.vstack([c["u"], c["v"], c["yaw_rate"], c["wheel_speed"].T, c["t_batt_c"] + 273.15, c["soc"]])
    inp = np.vstack([c["steer"], c["torque_drive"] + c["torque_regen"], c["torque_brake"]])
    n = x.shape[1]
    args = (x, inp, c["normal_load"].T, np.tile(np.asarray(default_params(car))[:, None], (1, n)))
    out = dict(zip(model.outputs.name_out(), model.outputs.map(n)(*args), strict=True))
    xdot = np.asarray(model.ode.map(n)(*args)[0])
    b, w = car.body, car.wheels
    inertia = [w.wheel_inertia_front_kgm2] * 2 + [w.wheel_inertia_rear_kgm2] * 2
    ke_rate = (b.mass_kg * (x[0] * xdot[0] + x[1] * xdot[1]) + b.yaw_inertia_kgm2 * x[2] * xdot[2]
               + sum(inertia[i] * x[3 + i] * xdot[3 + i] for i in range(4)))
    road = sum(sol.integrate_t(np.asarray(out[name]).ravel()) for name in ROAD_LOSSES)
    return road / 3.6e6, sol.integrate_t(ke_rate) / 3.6e6


@pytest.mark.parametrize("name", ["free", "cap80", "power250", "dtcap"])
def test_braking_energy_splits_by_axle_and_the_lap_energy_balance_closes(problem, laps, name):
    """Gen2 regenerates only at the rear.  The motor's net shaft work (Gen2's RESS power is its shaft power:
    propel_kwh - regen_kwh) is the friction brakes' energy, the road losses and the kinetic energy's rise:
    node by node, so to rounding with the lap's quadrature; over a closed lap the kinetic energy comes back to
    its start, so its integrated rise is zero within the collocation's accuracy.  Measured on these laps:
    0.08 % to 0.76 % of the drive energy (2.3 % on a gen3-paper lap on this mesh), from the quadrature of
    d(KE)/dt over intervals up to 100 m long; the bound is 2 %."""
    sol = laps[name]
    _ok(sol)
    car = problem.car
    assert car.driveline.powertrain_efficiency == 1.0 and not car.has_front_motor
    assert sol.regen_front_kwh == 0.0
    # The two axles' shares are integrals of parts of the same power: they add up to rounding.
    assert sol.regen_rear_kwh == pytest.approx(sol.regen_kwh, rel=1e-12)
    assert sol.regen_kwh > 0.1 and sol.friction_brake_kwh > 0.05
    assert sol["power_friction_brake"].min() >= -1e-6          # friction torque never drives a wheel
    road_kwh, kinetic_kwh = road_losses_and_kinetic_energy_kwh(car, sol)
    work_kwh = sol.propel_kwh - sol.regen_kwh
    assert work_kwh - sol.friction_brake_kwh - road_kwh == pytest.approx(kinetic_kwh, abs=1e-8 * sol.propel_kwh)
    assert abs(kinetic_kwh) < 2e-2 * sol.propel_kwh


def test_tighter_energy_cap_is_slower_with_more_lift_and_coast(laps):
    free, cap90, cap80 = laps["free"], laps["cap90"], laps["cap80"]
    assert free.lap_time_s < cap90.lap_time_s < cap80.lap_time_s
    assert free.lift_and_coast_m() < cap90.lift_and_coast_m() < cap80.lift_and_coast_m()
    # Both caps bind.
    assert cap80.energy_kwh == pytest.approx(0.8 * laps["_e_cold"], rel=1e-4)
    assert cap90.energy_kwh == pytest.approx(0.9 * laps["_e_cold"], rel=1e-4)


def test_more_power_is_faster(laps):
    assert laps["power250"].lap_time_s < laps["free"].lap_time_s - 0.05


def test_without_thermal_cap_the_lap_does_not_depend_on_soc_or_temperature(laps):
    free, other = laps["free"], laps["soc50"]
    assert other.lap_time_s == pytest.approx(free.lap_time_s, rel=5e-4)
    # ... but the battery does.  At half charge the open-circuit voltage is lower (R(SOC) is not higher
    # there), so the same RESS power takes more current and makes more Joule heat I^2 R: by the quasi-static
    # ratio (U_oc,full / U_oc,half)^2 R_half / R_full of the lap means, within 5 % (the R I^2 term of the
    # current is larger at the lower voltage).
    assert other["soc"][0] == pytest.approx(0.5)
    assert other["t_batt_c"][0] == pytest.approx(35.0)
    assert other.energy_kwh == pytest.approx(free.energy_kwh, rel=1e-3)
    joule_free, joule_half = (sol.integrate_t(sol["q_irr"]) for sol in (free, other))
    expected = (free["ocv"].mean() / other["ocv"].mean()) ** 2 * other["resistance"].mean() / free["resistance"].mean()
    assert joule_half / joule_free == pytest.approx(expected, rel=0.05)
    assert joule_half > 1.1 * joule_free
    # From the warmer start (35 degC in 25 degC air) the cooling carries more heat away.
    assert other.integrate_t(other["q_cool"]) > 5 * free.integrate_t(free["q_cool"])


def test_binding_thermal_cap_slows_the_lap_and_depends_on_soc(laps):
    free, dtcap, low_soc = laps["free"], laps["dtcap"], laps["dtcap_soc30"]
    assert dtcap.delta_t_k == pytest.approx(0.6 * free.delta_t_k, rel=1e-3)
    assert dtcap.lap_time_s > free.lap_time_s
    # Low SOC: a lower open-circuit voltage, more current per kW and so more heat per kWh used; the same
    # cap (binding in both) then allows less energy and costs more time.
    assert low_soc.delta_t_k == pytest.approx(dtcap.delta_t_k, rel=1e-3)

    def heat_per_kwh(sol):
        return sol.integrate_t(sol["q_irr"] + sol["q_rev"]) / sol.energy_kwh

    assert heat_per_kwh(low_soc) > heat_per_kwh(dtcap)
    assert low_soc.energy_kwh < dtcap.energy_kwh
    assert low_soc.lap_time_s > dtcap.lap_time_s * (1 + 1e-3)


def test_collocated_trajectory_against_an_independent_implicit_integration(problem, laps):
    sol = laps["free"]
    _ok(sol)
    grid = problem.grid
    d = grid.degree
    omega = sol["wheel_speed"]
    # Intervals with every wheel turning: at a locked wheel (omega at its bound 0) the brake torque is
    # the static friction the NLP chose, which an ODE with the pedal torque does not reproduce.
    turning = [k for k in range(grid.n_intervals) if omega[k * d:k * d + d + 1].min() > 1.0]
    assert len(turning) > grid.n_intervals // 2
    checks = integrate_intervals(problem, sol, turning)
    assert all(c["success"] for c in checks)

    def worst(states):
        """Per interval, the largest end-state error among ``states`` (scaled units of ocp.variables)."""
        return np.array([max(c["errors"][n] for n in states) for c in checks])

    # Each bound is about 3 times what the collocated lap measures here, and fails when the re-integration
    # uses a car with one parameter changed (measured on this lap, the same intervals).
    # Longitudinal speed (scale 50 m/s): median 0.015 m/s, three intervals in four 0.13 m/s.  Mass +5 % gives
    # 0.13 / 0.32 m/s, drag +20 % 0.19 / 0.56 m/s, the front axle 9 cm further from the centre of gravity
    # 0.07 / 0.29 m/s.
    u = worst(["u"])
    assert np.median(u) < 1e-3 and np.percentile(u, 75) < 5e-3
    # The battery states integrate slowly varying heat and power: the median interval closes to 2.8e-5
    # (28 microkelvin, 140 J, 1.4e-6 of SOC).  A 5 % lower powertrain efficiency gives 1.3e-3, a 20 % larger
    # battery thermal mass 1.6e-3.
    assert np.median(worst(["dt_batt", "dsoc", "energy"])) < 2e-4
    # The lateral states of a car driven at the limit are sensitive (an open-loop re-integration drifts),
    # and this analytic circuit's curvature jumps inside intervals at 40 intervals: their median interval
    # closes to 0.067 scaled (0.13 m/s of lateral speed, 0.34 m of offset), a bound that only a grosser error
    # fails (the front axle 9 cm further out: 0.16).
    assert np.median(worst(["n", "xi", "v", "yaw_rate"])) < 0.1


def test_impossible_energy_cap_is_reported_infeasible_without_a_result(problem):
    sol = problem.solve(LapConditions(power_limit_kw=POWER_KW, energy_cap_kwh=0.005))
    assert not sol.stats.ok
    assert sol.stats.status == "infeasible"
    assert "rolling-resistance and drag work" in sol.stats.message
    assert sol.channels == {}


def test_contradicting_speed_cap_and_lap_time_are_infeasible():
    track = load_track("test_circuit")
    yellow = Phase(0.0, 0.5 * track.length_m, speed_cap_kmh=60.0, name="yellow flag")
    pb = LapProblem(track, load_car("gen2"), Mesh(intervals=40), phases=[yellow])
    # Half the lap at 60 km/h alone takes 0.5 L / 16.7 m/s; require less than that.
    t_required = 0.8 * 0.5 * track.length_m / (60.0 / 3.6)
    sol = pb.solve(LapConditions(power_limit_kw=POWER_KW, lap_time_max_s=t_required))
    assert sol.stats.status == "infeasible" and "speed caps" in sol.stats.message
    assert pb.builds == 0     # decided before any NLP was built


def test_a_solve_that_stops_early_is_failed_not_a_result():
    pb = LapProblem(load_track("test_circuit"), load_car("gen2"), Mesh(intervals=40),
                    options=SolverOptions(max_iter=3))
    sol = pb.solve(LapConditions(power_limit_kw=POWER_KW))
    assert sol.stats.status == "failed" and not sol.stats.ok
    assert sol.stats.ipopt_status == "Maximum_Iterations_Exceeded"
    assert "iteration limit" in sol.stats.message


def test_without_cold_fallback_a_declined_warm_start_is_failed_at_once(problem, laps):
    """A re-solve that only asks "does this start lead somewhere better" (the runner's boundary polish)
    gets the warm start's own verdict: a start from another power limit is declined, nothing is solved."""
    before = problem.builds
    sol = problem.solve(LapConditions(power_limit_kw=250.0, energy_cap_kwh=0.9 * laps["_e_cold"]),
                        warm_start=laps["cap90"], cold_fallback=False)
    assert sol.stats.status == "failed" and "declined" in sol.stats.message
    assert sol.stats.iterations == 0 and sol.channels == {} and problem.builds == before
    # The same start where it applies converges as a warm start (no quasi-static stage).
    warm = problem.solve(LapConditions(power_limit_kw=POWER_KW, energy_cap_kwh=0.88 * laps["_e_cold"]),
                         warm_start=laps["cap90"], cold_fallback=False)
    _ok(warm)
    assert [s.stage for s in warm.stats.stages][0] == "full-warm"
    assert "quasi_static" not in [s.stage for s in warm.stats.stages]


def test_warm_solves_low_overlap_weight_finds_the_same_overlap_free_lap(problem, laps):
    """Warm solves use a smaller pedal-overlap penalty weight than cold ones (less negative curvature
    for IPOPT).  The penalty is exact: from a warm lap, re-solving at the full weight must not move it,
    and the warm lap itself has no pedal overlap (drive and brake torques never together)."""
    cond = LapConditions(power_limit_kw=POWER_KW, energy_cap_kwh=0.85 * laps["_e_cold"])
    assert problem.options.warm_overlap_penalty < OVERLAP_PENALTY
    warm = problem.solve(cond, warm_start=laps["cap80"], cold_fallback=False)
    _ok(warm)
    dl = problem.car.driveline
    t_max = motor_wheel_torque_limit_nm(dl.gear_ratio_rear, dl.motor_rear_max_torque_nm)
    assert warm.channels["pedal_overlap"].max() <= (1e-2 * t_max) ** 2
    weight = problem.options.warm_overlap_penalty
    problem.options.warm_overlap_penalty = OVERLAP_PENALTY
    try:
        full = problem.solve(cond, warm_start=warm, cold_fallback=False)
    finally:
        problem.options.warm_overlap_penalty = weight
    _ok(full)
    assert abs(full.lap_time_s - warm.lap_time_s) <= 1e-4 * warm.lap_time_s


def test_a_warm_lap_that_overlaps_the_pedals_is_re_solved_at_the_full_weight(problem, laps):
    """Without the overlap penalty the warm lap drives and brakes together (eq. 32-33 forbid it); the
    warm solve then repeats from that lap at the full weight, not the cold homotopy, and finds the
    lap a full-weight warm solve finds."""
    cond = LapConditions(power_limit_kw=POWER_KW, energy_cap_kwh=0.85 * laps["_e_cold"])
    weight = problem.options.warm_overlap_penalty
    try:
        problem.options.warm_overlap_penalty = 0.0
        repaired = problem.solve(cond, warm_start=laps["cap80"], cold_fallback=False)
        problem.options.warm_overlap_penalty = OVERLAP_PENALTY
        direct = problem.solve(cond, warm_start=laps["cap80"], cold_fallback=False)
    finally:
        problem.options.warm_overlap_penalty = weight
    _ok(repaired)
    _ok(direct)
    stages = repaired.stats.stages
    assert [s.stage for s in stages] == ["full-warm", "full-warm-penalty"]
    assert stages[0].rejected == "pedal overlap" and stages[1].rejected is None
    assert [s.stage for s in direct.stats.stages] == ["full-warm"]
    # Two paths to the same physics: neighbouring local optima, measured 1.3e-4 apart.
    assert abs(repaired.lap_time_s - direct.lap_time_s) <= 1e-3 * direct.lap_time_s
