"""Fast guards of the lap NLP's physics, evaluated without a solve (issue 16; docs/testing.md, "Mutation check").

The NLP is built on a coarse mesh and evaluated with CasADi's virtual machine (no compile, no IPOPT run):
the energy state's derivative against the RESS power in drive and in regeneration, the periodicity rows
of the constraint function on a lap that does not close, and where the energy and temperature caps bound
the trajectory.
"""

from __future__ import annotations

import numpy as np
import pytest

from fe_strategy.data.cars import load_car
from fe_strategy.data.track import load_track
from fe_strategy.ocp.conditions import KWH_J, LapConditions
from fe_strategy.ocp.ipopt import SolverOptions
from fe_strategy.ocp.mesh import Mesh
from fe_strategy.ocp.problem import LapProblem

# What a lap changes, rather than repeats: the battery's temperature rise, SOC change and energy used.
LAP_CHANGES = ("dt_batt", "dsoc", "energy")


@pytest.fixture(scope="module")
def problem():
    return LapProblem(load_track("test_circuit"), load_car("gen2"), Mesh(intervals=8),
                      options=SolverOptions(codegen=False))


@pytest.fixture(scope="module")
def full(problem):
    return problem.transcription("full")


@pytest.fixture(scope="module")
def conditions(problem):
    return LapConditions().resolve(problem.car)


def _straight_line_state(car, nf, speed=40.0, drive=0.0, regen=0.0, brake=0.0):
    """Scaled (state, loads) of the car on a straight at ``speed``, wheels rolling free, with the given pedals."""
    radius = car.wheels.wheel_radius_m
    x = {n: 0.0 for n in nf.state_names}
    x.update({"u": speed, "torque_drive": drive, "torque_regen": regen, "torque_brake": brake})
    for i in range(1, 5):
        x[f"omega{i}"] = speed / radius
    weight = car.body.mass_kg * car.body.gravity_ms2 / 4.0
    xu = np.array([x[n] for n in nf.state_names])
    zu = np.full(len(nf.alg_names), weight)
    return xu, zu


@pytest.mark.parametrize("pedal", ["drive", "regen-paddle", "brake-pedal"])
def test_energy_state_follows_the_signed_ress_power(problem, full, conditions, pedal):
    """d(energy)/ds = S_f P_RESS: positive while driving, negative while regenerating (paddle or the pedal's
    regenerative share), opposite in sign to dSOC/ds, and the same size either way."""
    car, nf = problem.car, full.node_functions
    torque = {"drive": {"drive": 300.0}, "regen-paddle": {"regen": -300.0}, "brake-pedal": {"brake": -800.0}}[pedal]
    xu, zu = _straight_line_state(car, nf, **torque)
    p = conditions.params(car)
    dxs, _, sf, _ = nf.rhs(xu / nf.x_scale, np.zeros(len(nf.w_scale)), zu / nf.z_scale, p, 0.0)
    deriv = dict(zip(nf.state_names, np.asarray(dxs).ravel() * nf.x_scale, strict=True))
    out = dict(zip(nf.outputs.name_out(), nf.outputs(xu, zu, p, 0.0), strict=True))
    power = float(out["power_ress"])
    sf = float(sf)
    assert sf == pytest.approx(1.0 / 40.0, rel=1e-12)
    if pedal == "drive":
        assert power > 10e3            # 300 N m per wheel at 40 m/s: tens of kW out of the battery
        assert deriv["energy"] > 0 and deriv["dsoc"] < 0
    else:
        assert power < -10e3           # into the battery
        assert deriv["energy"] < 0 and deriv["dsoc"] > 0
    assert deriv["energy"] == pytest.approx(sf * power, rel=1e-9)


def test_regeneration_returns_what_the_same_torque_spends(problem, full, conditions):
    """On a car with a lossless powertrain, +T of drive and -T of regen paddle move the energy state by equal
    and opposite amounts (to the smoothing of the regen blend): regenerated energy counts against the energy
    used, not towards it."""
    car, nf = problem.car, full.node_functions
    if car.driveline.powertrain_efficiency < 1.0:
        pytest.skip("the test car's powertrain has losses")
    p = conditions.params(car)
    rates = []
    for torque in ({"drive": 250.0}, {"regen": -250.0}):
        xu, zu = _straight_line_state(car, nf, **torque)
        dxs = nf.rhs(xu / nf.x_scale, np.zeros(len(nf.w_scale)), zu / nf.z_scale, p, 0.0)[0]
        rates.append(float(np.asarray(dxs).ravel()[nf.state_names.index("energy")] * nf.x_scale[
            nf.state_names.index("energy")]))
    assert rates[0] > 0 and rates[1] == pytest.approx(-rates[0], rel=1e-4)


def _trajectory(problem, tr):
    """A scaled NLP vector: the car at constant speed round the lap, every lap change growing along it."""
    car = problem.car
    N, Kd = tr.n_nodes, tr.n_colloc_points
    values = {n: np.zeros(N) for n in tr.node_functions.state_names}
    values["u"] = np.full(N, 30.0)
    for i in range(1, 5):
        values[f"omega{i}"] = np.full(N, 30.0 / car.wheels.wheel_radius_m)
    frac = np.linspace(0.0, 1.0, N)
    values.update({"dt_batt": 2.0 * frac, "dsoc": -0.05 * frac, "energy": 1.5 * KWH_J * frac})
    values.update({n: np.zeros(Kd) for n in ("steer_rate", "torque_drive_rate", "torque_regen_rate",
                                             "torque_brake_rate")})
    for name in tr.node_functions.alg_names:
        values[name] = np.full(N, car.body.mass_kg * car.body.gravity_ms2 / 4.0)
    return tr.pack(values)


def test_a_lap_that_does_not_close_violates_the_periodicity_rows(problem, full, conditions):
    """A flying lap ends where it starts in every state of the car and the driver; only the battery's changes
    accumulate.  The constraint rows that couple the first and the last node are X_end - X_start = 0, one per
    repeating state, and a lap that does not close in that state leaves exactly its mismatch there."""
    tr = full
    oracle = tr.solver.oracle()
    p = tr.parameters(conditions)
    lbg, ubg = tr.constraint_bounds(conditions)
    x0 = _trajectory(problem, tr)
    g0 = np.asarray(oracle(x0, p)[1]).ravel()
    nx, N = tr.n_states, tr.n_nodes
    delta = 0.1       # scaled units (u: 5 m/s, n: 0.5 m, a torque: 10 % of T_max ...)
    for row, name in enumerate(tr.node_functions.state_names):
        moved = {}
        for node in (0, N - 1):
            x = x0.copy()
            x[node * nx + row] += delta     # states are stored node after node
            moved[node] = np.asarray(oracle(x, p)[1]).ravel() - g0
        coupled = np.flatnonzero((np.abs(moved[0]) > 1e-12) & (np.abs(moved[N - 1]) > 1e-12))
        if name in LAP_CHANGES:
            assert coupled.size == 0, f"{name} is a change over the lap, yet rows {coupled} tie its ends"
            continue
        assert coupled.size == 1, f"{name}: {coupled.size} rows tie the lap's first and last node, expected 1"
        k = int(coupled[0])
        assert lbg[k] == ubg[k] == 0.0
        # residual = X_end - X_start: the end moved up adds delta, the start moved up takes it away
        assert moved[N - 1][k] == pytest.approx(delta, rel=1e-12)
        assert moved[0][k] == pytest.approx(-delta, rel=1e-12)
        assert g0[k] == pytest.approx(0.0, abs=1e-12)    # this lap closes in every repeating state


def test_caps_bound_the_lap_end_and_nothing_before_it(problem, full):
    """The energy cap limits the net energy over the lap and the temperature cap the rise over it: the energy
    may exceed the cap mid-lap and come back below it by regeneration; the lap's end may not exceed it."""
    tr = full
    cond = LapConditions(energy_cap_kwh=1.2, delta_t_cap_k=3.0).resolve(problem.car)
    lbx, ubx = tr.variable_bounds(cond)
    lo, hi = tr.unpack(lbx), tr.unpack(ubx)
    N = tr.n_nodes
    assert hi["energy"][-1] == pytest.approx(1.2 * KWH_J, rel=1e-12)
    assert hi["dt_batt"][-1] == pytest.approx(3.0, rel=1e-12)
    assert lo["energy"][0] == hi["energy"][0] == 0.0 and lo["dt_batt"][0] == hi["dt_batt"][0] == 0.0

    def inside(values, name):
        return bool(np.all(values >= lo[name] - 1e-9) and np.all(values <= hi[name] + 1e-9))

    ramp = np.linspace(0.0, 1.0, N)
    over_then_back = KWH_J * np.concatenate([1.5 * ramp[:-1], [1.19]])   # 1.5 kWh mid-lap, 1.19 at the end
    assert inside(over_then_back, "energy")
    assert not inside(KWH_J * 1.21 * ramp, "energy")                    # 1.21 kWh at the end
    assert inside(KWH_J * 1.2 * ramp, "energy")                         # exactly the cap
    hot_then_cooled = np.concatenate([5.0 * ramp[:-1], [2.9]])
    assert inside(hot_then_cooled, "dt_batt")
    assert not inside(3.1 * ramp, "dt_batt")
    # no cap: the end is as free as the rest of the lap
    free_lo, free_hi = (tr.unpack(b) for b in tr.variable_bounds(LapConditions().resolve(problem.car)))
    assert free_hi["energy"][-1] == np.inf and free_hi["dt_batt"][-1] == free_hi["dt_batt"][1]
