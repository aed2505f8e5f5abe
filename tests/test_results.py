"""The results file: round trip through solve and show, the schema, atomic writes, foreign files, export."""

from __future__ import annotations

import csv
import json
import math
import re

import h5py
import numpy as np
import pytest

import fe_strategy
from fe_strategy.ocp.solution import CHANNELS
from fe_strategy.strategy.energy_curve import EnergyCurve, read_fit, write_fit
from fe_strategy.study import store as results
from fe_strategy.study.spec import load_study, resolve_study

CASES = """\
[defaults]
t_ambient_c = 25.0
soc0 = 1.0
[[cases]]
id = "ref1"
power_mode = "race"
[[cases]]
id = "ref2"
power_mode = "qualifying"
[[cases]]
id = "hot"
t_ambient_c = 35.0
t_batt0_c = 43.0
soc0 = 0.5
energy_cap_kwh = 0.6
resistance_scale = 1.2
"""

WHEEL_CHANNELS = ("wheel_speed", "normal_load")
# The schema README promises for every solved case (the other channels are checked for a unit only).
SCALAR_CHANNELS = ["s", "t", "x", "y", "n", "xi", "u", "v", "yaw_rate", "steer", "torque_drive", "torque_brake",
                   "torque_regen", "power_ress", "power_drive", "power_regen", "current", "q_irr", "q_rev", "q_cool",
                   "t_batt_c", "soc", "energy_j", "track_w_left", "track_w_right"]


def direct_solutions(fake, study_path):
    """What the fake returns for each case of the study, solved directly (no runner, no file)."""
    study = resolve_study(load_study(study_path), study_path)
    out = {}
    for case in study.cases:
        problem = fake(study.track, case.car, study.mesh, list(case.phases))
        out[case.case_id] = problem.solve(case.conditions)
    fake.calls.clear()
    return out


def test_round_trip_solve_file_show_json(cli, fake_problem, write_study, tmp_path):
    study = write_study(CASES, name="rt")
    out = tmp_path / "rt.h5"
    code, stdout, err = cli("solve", study, "--out", out)
    assert code == 0, err
    for cid in ("ref1", "ref2", "hot"):
        assert cid in stdout
    code, stdout, err = cli("show", out, "--json")
    assert code == 0, err
    rows = json.loads(stdout)
    assert [r["case_id"] for r in rows] == ["ref1", "ref2", "hot"]
    expected_keys = {"case_id", "status", "lap_time_s", "energy_kwh", "regen_kwh", "delta_t_k", "peak_heat_kw",
                     "solve_time_s", "iterations", "power_mode", "power_limit_kw", "energy_cap_kwh", "delta_t_cap_k",
                     "soc0", "t_batt0_c", "t_ambient_c", "resistance_scale", "cooling_scale", "lap_time_max_s"}
    direct = direct_solutions(fake_problem, study)
    for row in rows:
        assert expected_keys <= set(row)
        sol = direct[row["case_id"]]
        assert row["status"] == "optimal"
        for key in ("lap_time_s", "energy_kwh", "regen_kwh", "delta_t_k", "peak_heat_kw"):
            assert row[key] == pytest.approx(getattr(sol, key), rel=1e-12), key
        assert row["iterations"] == 300 or row["iterations"] == 35  # cold or warm (the fake's counts)
    ref1, ref2, hot = rows
    assert (ref1["power_limit_kw"], ref2["power_limit_kw"]) == (200.0, 250.0)
    assert ref1["energy_cap_kwh"] is None and ref1["t_batt0_c"] == 25.0
    assert hot["energy_cap_kwh"] == 0.6 and hot["t_batt0_c"] == 43.0 and hot["resistance_scale"] == 1.2
    assert hot["energy_kwh"] <= 0.6 + 1e-9 < ref1["energy_kwh"]  # the cap binds and costs time
    assert hot["lap_time_s"] > ref1["lap_time_s"] > ref2["lap_time_s"]
    # The table form shows the same cases.
    code, stdout, _ = cli("show", out)
    assert code == 0 and "ref2" in stdout and f"{ref1['lap_time_s']:.3f}" in stdout


BRAKING_FIGURES = ("regen_front_kwh", "regen_rear_kwh", "friction_brake_kwh")


def test_show_case_gives_the_regen_by_axle_and_the_friction_brake_energy(cli, fake_problem, write_study, tmp_path):
    """`show --case ID [--json]` gives each lap's regen through the front and the rear MGU and the friction
    brakes' energy, stored with the case; a file written before these figures shows null / "-"."""
    import dataclasses

    study = write_study(CASES, name="axles")
    out = tmp_path / "axles.h5"
    assert cli("solve", study, "--out", out)[0] == 0
    lap = direct_solutions(fake_problem, study)["ref1"]
    # The fake car has no front MGU: move a third of the rear motor's regenerating shaft power to one.
    ch = dict(lap.channels)
    third_w = np.maximum(-ch["power_motor_rear"], 0.0) / 3.0
    ch["power_motor_front"], ch["power_motor_rear"] = -third_w, ch["power_motor_rear"] + third_w
    spec = results.read_summary(out, "ref1").spec
    results.write_case(out, "front", spec=spec, spec_hash="h", solution=dataclasses.replace(lap, channels=ch), index=3)
    code, stdout, err = cli("show", out, "--case", "front", "--json")
    assert code == 0, err
    (row,) = json.loads(stdout)
    assert row["regen_front_kwh"] == pytest.approx(lap.regen_kwh / 3.0, rel=1e-12)
    assert row["regen_front_kwh"] + row["regen_rear_kwh"] == pytest.approx(row["regen_kwh"], rel=1e-12)
    assert row["friction_brake_kwh"] == pytest.approx(lap.friction_brake_kwh, rel=1e-12)
    assert row["friction_brake_kwh"] > 0
    code, stdout, err = cli("show", out, "--case", "front")
    assert code == 0, err
    for key in BRAKING_FIGURES:
        assert re.search(rf"{key}\s*│\s*{re.escape(format(row[key], 'g'))}\s*│", stdout), key
    # A case stored before the figures existed.
    with h5py.File(out, "a") as f:
        for key in BRAKING_FIGURES:
            del f["cases/ref1"].attrs[key]
    (old,) = json.loads(cli("show", out, "--case", "ref1", "--json")[1])
    assert [old[key] for key in BRAKING_FIGURES] == [None] * 3 and old["regen_kwh"] == pytest.approx(lap.regen_kwh)
    code, stdout, err = cli("show", out, "--case", "ref1")
    assert code == 0, err
    for key in BRAKING_FIGURES:
        assert re.search(rf"{key}\s*│\s*-\s*│", stdout), key


def test_file_schema(fake_problem, write_study, tmp_path):
    from fe_strategy.study.runner import run_study

    study = write_study(CASES, name="schema")
    out = tmp_path / "schema.h5"
    run_study(study, out)
    direct = direct_solutions(fake_problem, study)
    with h5py.File(out, "r") as f:
        assert f.attrs["format"] == results.FORMAT and f.attrs["format_version"] == results.FORMAT_VERSION
        g = f["cases/hot"]
        for key in ("spec_json", "spec_hash", "status", "message", "lap_time_s", "energy_kwh", "regen_kwh", "delta_t_k",
                    "peak_heat_kw", "solve_time_s", "iterations", "n_variables", "package_version"):
            assert key in g.attrs, key
        assert g.attrs["status"] == "optimal" and g.attrs["package_version"] == fe_strategy.__version__
        sol = direct["hot"]
        n = len(sol.channels["s"])
        for name in SCALAR_CHANNELS:
            assert g[name].shape == (n,), name
            assert g[name].attrs["units"] == CHANNELS[name]
        for name in WHEEL_CHANNELS:
            assert g[name].shape == (n, 4) and g[name].attrs["units"] == CHANNELS[name]
        for name in sol.channels:  # the extra channels too, each with a unit
            assert name in g and g[name].attrs["units"] not in ("", "?"), name
        np.testing.assert_array_equal(g["u"][()], sol.channels["u"])
        spec = json.loads(g.attrs["spec_json"])
    assert spec["case_id"] == "hot" and spec["power_limit_kw"] == 200.0 and spec["power_mode"] == "race"
    assert spec["energy_cap_kwh"] == 0.6 and spec["delta_t_cap_k"] is None and spec["soc0"] == 0.5
    assert spec["t_batt0_c"] == 43.0 and spec["t_ambient_c"] == 35.0 and spec["resistance_scale"] == 1.2
    assert spec["car"]["name"] == "gen2" and spec["car"]["mass_kg"] > 0 and "hash" in spec["car"]
    assert spec["track"]["name"] == "test_circuit" and spec["track"]["length_m"] > 1000
    assert {"corners", "min_radius_m", "data_hash"} <= set(spec["track"])
    assert spec["mesh"]["intervals"] == 20


def test_load_solution_rebuilds_the_lap(fake_problem, write_study, tmp_path):
    from fe_strategy.study.runner import run_study

    study = write_study(CASES, name="load")
    out = tmp_path / "load.h5"
    run_study(study, out)
    direct = direct_solutions(fake_problem, study)["ref2"]
    sol = results.load_solution(out, "ref2")
    assert sol.primal is None and sol.duals is None
    assert set(sol.channels) == set(direct.channels)
    assert sol.stats.status == "optimal" and sol.stats.n_variables == direct.stats.n_variables
    for key in ("lap_time_s", "energy_kwh", "regen_kwh", "propel_kwh", "delta_t_k", "peak_heat_kw", "heat_propel_kj"):
        assert getattr(sol, key) == pytest.approx(getattr(direct, key), rel=1e-12), key
    assert sol.lift_and_coast_m() == pytest.approx(direct.lift_and_coast_m())
    assert sol.conditions["power_limit_kw"] == 250.0


def _not_hdf5(path):
    path.write_text("this is not HDF5\n")


def _foreign(path):
    with h5py.File(path, "w") as f:
        f.create_dataset("data", data=[1, 2, 3])


def _cases_without_format(path):
    with h5py.File(path, "w") as f:
        f.create_group("cases")


@pytest.mark.parametrize("make,words", [(_not_hdf5, "not an HDF5 file"), (_foreign, "not an fe-strategy results"),
                                        (_cases_without_format, "not an fe-strategy results")])
@pytest.mark.parametrize("command", ["show", "plot", "export", "solve"])
def test_bad_results_files_are_one_line(cli, fake_problem, write_study, tmp_path, make, words, command):
    bad = tmp_path / "bad.h5"
    make(bad)
    before = bad.read_bytes()
    argv = {"show": ["show", bad], "plot": ["plot", bad, "-o", tmp_path / "p"],
            "export": ["export", bad, "--case", "a", "-o", tmp_path / "a.csv"],
            "solve": ["solve", write_study(CASES), "--out", bad]}[command]
    code, out, err = cli(*argv)
    assert code == 2 and "Traceback" not in err + out
    assert len(err.strip().splitlines()) == 1 and str(bad) in err and words in err
    assert bad.read_bytes() == before  # a foreign file is never overwritten
    assert fake_problem.calls == []


def test_missing_file_and_missing_case(cli, fake_problem, write_study, tmp_path):
    code, _, err = cli("show", tmp_path / "none.h5")
    assert code == 2 and "no such file" in err
    out = tmp_path / "m.h5"
    assert cli("solve", write_study(CASES), "--out", out)[0] == 0
    for argv in (["show", out, "--case", "nope"], ["export", out, "--case", "nope", "-o", tmp_path / "x.csv"],
                 ["plot", out, "--case", "nope", "-o", tmp_path / "p"],
                 ["show", out, "--case", "nope", "--sectors"]):
        code, _, err = cli(*argv)
        assert code == 2 and len(err.strip().splitlines()) == 1, argv
        assert "'nope' not found" in err and "ref1" in err  # names the cases that are there


def test_fits_group_is_preserved(fake_problem, write_study, tmp_path):
    from fe_strategy.study.runner import run_study

    study = write_study(CASES, name="fits")
    out = tmp_path / "fits.h5"
    run_study(study, out)
    curve = EnergyCurve(coefficients=(2.717, -20.53, 64.13, -97.43, 139.6), domain_kwh=(1.2, 2.0))
    with h5py.File(out, "a") as f:
        write_fit(f, curve)
    study.write_text(study.read_text() + '[[cases]]\nid = "extra"\nsoc0 = 0.8\n')
    run_study(study, out)
    assert read_fit(str(out)).coefficients == curve.coefficients
    assert results.case_ids(out) == ["ref1", "ref2", "hot", "extra"]


def test_interrupted_write_leaves_the_previous_file(fake_problem, write_study, tmp_path, monkeypatch):
    """A crash between writing the temporary file and renaming it: the old file is intact and readable."""
    from fe_strategy.study.runner import run_study

    study = write_study(CASES, name="crash")
    out = tmp_path / "crash.h5"
    real_replace = results.os.replace
    calls = {"n": 0}

    def crash_on_third(src, dst):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt  # e.g. Ctrl-C (or a kill) just before the rename
        return real_replace(src, dst)

    monkeypatch.setattr(results.os, "replace", crash_on_third)
    with pytest.raises(KeyboardInterrupt):
        run_study(study, out)
    monkeypatch.setattr(results.os, "replace", real_replace)
    stored = results.read_summaries(out)
    assert len(stored) == 2 and all(s.status == "optimal" for s in stored)
    assert not list(tmp_path.glob(".crash.h5.*"))  # the temporary file is cleaned up
    sol = results.load_solution(out, stored[0].case_id)
    assert math.isfinite(sol.lap_time_s)

    # A temporary file left by a hard kill (no cleanup) does not disturb reading or the next run.
    (tmp_path / ".crash.h5.leftover.tmp").write_bytes(b"partial")
    run = run_study(study, out)
    assert len(run.solved) == 1 and len(run.reused) == 2


def test_export_csv_has_every_channel_with_units(cli, fake_problem, write_study, tmp_path):
    study = write_study(CASES, name="exp")
    out = tmp_path / "exp.h5"
    assert cli("solve", study, "--out", out)[0] == 0
    code, stdout, err = cli("export", out, "--case", "ref1", "-o", tmp_path / "ref1.csv")
    assert code == 0, err
    assert "ref1.csv" in stdout
    with open(tmp_path / "ref1.csv") as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    sol = direct_solutions(fake_problem, study)["ref1"]
    n = len(sol.channels["s"])
    assert len(body) == n and all(len(r) == len(header) for r in body)
    assert header[:2] == ["s [m]", "t [s]"]
    assert "u [m/s]" in header and "t_batt_c [degC]" in header and "energy_j [J]" in header
    for i in range(1, 5):
        assert f"normal_load_{i} [N]" in header and f"wheel_speed_{i} [rad/s]" in header
    expected = sum(1 if np.ndim(v) == 1 else np.shape(v)[1] for v in sol.channels.values())
    assert len(header) == expected
    for name in sol.channels:
        assert any(h.startswith(f"{name} [") or h.startswith(f"{name}_1 [") for h in header), name
    assert not any("[?]" in h for h in header)
    u_col = header.index("u [m/s]")
    np.testing.assert_allclose([float(r[u_col]) for r in body], sol.channels["u"], rtol=1e-9)
    t_col = header.index("t [s]")
    assert float(body[-1][t_col]) == pytest.approx(sol.lap_time_s, rel=1e-9)


def test_a_results_file_gets_the_mode_of_a_plain_new_file(tmp_path):
    # The atomic write goes through a temporary file, which mkstemp makes owner-only; the results file must
    # not stay so (a team shares results folders).
    import os
    import stat

    old = os.umask(0o022)
    try:
        with results.atomic_update(tmp_path / "m.h5", "m"):
            pass
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "m.h5").stat().st_mode) == 0o644


def test_show_sensitivity_round_trips_and_sorts_by_the_effect_of_a_typical_change(cli, fake_problem, write_study,
                                                                                  tmp_path):
    """Each solved case keeps its lap-time sensitivities in the file: `show --json` gives the solve's own
    numbers with their units, `show --case ID --sensitivity` lists them largest effect of a typical
    change first; a case without a lap has none, said in one line."""
    from fe_strategy.ocp.sensitivity import BY_NAME, SENSITIVITY_UNITS

    study = write_study(CASES, name="sens")
    out = tmp_path / "sens.h5"
    code, _, err = cli("solve", study, "--out", out)
    assert code == 0, err
    direct = direct_solutions(fake_problem, study)
    failed = tmp_path / "failed.h5"
    fake_problem.fail_when = staticmethod(lambda c: ("failed", "synthetic failure") if c.resistance_scale == 1.2
                                          else None)
    cli("solve", study, "--out", failed)
    code, _, err = cli("show", failed, "--case", "hot", "--sensitivity")
    assert code == 2 and err.count("\n") == 1 and "no sensitivities" in err and "failed" in err
    code, stdout, err = cli("show", out, "--json")
    assert code == 0, err
    for row in json.loads(stdout):
        expected = direct[row["case_id"]].sensitivity
        assert set(row["sensitivity"]) == set(SENSITIVITY_UNITS) == set(expected)
        for name, item in row["sensitivity"].items():
            assert item == {"value": pytest.approx(expected[name], rel=1e-12, abs=1e-15),
                            "unit": SENSITIVITY_UNITS[name]}
    code, stdout, err = cli("show", out, "--case", "ref1", "--sensitivity")
    assert code == 0, err
    effects = {n: abs(v * BY_NAME[n].typical_change) for n, v in direct["ref1"].sensitivity.items()}
    listed = [line.split()[1] for line in stdout.splitlines() if line.split()[1:2] and line.split()[1] in effects]
    assert listed == sorted(effects, key=lambda n: -effects[n])
    assert direct["ref1"].sensitivity["mass_kg"] > 0    # the fake's lap gets slower with mass
    code, _, err = cli("show", out, "--sensitivity")
    assert code == 2 and err.count("\n") == 1 and "--case" in err
