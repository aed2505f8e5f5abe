"""The lap surrogate built with FakeLapProblem on test_circuit (coarse), and the race command on it."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import FakeLapProblem
from race_checks import check_plan, check_verdict

from fe_strategy.strategy.surrogate import SurrogateDomainError, TensorPoly, read_surrogate
from fe_strategy.strategy.surrogate_build import build_surrogate

RACE = """\
name = "t"
track = "test_circuit"
car = "gen2"
[race]
duration_min = 10.0
usable_energy_kwh = 6.0
t_batt_start_c = 30.0
[attack]
activations = 0
[surrogate]
energy_caps_kwh = [0.3, 0.4, 0.5, 0.6]
modes = ["race"]
soc0 = [0.2, 0.6, 1.0]
t_batt0_c = [25.0, 45.0, 62.0]
delta_t_caps_k = [0.5]
mesh_intervals = 20
[dp]
refine_check = false
"""


@pytest.fixture
def race_file(tmp_path):
    path = tmp_path / "t.toml"
    path.write_text(RACE)
    return path


def test_build_resumes_fits_and_checks_domain(race_file, tmp_path, fake_problem):
    out = tmp_path / "s.h5"
    first = build_surrogate(race_file, out, problem_factory=FakeLapProblem)
    assert first.solved > 0 and not first.failed
    again = build_surrogate(race_file, out, problem_factory=FakeLapProblem)
    assert again.solved == 0 and again.reused == first.solved          # resumable: nothing solved twice
    # A rebuild on the stored laps is a refit: the same models, number for number.
    assert json.loads(again.surrogate.to_json())["models"] == json.loads(first.surrogate.to_json())["models"]
    sur = read_surrogate(out)
    errors = sur.errors()["race"]
    assert {"lap_time_s", "energy_kwh", "delta_t_k", "delta_soc"} <= set(errors)
    # The reported errors are the fits' real residuals at the stored points (recomputed here from the
    # points the file keeps), so a fit that drifts from its laps shows in `surrogate build`'s table.
    import h5py

    with h5py.File(out) as f:
        e_pts, laps = f["surrogate/points/race/energy_kwh"][()], f["surrogate/points/race/lap_time_s"][()]
    residual = np.array([sur.lap_time_s("race", e) for e in e_pts]) - laps
    assert errors["lap_time_s"]["max_error"] == pytest.approx(np.max(np.abs(residual)), rel=1e-9)
    assert errors["lap_time_s"]["rmse"] == pytest.approx(np.sqrt(np.mean(residual**2)), rel=1e-9)
    assert all(np.isfinite(v["rmse"]) and v["rmse"] <= v["max_error"] + 1e-15 for v in errors.values())
    lo, hi = sur.energy_domain("race")
    assert sur.lap_time_s("race", lo) > sur.lap_time_s("race", hi)
    with pytest.raises(SurrogateDomainError):
        sur.lap_time_s("race", hi + 0.1)
    with pytest.raises(SurrogateDomainError):
        sur.delta_t_k("race", lo, 0.1, 30.0)
    # The delta-T-capped solves only where the battery model predicts a rise above the cap.
    capped = [c for c, _ in FakeLapProblem.calls if c.delta_t_cap_k is not None]
    assert len(capped) == first.capped_cases


def test_tensor_poly_exact_on_polynomials():
    rng = np.random.default_rng(1)
    x = rng.uniform(0.0, 1.0, (80, 2))
    y = 1.0 + x[:, 0] ** 2 - 2.0 * x[:, 0] * x[:, 1]
    p = TensorPoly.fit("y", ("energy_kwh", "soc0"), x, y, (2, 1))
    assert p.rmse < 1e-10
    assert p(0.5, 0.5) == pytest.approx(1.25 - 0.5)


def test_race_command_json_and_errors(race_file, tmp_path, fake_problem, capsys):
    from fe_strategy.cli import main

    out = tmp_path / "s.h5"
    build_surrogate(race_file, out, problem_factory=FakeLapProblem)

    def run(*argv):
        try:
            main([str(a) for a in argv])
            code = 0
        except SystemExit as exc:
            code = exc.code
        return code, *capsys.readouterr()

    code, text, err = run("race", race_file, "--surrogate", out, "--json")
    assert code == 0, err
    d = json.loads(text)
    for key in ("laps_completed", "race_time_s", "usable_energy_kwh", "t_batt_limit_c", "plan"):
        assert key in d
    assert set(d["plan"][0]) >= {"lap", "mode", "energy_kwh", "lap_time_s", "soc_end", "t_batt_end_c"}
    code, text, err = run("race", race_file, "--surrogate", out, "--figure", tmp_path / "p.png")
    assert code == 0, err
    assert (tmp_path / "p.png").exists()
    bad = tmp_path / "bad.toml"
    bad.write_text(RACE.replace("[dp]", "[dp]\nwrong = 1"))
    code, text, err = run("race", bad, "--surrogate", out)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "unknown key" in err
    code, text, err = run("race", race_file, "--surrogate", out, "--soc", "0.5")
    assert code == 2 and "--from-lap" in err


def _synthetic_trace(energy_kwh: float, n: int = 240):
    """A 75 s lap: drive phases up to ~200 kW and regen pulses up to ~300 kW; net 1.0-1.5 kWh for E 1.2-2.0."""
    t = np.linspace(0.0, 75.0, n)
    phase = np.sin(2 * np.pi * t / 15.0)
    drive = np.clip(phase + 0.4, 0.0, 1.0) ** 0.5 * (185e3 + 30e3 * (energy_kwh - 1.2) / 0.8)
    regen = -np.clip(-phase - 0.4, 0.0, None) * (330e3 - 60e3 * (energy_kwh - 1.2) / 0.8)
    speed = 32.0 + 12.0 * np.cos(2 * np.pi * t / 15.0)
    return t, drive + regen, speed


def test_physics_fit_reproduces_a_battery_integration():
    # The temperature rise and SOC drop of eq. 43-50 integrated along synthetic lap traces, fitted by
    # PhysicsFit, must be reproduced to rms < 0.1 K / max < 0.3 K on the grid and at points off the grid.
    from fe_strategy.data.cars import load_car
    from fe_strategy.strategy.battery_integrator import BatteryIntegrator
    from fe_strategy.strategy.surrogate_fit import PhysicsFit, pack_curve_table

    battery = BatteryIntegrator(load_car("gen2"), 25.0)
    energies = np.linspace(1.2, 2.0, 6)
    soc = np.array([0.05, 0.1, 0.2, 0.35, 0.5, 0.7, 0.85, 1.0])
    temp = np.array([25.0, 40.0, 55.0, 70.0])
    S, T = np.meshgrid(soc, temp, indexing="ij")
    dT, dS = zip(*(battery.integrate(*_synthetic_trace(e), S, T) for e in energies), strict=True)
    dT, dS = np.array(dT), np.array(dS)
    assert dT.max() - dT.min() > 8.0           # the rise is steep near empty: a real test of the structure
    curves = pack_curve_table(battery)
    fit_s = PhysicsFit.fit("m.delta_soc", "delta_soc", energies, soc, temp, dS, curves)
    fit_t = PhysicsFit.fit("m.delta_t_k", "delta_t_k", energies, soc, temp, dT, curves, fit_s)
    assert fit_t.rmse < 0.1 and fit_t.max_error < 0.3
    assert fit_s.max_error < 1e-3
    # A tensor polynomial of the same data cannot follow it (the reason for the physics structure).
    x = np.column_stack([a.ravel() for a in np.meshgrid(energies, soc, temp, indexing="ij")])
    poly = TensorPoly.fit("p", ("energy_kwh", "soc0", "t_batt0_c"), x, dT.ravel(), (3, 4, 3))
    assert poly.max_error > 3 * fit_t.max_error
    # Off the grid: SOC and temperature between grid points, on a solved energy.
    s_off, t_off = np.array([0.15, 0.27, 0.6]), np.array([33.0, 48.0, 62.0])
    for i in (0, 3, 5):
        ref_t, ref_s = battery.integrate(*_synthetic_trace(energies[i]), s_off, t_off)
        assert np.max(np.abs(fit_t(energies[i], s_off, t_off) - ref_t)) < 0.3
        assert np.max(np.abs(fit_s(energies[i], s_off, t_off) - ref_s)) < 1e-3
    # Round trip through the stored form, and the domain is enforced.
    again = PhysicsFit.from_dict(json.loads(json.dumps(fit_t.to_dict())))
    assert again(1.5, 0.4, 50.0) == pytest.approx(fit_t(1.5, 0.4, 50.0), rel=1e-12)
    assert again.grid(np.array([1.5]), np.array([0.4]), np.array([50.0]))[0, 0, 0] == pytest.approx(
        fit_t(1.5, 0.4, 50.0), rel=1e-12)
    with pytest.raises(SurrogateDomainError):
        fit_t(1.5, 0.02, 50.0)


def test_old_surrogate_format_asks_for_a_refit(tmp_path):
    import h5py

    from fe_strategy.errors import UserError

    path = tmp_path / "old.h5"
    with h5py.File(path, "w") as f:
        g = f.create_group("surrogate")
        g.attrs["format_version"] = 1
        g.attrs["models_json"] = "{}"
    with pytest.raises(UserError, match="format version 1.*surrogate build"):
        read_surrogate(path)


def test_the_surrogates_lap_time_fit_never_rises_with_energy():
    # Laps against the energy allowed, with a local optimum's bump at the top: the constrained fit does not
    # rise anywhere on its domain; on laps without the bump it is the free least-squares fit.
    e = np.linspace(1.0, 2.1, 12)
    laps = 74.0 + 6.0 * (2.1 - e) ** 2
    bumped = laps.copy()
    bumped[-1] += 0.2
    fine = np.linspace(1.0, 2.1, 4001)
    free = TensorPoly.fit("race.lap_time_s", ("energy_kwh",), e[:, None], bumped, (5,))
    fitted = TensorPoly.fit("race.lap_time_s", ("energy_kwh",), e[:, None], bumped, (5,), non_increasing=True)
    assert np.max(np.diff(free(fine))) > 0 and np.max(np.diff(fitted(fine))) <= 1e-9
    assert fitted.free_rmse == pytest.approx(free.rmse) and free.rmse < fitted.rmse < 0.2
    plain = TensorPoly.fit("race.lap_time_s", ("energy_kwh",), e[:, None], laps, (5,), non_increasing=True)
    same = TensorPoly.fit("race.lap_time_s", ("energy_kwh",), e[:, None], laps, (5,))
    np.testing.assert_array_equal(plain.coef, same.coef)
    assert np.isnan(plain.free_rmse)


def test_coarse_build_thins_the_grid_and_the_race_command_plans_on_it(tmp_path, fake_problem, cli):
    # The coarse build (``surrogate build --coarse``; tests/test_race_files.py) solves every second energy cap
    # from the lowest, on every second SOC and temperature point with the ends kept, and names the race file's
    # fingerprint so that `race` takes it; the plan says what limits it, and that the surrogate is coarse.
    from fe_strategy.strategy.race_spec import COARSE_MESH_INTERVALS, load_race
    from fe_strategy.strategy.surrogate import default_surrogate_path, surrogate_fingerprint

    race_file = tmp_path / "c.toml"
    race_file.write_text(RACE.replace("energy_caps_kwh = [0.3, 0.4, 0.5, 0.6]",
                                      "energy_caps_kwh = [0.6, 0.3, 0.4, 0.5, 0.35]")
                         .replace("soc0 = [0.2, 0.6, 1.0]", "soc0 = [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]")
                         .replace("t_batt0_c = [25.0, 45.0, 62.0]", "t_batt0_c = [25.0, 35.0, 45.0, 55.0, 62.0]")
                         .replace("mesh_intervals = 20\n", ""))
    spec = load_race(race_file)
    grid = spec.surrogate.coarse()
    assert grid.energy_caps_kwh == [0.3, 0.4, 0.6] and grid.soc0 == [0.0, 0.4, 0.8, 1.0]
    assert grid.t_batt0_c == [25.0, 45.0, 62.0] and grid.mesh_intervals == COARSE_MESH_INTERVALS
    assert default_surrogate_path(spec, coarse=True).name == "t_surrogate_coarse.h5"
    out = tmp_path / "coarse.h5"
    built = build_surrogate(race_file, out, problem_factory=FakeLapProblem, coarse=True)
    assert not built.failed
    solved_caps = {c.energy_cap_kwh for c, _ in FakeLapProblem.calls if c.delta_t_cap_k is None}
    assert solved_caps == {None, 0.3, 0.4, 0.6}
    meta = built.surrogate.meta
    assert meta["mesh_intervals"] == COARSE_MESH_INTERVALS and meta["coarse"]["soc0"] == grid.soc0
    assert meta["fingerprint"] == surrogate_fingerprint(spec)
    (s_lo, s_hi), (t_lo, t_hi) = built.surrogate.state_domain("race")
    assert (s_lo, s_hi, t_lo, t_hi) == (0.0, 1.0, 25.0, 62.0)          # the race file's domain
    code, text, err = cli("race", race_file, "--surrogate", out, "--json")
    assert code == 0, err
    d = json.loads(text)
    check_plan(d, spec)
    check_verdict(d, spec)
    assert any("coarse build" in note for note in d["notes"])
    code, text, err = cli("race", race_file, "--surrogate", out, "--figure", tmp_path / "p.png")
    assert code == 0, err
    assert f"what limits the plan: {d['limit']['kind']}:" in " ".join(text.split())
    # No plan: one line on stderr (exit 2) saying which limit, and with --json the same as an object on stdout.
    starved = tmp_path / "starved.toml"
    starved.write_text(race_file.read_text().replace("usable_energy_kwh = 6.0", "usable_energy_kwh = 1.0"))
    code, text, err = cli("race", starved, "--surrogate", out, "--json")
    assert code == 2 and len(err.strip().splitlines()) == 1 and "rules: even the coolest lap chain" in err
    d = json.loads(text)
    assert d["plan"] is None and d["limit"]["kind"] == "rules"
    assert d["limit"]["chain_energy_kwh"] > d["limit"]["energy_available_kwh"] == 1.0
