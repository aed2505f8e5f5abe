"""Shared test set-up: the ``slow`` marker and a fake LapProblem for the study-runner tests.

``FakeLapProblem`` has LapProblem's constructor and ``solve(conditions, warm_start)`` and returns a
synthetic but physically consistent ``LapSolution`` in well under a second: a quasi-steady-state lap
(corner speed limits from the friction circle with downforce, power-limited acceleration, braking)
with lift-and-coast before braking zones, torques and RESS powers from the longitudinal force balance,
and a lumped battery model.  Time, energy and temperature are integrated with the solution's own
quadrature weights, so ``lap_time_s``, ``energy_kwh = propel_kwh - regen_kwh`` and the channel ends agree
exactly, as they do for a real solve.  Energy and temperature caps are met by lowering the power used
(slower laps); a cap that cannot be met, or ``lap_time_max_s`` below the lap time, is ``infeasible``.

It is a module-level class so that spawned worker processes (``--workers 2``) can unpickle it.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import threading

import numpy as np
import pytest

from fe_strategy.model import parameters as model_parameters
from fe_strategy.ocp.conditions import CONDITION_INFO
from fe_strategy.ocp.solution import LapSolution, SolveStats


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: a real optimal-control solve (deselect with -m 'not slow')")


def assert_one_line_exit_2(code: int, stderr: str, *words: str) -> str:
    """A bad input's contract: exit code 2 and one line on stderr that holds every one of ``words``."""
    assert code == 2, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert all(word in lines[0] for word in words), lines[0]
    return lines[0]


def pytest_collection_modifyitems(config, items):
    """The files with real solves first, each file's tests kept together and in order: with `make test`'s two
    processes (one file at a time each) the long files start early and the short ones fill the end."""
    slow_files = {item.path for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.path not in slow_files)


G = 9.81


def _passes(s, v_limit, accel, decel):
    """Forward (acceleration) and backward (braking) passes of a closed lap, started at the slowest point."""
    n = len(s)
    start = int(np.argmin(v_limit))
    order = np.roll(np.arange(n), -start)
    ds = np.diff(s)
    ds_all = np.concatenate([ds, [ds[-1]]])  # spacing after each node (the lap closes on itself)
    v = v_limit[order].copy()
    step = ds_all[order]
    for k in range(1, n):
        v[k] = min(v[k], np.sqrt(v[k - 1] ** 2 + 2 * accel(v[k - 1], order[k - 1]) * step[k - 1]))
    fwd = v.copy()
    for k in range(n - 2, -1, -1):
        v[k] = min(v[k], np.sqrt(v[k + 1] ** 2 + 2 * decel(v[k + 1]) * step[k]))
    out = np.empty(n)
    out[order] = v
    braking = np.empty(n, dtype=bool)
    braking[order] = v < fwd - 1e-9
    return out, braking


def synthetic_solution(track, car, mesh, conditions, phases=(), power_scale=1.0):
    conditions = conditions.resolve(car)
    car = conditions.car(car)           # the case's model parameters (mass, friction, aero, ...) in the car
    K, d = mesh.intervals, mesh.degree
    length = float(track.length_m)
    edges = np.linspace(0.0, length, K + 1)
    s = np.concatenate([[0.0], (edges[:-1, None] + np.diff(edges)[:, None] * np.arange(1, d + 1) / d).ravel()])
    w = np.diff(s)                      # weights of nodes 1..N-1 (rectangle rule from the right)
    n_nodes = len(s)
    curv = np.asarray(track.curvature(s), dtype=float)
    body, aero = car.body, car.aero
    m, radius = body.mass_kg, car.wheels.wheel_radius_m
    eta = car.driveline.powertrain_efficiency
    mu = 0.5 * (car.tyre_rear.mu_y_max1 + car.tyre_rear.mu_x_max1)
    q_drag = 0.5 * aero.air_density_kgm3 * aero.drag_coefficient * aero.frontal_area_m2
    q_lift = 0.5 * aero.air_density_kgm3 * max(aero.lift_coefficient, 0.0) * aero.frontal_area_m2
    p_lim = np.full(n_nodes, conditions.power_limit_kw * 1e3)
    v_cap = np.full(n_nodes, 80.0)
    for ph in phases:
        mask = (s >= ph.s_start_m) & (s < ph.s_end_m)
        if ph.power_limit_kw is not None:
            p_lim[mask] = ph.power_limit_kw * 1e3
        if ph.speed_cap_kmh is not None:
            v_cap[mask] = np.minimum(v_cap[mask], ph.speed_cap_kmh / 3.6)
    p_use = p_lim * power_scale
    # A wider track straightens the line: the curvature driven shrinks with the offset of both edges.
    half_width = 0.5 * np.asarray(track.w_left(s) + track.w_right(s), dtype=float) - 0.5 * body.car_width_m
    curv_line = curv * half_width / np.maximum(half_width + conditions.width_offset_m, 0.1)
    denom = np.maximum(m * np.abs(curv_line) - mu * q_lift, 1e-6)
    v_limit = np.minimum(np.sqrt(mu * m * G / denom), v_cap)

    def accel(v, i):
        grip = mu * (G + q_lift * v * v / m)
        return max(min(eta * p_use[i] / (m * max(v, 1.0)), grip) - q_drag * v * v / m, 0.0)

    def decel(v):
        return mu * (G + q_lift * v * v / m) + q_drag * v * v / m

    v, braking = _passes(s, v_limit, accel, decel)
    # Lift and coast: the car lifts before each braking zone and rolls on drag and the regen paddle; more
    # of it when the power used is cut (an energy or temperature cap).
    coast = np.zeros(n_nodes, dtype=bool)
    coast_m = 10.0 + 150.0 * (1.0 - power_scale)
    starts = np.flatnonzero(braking & ~np.roll(braking, 1))
    for b in starts:
        j = b - 1
        while j >= 0 and s[b] - s[j] < coast_m:
            a_coast = q_drag * v[j + 1] ** 2 / m + 1.5
            vc = np.sqrt(v[j + 1] ** 2 + 2 * a_coast * (s[j + 1] - s[j]))
            if vc >= v[j]:
                break
            v[j] = vc
            coast[j] = True
            j -= 1
    sf = 1.0 / v
    dvds = np.gradient(v, s)
    ax = v * dvds
    ay = v * v * curv
    fx = m * ax + q_drag * v * v + aero.rolling_resistance_coeff * m * G
    drive = ~coast & (fx > 0)
    p_drive_mech = np.where(drive, np.minimum(fx * v, eta * p_use), 0.0)
    torque_drive = np.where(drive, p_drive_mech / v * radius, 0.0)
    f_brake = np.where(drive, 0.0, np.maximum(-fx, 0.0))
    regen_max = car.driveline.regen_rear_max_kw * 1e3
    share = np.where(coast, 1.0, car.driveline.regen_share)
    p_regen_mech = np.minimum(share * f_brake * v, regen_max)
    torque_regen = -p_regen_mech / v * radius
    torque_brake = -np.maximum(f_brake * radius + torque_regen, 0.0)
    torque_brake = np.where(coast, 0.0, torque_brake)
    p_drive_ress = p_drive_mech / eta
    p_regen_ress = p_regen_mech * eta
    p_ress = p_drive_ress - p_regen_ress

    def cumulative(values):
        return np.concatenate([[0.0], np.cumsum(w * values[1:])])

    t = cumulative(sf)
    energy = cumulative(p_ress * sf)
    cap_j = car.battery.usable_energy_kwh * 3.6e6
    soc = conditions.soc0 - energy / cap_j
    ocv = 800.0 + 150.0 * np.clip(soc, 0.0, 1.0)
    current = p_ress / ocv
    r_ohm = 0.08 * conditions.resistance_scale * (1.0 + 0.5 * (1.0 - np.clip(soc, 0.0, 1.0)))
    q_irr = current**2 * r_ohm
    dudt = -0.03 if conditions.soc0 > 0.7 or conditions.soc0 < 0.2 else 0.03
    heat_cap = (car.battery.battery_mass_kg * car.battery.battery_cp_jkgk
                + car.battery.coolant_mass_kg * car.battery.coolant_cp_jkgk)
    cooling = conditions.cooling_scale if conditions.cooling_scale is not None else car.cooling.cooling_scale
    h_a = 8.0 * cooling * car.cooling.battery_area_m2
    t_batt = np.empty(n_nodes)
    q_rev = np.empty(n_nodes)
    q_cool = np.empty(n_nodes)
    t_batt[0] = conditions.t_batt0_c
    for k in range(n_nodes):
        q_rev[k] = current[k] * (t_batt[k] + 273.15) * dudt
        q_cool[k] = h_a * (t_batt[k] - conditions.t_ambient_c)
        if k + 1 < n_nodes:
            t_batt[k + 1] = t_batt[k] + w[k] * sf[k + 1] * (q_irr[k] + q_rev[k] - q_cool[k]) / heat_cap

    w_left = np.asarray(track.w_left(s), dtype=float)
    w_right = np.asarray(track.w_right(s), dtype=float)
    n = np.tanh(curv * 40.0) * 0.6 * np.where(curv > 0, w_left - 1.0, w_right - 1.0)
    x, y = track.to_xy(s, n)
    fz = (m * G + q_lift * v * v) / 4.0
    transfer = m * ax * body.cg_height_m / (2 * (body.cg_to_front_axle_m + body.cg_to_rear_axle_m))
    lateral = m * ay * body.cg_height_m / (4 * body.half_track_rear_m)
    normal_load = np.column_stack([fz - transfer - lateral, fz - transfer + lateral,
                                   fz + transfer - lateral, fz + transfer + lateral])
    wheels = np.column_stack([v / radius] * 4)
    combined = np.column_stack([np.hypot(ax, ay) / (mu * G)] * 4) * 0.8
    ch = {
        "s": s, "t": t, "x": np.asarray(x), "y": np.asarray(y), "n": n, "xi": np.zeros(n_nodes),
        "u": v, "v": 0.01 * ay, "yaw_rate": v * curv, "wheel_speed": wheels,
        "steer": curv * (body.cg_to_front_axle_m + body.cg_to_rear_axle_m),
        "torque_drive": torque_drive, "torque_regen": torque_regen, "torque_brake": torque_brake,
        "normal_load": normal_load, "power_ress": p_ress, "power_drive": p_drive_mech, "power_regen": p_regen_mech,
        "current": current, "q_irr": q_irr, "q_rev": q_rev, "q_cool": q_cool, "t_batt_c": t_batt, "soc": soc,
        "energy_j": energy, "track_w_left": w_left, "track_w_right": w_right,
        "curvature": curv, "sf": sf, "kappa": np.column_stack([0.02 * ax / G] * 4),
        "alpha": np.column_stack([0.03 * ay / G] * 4), "fx": np.column_stack([fx / 4] * 4),
        "fy": np.column_stack([m * ay / 4] * 4), "combined_slip": combined,
        "regen_rear": torque_regen, "regen_front": np.zeros(n_nodes),
        "friction_rear": 0.4 * torque_brake, "friction_front": 0.6 * torque_brake,
        "power_motor_rear": p_drive_mech - p_regen_mech, "power_motor_front": np.zeros(n_nodes),
        "power_drive_ress": p_drive_ress, "power_regen_ress": p_regen_ress,
        "power_friction_brake": np.maximum(f_brake * v - p_regen_mech, 0.0), "power_ress_max": p_lim,
        "ocv": ocv, "resistance": r_ohm, "ax": ax, "ay": ay,
        "steer_rate": np.gradient(curv, s), "torque_drive_rate": np.gradient(torque_drive, s),
        "torque_regen_rate": np.gradient(torque_regen, s), "pedal_overlap": np.zeros_like(s),
        "torque_brake_rate": np.gradient(torque_brake, s),
    }
    return ch, w


class FakeLapProblem:
    """LapProblem's interface, synthetic solutions (see the module docstring).

    Class-level knobs (reset by the ``fake_problem`` fixture):
    ``calls``: one (conditions, warm_start conditions or None) per solve; ``builds``: constructions;
    ``interrupt_at``: raise KeyboardInterrupt at that solve call (1-based, over all instances);
    ``fail_when``: function of the conditions returning None or (status, message[, IPOPT status]) to report
    instead; ``raise_when``: function of the conditions, True to raise RuntimeError from solve;
    ``local_optima`` (or the environment variable FE_FAKE_LOCAL_OPTIMA, "1" or "CAP:SLOWDOWN" for a
    larger cold slowdown below an energy cap): make the result depend on the start, as the real OCP's
    does: a cold solve lands ``cold_slowdown`` slower and every warm-started solve ``step_slowdown``
    slower than its start, so a lap's time records its chain.
    """

    calls: list = []
    builds: int = 0
    interrupt_at: int | None = None
    fail_when = None
    raise_when = None
    local_optima: bool = False
    cold_slowdown: float = 2e-3
    step_slowdown: float = 1e-3

    def __init__(self, track, car, mesh=None, phases=None, options=None):
        from fe_strategy.ocp.mesh import Mesh

        self.track, self.car = track, car
        self.mesh = mesh or Mesh()
        self.phases = list(phases or [])
        type(self).builds += 1

    def solve(self, conditions, warm_start=None, cold_fallback=True, any_power_limit=False):
        cls = type(self)
        cls.calls.append((conditions, None if warm_start is None else warm_start.conditions))
        if cls.interrupt_at is not None and len(cls.calls) >= cls.interrupt_at:
            raise KeyboardInterrupt
        if cls.raise_when is not None and cls.raise_when(conditions):
            raise RuntimeError("synthetic solver crash")
        status, ipopt, message = "optimal", "Solve_Succeeded", "IPOPT converged to the requested tolerance"
        scale = 1.0
        ch, w = synthetic_solution(self.track, self.car, self.mesh, conditions, self.phases, scale)
        sol = self._make(conditions, ch, w, status, ipopt, message, warm_start, scale)

        def violates(solution):
            return ((conditions.energy_cap_kwh is not None and solution.energy_kwh > conditions.energy_cap_kwh)
                    or (conditions.delta_t_cap_k is not None and solution.delta_t_k > conditions.delta_t_cap_k))

        if violates(sol):
            lo, hi = 0.05, 1.0
            ch_lo, w_lo = synthetic_solution(self.track, self.car, self.mesh, conditions, self.phases, lo)
            if violates(self._make(conditions, ch_lo, w_lo, status, ipopt, message, warm_start)):
                return self._make(conditions, ch_lo, w_lo, "infeasible", "Infeasible_Problem_Detected",
                                  "IPOPT detected local infeasibility: the limits cannot all be met", warm_start)
            for _ in range(30):
                mid = 0.5 * (lo + hi)
                ch_m, w_m = synthetic_solution(self.track, self.car, self.mesh, conditions, self.phases, mid)
                if violates(self._make(conditions, ch_m, w_m, status, ipopt, message, warm_start)):
                    hi = mid
                else:
                    lo = mid
            ch, w = synthetic_solution(self.track, self.car, self.mesh, conditions, self.phases, lo)
            sol = self._make(conditions, ch, w, status, ipopt, message, warm_start, lo)
        if conditions.lap_time_max_s is not None and sol.lap_time_s > conditions.lap_time_max_s:
            return self._make(conditions, ch, w, "infeasible", "Infeasible_Problem_Detected",
                              "IPOPT detected local infeasibility: the lap time cannot be met", warm_start)
        if cls.fail_when is not None:
            verdict = cls.fail_when(conditions)
            if verdict:
                ipopt = verdict[2] if len(verdict) > 2 else "Maximum_Iterations_Exceeded"
                return self._make(conditions, ch, w, verdict[0], ipopt, verdict[1], warm_start)
        if os.environ.get("FE_FAKE_FEASIBLE_START") and _feasible_start(warm_start, conditions) \
                and warm_start.lap_time_s < sol.lap_time_s:
            # A local solver started at a lap that meets these limits ends no slower than that lap (the
            # real OCP's behaviour the feasibility-inclusion rule relies on).
            sol = LapSolution(stats=sol.stats, channels=dict(warm_start.channels), conditions=sol.conditions,
                              quadrature_weights_m=warm_start.quadrature_weights_m, primal=warm_start.primal,
                              duals=warm_start.duals, sensitivity=dict(warm_start.sensitivity))
        return sol

    def _sensitivity(self, conditions, power_scale) -> dict[str, float]:
        """Central differences of the synthetic lap time at the power scale used, for the model parameters
        and the power limit (exact for a lap without a binding cap; a binding cap's slope is not modelled)."""
        base = conditions.resolve(self.car)
        out = {}
        for name in (*model_parameters.NAMES, "width_offset_m", "power_limit_kw"):
            value = getattr(base, name)
            step = 1e-4 * max(abs(value), 1.0)
            laps = []
            high = CONDITION_INFO[name].high   # one-sided at the top of the range (an efficiency or a share of 1)
            for sign in (1.0, -1.0):
                moved = value + sign * step
                changed = dataclasses.replace(base, **{name: moved if high is None else min(moved, high)})
                ch, w = synthetic_solution(self.track, self.car, self.mesh, changed, self.phases, power_scale)
                laps.append((float(ch["t"][-1]), getattr(changed, name)))
            out[name] = (laps[0][0] - laps[1][0]) / (laps[0][1] - laps[1][1])
        # The synthetic lap has no paddle: its bound never binds.
        return {**out, "energy_cap_kwh": 0.0, "delta_t_cap_k": 0.0, "resistance_scale": 0.0, "cooling_scale": 0.0,
                "paddle_torque_share": 0.0}

    def _make(self, conditions, ch, w, status, ipopt, message, warm_start, power_scale=None):
        n_nodes = len(ch["s"])
        offset = 0.0
        knob = os.environ.get("FE_FAKE_LOCAL_OPTIMA", "")  # the environment reaches spawned workers too
        if type(self).local_optima or knob:
            cold = type(self).cold_slowdown
            if ":" in knob:  # "CAP:SLOWDOWN": cold solves below that energy cap land this much slower
                below, slow = (float(x) for x in knob.split(":"))
                if conditions.energy_cap_kwh is not None and conditions.energy_cap_kwh < below:
                    cold = slow
            # The offset rides in the primal vector, as a real start's solution would in its NLP vectors.
            step = float(os.environ.get("FE_FAKE_STEP_SLOWDOWN", type(self).step_slowdown))
            offset = (cold if warm_start is None or warm_start.primal is None
                      else float(warm_start.primal[0]) + step)
            ch = {**ch, "t": np.asarray(ch["t"]) * (1.0 + offset)}
        stats = SolveStats(status=status, ipopt_status=ipopt, message=message,
                           iterations=35 if warm_start is not None else 300, solve_time_s=0.01,
                           time_in_functions_s=0.004, time_in_solver_s=0.006, n_variables=22 * n_nodes,
                           n_constraints=25 * n_nodes, stages=[{"stage": "fake", "iterations": 1}])
        ok = status in ("optimal", "acceptable")
        sensitivity = self._sensitivity(conditions, power_scale) if ok and power_scale is not None else {}
        return LapSolution(stats=stats, channels=ch, conditions=dataclasses.asdict(conditions),
                           quadrature_weights_m=w, primal=np.array([offset, 0.0, 0.0]),
                           duals=(np.zeros(3), np.zeros(3)), sensitivity=sensitivity)


def _feasible_start(start, conditions) -> bool:
    """Whether a solved lap meets ``conditions``' limits (so it is a feasible start for them)."""
    if start is None or not start.stats.ok or not start.channels:
        return False
    c = conditions
    before = start.conditions.get("power_limit_kw")
    return ((c.energy_cap_kwh is None or start.energy_kwh <= c.energy_cap_kwh + 1e-9)
            and (c.delta_t_cap_k is None or start.delta_t_k <= c.delta_t_cap_k + 1e-9)
            and (c.lap_time_max_s is None or start.lap_time_s <= c.lap_time_max_s)
            and (before is None or before <= c.power_limit_kw + 1e-9))


@pytest.fixture
def fake_problem(monkeypatch):
    """FakeLapProblem with fresh counters, injected as the runner's default problem factory."""
    import fe_strategy.study.runner as runner

    monkeypatch.setattr(FakeLapProblem, "calls", [])
    monkeypatch.setattr(FakeLapProblem, "builds", 0)
    monkeypatch.setattr(FakeLapProblem, "interrupt_at", None)
    monkeypatch.setattr(FakeLapProblem, "fail_when", None)
    monkeypatch.setattr(FakeLapProblem, "raise_when", None)
    monkeypatch.setattr(FakeLapProblem, "local_optima", False)
    monkeypatch.setattr(runner, "PROBLEM_FACTORY", FakeLapProblem)
    return FakeLapProblem


# ---------------------------------------------------------------------------------------------------
# CLI and study-file helpers of the study-runner tests


@pytest.fixture
def cli(capsys):
    """Run `fe-strategy ARGS...` in-process (solve/show/plot/export registered); returns (code, out, err)."""
    import fe_strategy.cli.solve  # noqa: F401  (registers the commands until the lead adds the import)
    from fe_strategy.cli import main

    def run(*argv):
        try:
            main([str(a) for a in argv])
            code = 0
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
        out, err = capsys.readouterr()
        return code, out, err

    return run


STUDY_HEAD = """\
name = "{name}"
track = "test_circuit"
car = "gen2"
[mesh]
intervals = {intervals}
"""


@pytest.fixture
def write_study(tmp_path):
    """write_study(body, name="t", intervals=20) -> path of a study TOML on test_circuit (small mesh)."""

    def write(body: str = "", name: str = "t", intervals: int = 20, filename: str | None = None):
        path = tmp_path / (filename or f"{name}.toml")
        path.write_text(STUDY_HEAD.format(name=name, intervals=intervals) + body)
        return path

    return write


def dying_chain(job):
    """A chain function whose worker process dies after one event (parallel backend tests)."""
    import os

    yield ("started", "x", None)
    os._exit(3)


def echo_chain(job):
    """A chain function that yields its job's items (parallel backend tests)."""
    yield from job


def pid_chain(job):
    """A chain function that yields (its worker's process id, the job) (parallel backend tests)."""
    import os

    yield (os.getpid(), job)


def raising_chain(job):
    """A chain function that raises outside any case after one event (parallel backend tests)."""
    yield ("started", "x", None)
    raise RuntimeError("broken chain")


def gated_chain(job):
    """A chain function that yields ("waiting", name), waits until the file ``gate`` exists, then appends
    ``name`` to the file ``log`` (the order in which a pool ran its jobs) and yields it (parallel backend
    tests)."""
    import time
    from pathlib import Path

    name, gate, log = job
    yield ("waiting", name)
    while gate is not None and not Path(gate).exists():
        time.sleep(0.01)
    with open(log, "a") as f:
        f.write(name + "\n")
    yield name


def terminate_after_first_case(code: str, args, cwd, timeout_s: float = 600.0):
    """Run ``python -c code args...``; send SIGTERM (what a scheduler or CI sends at its time limit) once
    stderr reports the first finished case.  Returns (exit code, stdout, stderr, whether it was sent)."""
    proc = subprocess.Popen([sys.executable, "-c", code, *map(str, args)], cwd=cwd, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    watchdog = threading.Timer(timeout_s, proc.kill)  # a run that hangs fails the test rather than hanging it
    watchdog.start()
    sent, head = False, []
    try:
        for line in proc.stderr:
            head.append(line)
            if " optimal: lap " in line:  # the reporter's line for a finished case
                proc.send_signal(signal.SIGTERM)
                sent = True
                break
        out, err = proc.communicate()
    finally:
        watchdog.cancel()
    return proc.returncode, out, "".join(head) + err, sent
