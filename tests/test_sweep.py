"""`fe-strategy sweep energy | thermal | param` and `fe-strategy fit`, on FakeLapProblem (one real sweep).

FakeLapProblem on test_circuit at 20 intervals uses 0.718 kWh unconstrained; its energy caps bind (the
car uses all of the cap) between 0.38 and 0.48 kWh, so those are the fitted caps, and 0.8 kWh does not
bind.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from tolerances import DELTA_T_REL, ENERGY_REL, LAP_TIME_REL

from fe_strategy.strategy.curve_store import fit_sweep
from fe_strategy.strategy.energy_curve import FIT_GROUP, read_fit
from fe_strategy.study import store as results
from fe_strategy.study.runner import run_study
from fe_strategy.study.sweep import build_sweep, run_sweep, value_range

SNAPSHOT = Path(__file__).resolve().parent / "snapshots" / "test_circuit_sweep.json"
BINDING_CAPS = [0.38, 0.4, 0.42, 0.44, 0.46, 0.48]
FREE_CAP = 0.8
CAPS = ",".join(f"{c:g}" for c in [*BINDING_CAPS, FREE_CAP])
BASE = """\
[defaults]
power_mode = "race"
t_ambient_c = 25.0
"""


def _laps(path):
    return {s.case_id: s.lap_time_s for s in results.read_summaries(path)}


def test_energy_sweep_stores_a_fit_without_the_non_binding_cap(cli, fake_problem, write_study, tmp_path):
    study = write_study(BASE, name="esweep")
    out = tmp_path / "esweep.h5"
    code, stdout, err = cli("sweep", "energy", study, "--caps", CAPS, "--out", out)
    assert code == 0, err
    summaries = {s.case_id: s for s in results.read_summaries(out)}
    assert set(summaries) == {f"e{c:g}" for c in [*BINDING_CAPS, FREE_CAP]}
    # Solved from the least constrained down: the highest cap cold, every other warm from the cap above it.
    assert summaries["e0.8"].warm_start_from == ""
    assert summaries["e0.38"].warm_start_from == "e0.4"
    with h5py.File(out, "r") as f:
        g = f[FIT_GROUP]
        coefficients = np.asarray(g.attrs["coefficients"])
        ids = [v.decode() if isinstance(v, bytes) else v for v in g.attrs["case_ids"]]
        binding = dict(zip(ids, np.asarray(g.attrs["binding"]).astype(bool), strict=True))
        assert list(g.attrs["domain_kwh"]) == [0.38, 0.48]
        assert int(g.attrs["n_points"]) == 6 and int(g.attrs["degree"]) == 4 and coefficients.size == 5
        assert g.attrs["unconstrained_lap_s"] == pytest.approx(summaries["e0.8"].lap_time_s)
        assert g.attrs["unconstrained_energy_kwh"] == pytest.approx(summaries["e0.8"].energy_kwh)
    assert binding == {cid: cid != "e0.8" for cid in ids}
    # The fit is the least-squares quartic through the binding points only.
    used = np.array([summaries[f"e{c:g}"].energy_kwh for c in BINDING_CAPS])
    lap = np.array([summaries[f"e{c:g}"].lap_time_s for c in BINDING_CAPS])
    np.testing.assert_allclose(coefficients, np.polyfit(used, lap, 4), rtol=1e-6)
    assert "t_lap = " in stdout and "e0.8 (0.718 of 0.8 kWh)" in stdout
    # race-plan reads it (the same reader as --curve).
    curve = read_fit(out)
    assert curve.domain_kwh == (0.38, 0.48)
    code, plan_out, err = cli("race-plan", "--curve", out, "--energy-kwh", "30", "--json")
    assert code == 0, err
    assert json.loads(plan_out)["laps"] > 0


def test_fit_command_prints_refits_and_plot_draws_it(cli, fake_problem, write_study, tmp_path):
    out = tmp_path / "fitcmd.h5"
    assert cli("sweep", "energy", write_study(BASE, name="fitcmd"), "--caps", CAPS, "--out", out)[0] == 0
    stored = read_fit(out)
    code, stdout, err = cli("fit", out, "--json")
    assert code == 0, err
    data = json.loads(stdout)
    assert data["action"] == "stored" and data["coefficients"] == pytest.approx(list(stored.coefficients))
    assert [p["binding"] for p in data["points"]].count(False) == 1
    code, stdout, err = cli("fit", out, "--degree", "2", "--json")
    assert code == 0, err
    assert json.loads(stdout)["action"] == "fitted"
    refit = read_fit(out)
    assert refit.degree == 2 and refit.domain_kwh == (0.38, 0.48)
    assert len(results.read_summaries(out)) == 7  # the cases survive the atomic rewrite
    code, stdout, err = cli("plot", out, "-o", tmp_path / "fig")
    assert code == 0, err
    png = tmp_path / "fig" / "fitcmd_energy_fit.png"
    assert f"wrote {png}" in stdout and png.read_bytes()[:4] == b"\x89PNG"


def test_serial_local_parallel_and_dask_agree(fake_problem, write_study, tmp_path, monkeypatch):
    """Lap times that depend on the warm-start chain (as the real OCP's local optima do) still come out the
    same serially, with two local workers and on a two-worker Dask cluster: the chains are fixed by the
    sweep, not by the workers."""
    import distributed  # the cluster extra, which `make test` installs: without it this fails, it does not skip

    monkeypatch.setenv("FE_FAKE_LOCAL_OPTIMA", "1")
    study = write_study(BASE, name="par")
    caps = [*BINDING_CAPS, FREE_CAP]
    serial = fit_sweep(run_sweep(build_sweep(study, "energy", values=caps), tmp_path / "serial.h5"))
    assert len(fake_problem.calls) >= len(caps)
    local = fit_sweep(run_sweep(build_sweep(study, "energy", values=caps), tmp_path / "local.h5", workers=2))
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cl:
        dask = fit_sweep(run_sweep(build_sweep(study, "energy", values=caps), tmp_path / "dask.h5",
                                   scheduler=cl.scheduler_address))
    ref = _laps(serial.path)
    # Seven points, chains of at most five: two chains, two cold starts, in every run.
    assert sum(not s.warm_start_from for s in serial.summaries.values()) == 2
    # The path dependence is there, so agreeing means solving the same chains: each point solved cold on its
    # own gives the two cold-started points' laps and another (slower) lap for the five warm-started ones.
    alone = _laps(run_study(build_sweep(study, "energy", values=caps).study, tmp_path / "alone.h5", chain_cases=1,
                            polish=False).path)
    for cid, s in serial.summaries.items():
        if s.warm_start_from:
            assert ref[cid] > alone[cid] * (1 + 5e-4), cid
        else:
            assert ref[cid] == pytest.approx(alone[cid], rel=1e-12), cid
    for run in (local, dask):
        assert _laps(run.path) == ref
        assert {k: s.warm_start_from for k, s in run.summaries.items()} == \
            {k: s.warm_start_from for k, s in serial.summaries.items()}
        assert run.run.polished == serial.run.polished
        np.testing.assert_allclose(run.fit.curve.coefficients, serial.fit.curve.coefficients, rtol=1e-12)


def test_boundary_polish_replaces_a_slower_cold_start(fake_problem, write_study, tmp_path, monkeypatch):
    """A chain that started cold on a slower local optimum (the fake: cold solves below 0.43 kWh land 5 %
    slow) is re-solved from the chain beside it, and the faster laps replace it all the way down."""
    monkeypatch.setenv("FE_FAKE_LOCAL_OPTIMA", "0.43:0.05")
    study = write_study(BASE, name="polish")
    caps = [*BINDING_CAPS, FREE_CAP]
    sweep = build_sweep(study, "energy", values=caps)
    unpolished = run_study(sweep.study, tmp_path / "raw.h5", polish=False)
    run = fit_sweep(run_sweep(build_sweep(study, "energy", values=caps), tmp_path / "polished.h5"))
    raw, laps = _laps(unpolished.path), _laps(run.path)
    # Chains: 0.8, 0.48, 0.46, 0.44 then 0.42 (cold, slow), 0.4, 0.38.
    assert run.run.polished == ["e0.42", "e0.4", "e0.38"]
    for cid in ("e0.42", "e0.4", "e0.38"):
        assert laps[cid] < raw[cid] * (1 - 0.04)
        assert run.summaries[cid].warm_start_from  # stored with the start it came from
    assert all(laps[c] == raw[c] for c in raw if c not in run.run.polished)
    # The jump at the chain boundary is gone: 0.42 -> 0.44 kWh gains about what 0.44 -> 0.46 does.
    ordered = [laps[f"e{c:g}"] for c in BINDING_CAPS]
    assert all(a > b for a, b in zip(ordered, ordered[1:], strict=False))
    assert raw["e0.42"] - raw["e0.44"] > 3 * (raw["e0.44"] - raw["e0.46"])
    assert laps["e0.42"] - laps["e0.44"] < 2 * (laps["e0.44"] - laps["e0.46"])


def test_interrupted_sweep_resumes_and_then_fits(cli, fake_problem, write_study, tmp_path):
    study = write_study(BASE, name="resume")
    out = tmp_path / "resume.h5"
    fake_problem.interrupt_at = 3
    code, _, err = cli("sweep", "energy", study, "--caps", CAPS, "--out", out)
    assert code == 130 and "resume" in err and "Traceback" not in err
    assert len(results.read_summaries(out)) == 2
    with h5py.File(out, "r") as f:
        assert FIT_GROUP not in f
    fake_problem.interrupt_at = None
    fake_problem.calls.clear()
    code, _, err = cli("sweep", "energy", study, "--caps", CAPS, "--out", out)
    assert code == 0, err
    assert len(fake_problem.calls) == 5  # seven points, two stored
    assert all(warm is not None for _, warm in fake_problem.calls)  # warm from the stored ones
    assert read_fit(out).n_points == 6
    fake_problem.calls.clear()
    assert cli("sweep", "energy", study, "--caps", CAPS, "--out", out)[0] == 0
    assert fake_problem.calls == []


def test_solve_and_sweep_share_cases(cli, fake_problem, write_study, tmp_path):
    """A study whose [grid] holds the caps: `solve` stores them, `sweep energy` reuses them and fits."""
    grid = BASE + "[grid]\nenergy_cap_kwh = [" + CAPS + "]\n"
    study = write_study(grid, name="shared")
    out = tmp_path / "shared.h5"
    assert cli("solve", study, "--out", out)[0] == 0
    fake_problem.calls.clear()
    code, _, err = cli("sweep", "energy", study, "--out", out)
    assert code == 0, err
    assert fake_problem.calls == [] and read_fit(out).n_points == 6


def test_sweep_param_car_mass_slows_the_lap(cli, fake_problem, write_study, tmp_path):
    out = tmp_path / "mass.h5"
    code, _, err = cli("sweep", "param", "car.mass_kg", write_study(BASE, name="mass"), "--values", "800,1000",
                       "--out", out)
    assert code == 0, err
    s = {x.case_id: x for x in results.read_summaries(out)}
    assert set(s) == {"mass_kg_800", "mass_kg_1000"}
    assert s["mass_kg_1000"].lap_time_s > s["mass_kg_800"].lap_time_s + 0.1
    assert s["mass_kg_1000"].spec["car"]["mass_kg"] == 1000.0
    assert s["mass_kg_1000"].spec["car_overrides"] == {"mass_kg": 1000.0}


def test_sweep_param_case_field_and_default_output(cli, fake_problem, write_study, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, _, err = cli("sweep", "param", "resistance_scale", write_study(BASE, name="res"), "--from", "0.5",
                       "--to", "1.5", "--step", "0.5")
    assert code == 0, err
    s = {x.case_id: x for x in results.read_summaries(tmp_path / "results" / "res_resistance_scale.h5")}
    assert list(s) == ["r0.5", "r1", "r1.5"]
    # More resistance, more heat: the battery warms more over the same lap.
    assert s["r0.5"].delta_t_k < s["r1"].delta_t_k < s["r1.5"].delta_t_k
    assert s["r1.5"].lap_time_s == pytest.approx(s["r0.5"].lap_time_s)


@pytest.mark.parametrize("field, values, ids", [
    ("regen_share", "0.6,0.9", ["kr0.6", "kr0.9"]),
    ("brake_bias_front", "0.55,0.65", ["kb0.55", "kb0.65"]),
    ("entropic_scale", "0.5,1.5", ["dudt0.5", "dudt1.5"]),
    ("low_soc_resistance_factor", "1,2", ["rlow1", "rlow2"]),
])
def test_sweep_param_the_new_case_fields(cli, fake_problem, write_study, tmp_path, field, values, ids):
    """The regeneration and battery-shape parameters are case fields: one problem, re-solved per value."""
    out = tmp_path / f"{field}.h5"
    code, _, err = cli("sweep", "param", field, write_study(BASE, name=field), "--values", values, "--out", out)
    assert code == 0, err
    s = {x.case_id: x for x in results.read_summaries(out)}
    assert list(s) == ids
    assert [s[i].spec[field] for i in ids] == [float(v) for v in values.split(",")]
    assert fake_problem.builds == 1
    assert {getattr(c, field) for c, _ in fake_problem.calls} == {float(v) for v in values.split(",")}


def test_thermal_sweep_caps_the_temperature_rise(cli, fake_problem, write_study, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, _, err = cli("sweep", "thermal", write_study(BASE, name="th"), "--caps", "0.2,0.25,none")
    assert code == 0, err
    s = {x.case_id: x for x in results.read_summaries(tmp_path / "results" / "th_thermal.h5")}
    assert s["dtnone"].delta_t_k > 0.25
    assert s["dt0.2"].delta_t_k <= 0.2 + 1e-6 and s["dt0.25"].delta_t_k <= 0.25 + 1e-6
    assert s["dt0.2"].lap_time_s > s["dt0.25"].lap_time_s > s["dtnone"].lap_time_s
    assert s["dt0.25"].warm_start_from == "dtnone"


def test_value_range_rounds_to_the_grid():
    assert value_range("1.2", "2.1", "0.1") == [1.2, 1.3, 1.4, 1.5, 1.6, 1.7, 1.8, 1.9, 2.0, 2.1]
    assert value_range("1", "1.25", "0.1") == [1.0, 1.1, 1.2]


TWO_CASES = BASE + '[[cases]]\nid = "a"\n[[cases]]\nid = "b"\nsoc0 = 0.5\n'


@pytest.mark.parametrize("argv, match", [
    (["sweep", "energy", "{dir}/missing.toml", "--caps", "1"], "missing.toml: study file not found"),
    (["sweep", "energy", "{study}", "--caps", "0.4,abc"], "--caps: energy_cap_kwh[1] = 'abc'"),
    (["sweep", "energy", "{study}", "--caps", "0.4,-1"], "greater than 0"),
    (["sweep", "energy", "{study}", "--caps", "0.4,0.4"], "given twice"),
    (["sweep", "energy", "{study}", "--caps", "0.4,"], "empty entry"),
    (["sweep", "energy", "{study}", "--from", "0.5", "--to", "0.4", "--step", "0.1"], "--to is below --from"),
    (["sweep", "energy", "{study}", "--from", "0.4", "--to", "0.5"], "without --step"),
    (["sweep", "energy", "{study}", "--caps", "0.4", "--from", "0.3"], "--caps and --from both given"),
    (["sweep", "energy", "{study}"], "no values to sweep"),
    (["sweep", "energy", "{study}", "--caps", "0.4", "--workers", "0"], "--workers: '0' is not allowed"),
    (["sweep", "energy", "{study}", "--caps", "0.4", "--scheduler", "localhost"], "tcp://HOST:PORT"),
    (["sweep", "energy", "{two}", "--caps", "0.4"], "choose it with --case ID"),
    (["sweep", "energy", "{two}", "--caps", "0.4", "--case", "c"], "--case 'c': not a case"),
    (["sweep", "param", "nonsense", "{study}", "--values", "1"], "'nonsense' is not a case field"),
    (["sweep", "param", "car.nonsense", "{study}", "--values", "1"], "car.nonsense: unknown car parameter"),
    (["sweep", "param", "car.mass_kg", "{study}", "--values", "heavy"], "not a number"),
    (["sweep", "param", "car.mass_kg", "{study}", "--values", "-5"], "mass_kg = -5"),
    (["sweep", "param", "soc0", "{study}", "--values", "0.5,1.5"], "soc0[1] = 1.5"),
    (["sweep", "param", "regen_share", "{study}", "--values", "0.5,1.1"], "regen_share[1] = 1.1"),
    (["sweep", "param", "brake_bias_front", "{study}", "--values", "0"], "brake_bias_front[0] = 0"),
    (["sweep", "param", "car.regen_share", "{kr}", "--values", "0.5"],
     "the study sets the case field regen_share = 0.7, which replaces the car's"),
    (["sweep", "param", "car.cooling_scale", "{cool}", "--values", "2"],
     "the study sets the case field cooling_scale = 1.5, which replaces the car's"),
    (["fit", "{dir}/none.h5"], "none.h5: no such file"),
    (["fit", "{study}", "--degree", "0"], "--degree: '0' is not allowed"),
])
def test_bad_input_is_one_line_and_exit_2(cli, fake_problem, write_study, tmp_path, argv, match):
    paths = {"study": write_study(BASE, name="bad"), "two": write_study(TWO_CASES, name="two"), "dir": tmp_path,
             "kr": write_study(BASE + "regen_share = 0.7\n", name="kr"),
             "cool": write_study(BASE + "cooling_scale = 1.5\n", name="cool")}
    code, _, err = cli(*(a.format(**paths) for a in argv))
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and err.startswith("error: ") and match in err, err
    assert fake_problem.calls == []


def test_fit_with_too_few_binding_points_is_exit_1_then_fit_says_why(cli, fake_problem, write_study, tmp_path):
    out = tmp_path / "few.h5"
    code, _, err = cli("sweep", "energy", write_study(BASE, name="few"), "--caps", "0.4,0.44,0.8", "--out", out)
    assert code == 1 and "no energy fit written" in err and "at least 5" in err
    code, _, err = cli("fit", out)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "at least 5" in err


@pytest.mark.slow
def test_real_sweep_on_the_test_circuit_gives_a_falling_curve(cli, write_study, tmp_path):
    """The real lap OCP, test_circuit at 40 intervals: lap time falls as the cap rises, and so does the fit.

    Three caps and a quadratic keep it short; a quartic through few points of a coarse mesh follows the
    solver's millisecond noise and can wiggle between them.
    """
    study = write_study(BASE, name="real_sweep", intervals=40)
    out = tmp_path / "real_sweep.h5"
    t0 = time.perf_counter()
    code, stdout, err = cli("sweep", "energy", study, "--caps", "0.8,0.9,1.0", "--degree", "2", "--out", out)
    elapsed = time.perf_counter() - t0
    assert code == 0, err
    s = {x.case_id: x for x in results.read_summaries(out)}
    laps = [s[cid].lap_time_s for cid in ("e0.8", "e0.9", "e1")]
    assert all(x.status in ("optimal", "acceptable") for x in s.values())
    assert all(abs(s[f"e{c:g}"].energy_kwh - c) < 0.005 for c in (0.8, 0.9, 1.0))  # every cap binds
    assert laps[0] > laps[1] > laps[2], laps
    curve = read_fit(out)
    assert curve.domain_kwh == (0.8, 1.0) and curve.is_decreasing()
    assert np.all(np.diff(curve.lap_time_s(np.linspace(0.8, 1.0, 21))) < 0)
    print(f"real sweep: {elapsed:.1f} s wall; laps {[round(x, 3) for x in laps]}; {curve.format()}")
    # A restructure moves no result: the sweep agrees with its snapshot within the spread measured across
    # environments (tests/tolerances.py; a change meant to move results regenerates it with
    # FE_UPDATE_SNAPSHOT=1 and says so in its commit).  The fit is compared by its values at the caps: a
    # quadratic's coefficients through three points amplify the laps' spread a hundredfold.
    caps = np.array([0.8, 0.9, 1.0])
    got = {"lap_time_s": laps, "energy_kwh": [s[c].energy_kwh for c in ("e0.8", "e0.9", "e1")],
           "delta_t_k": [s[c].delta_t_k for c in ("e0.8", "e0.9", "e1")],
           "fit_lap_time_s": list(curve.lap_time_s(caps))}
    if os.environ.get("FE_UPDATE_SNAPSHOT"):
        SNAPSHOT.write_text(json.dumps(got, indent=1) + "\n")
    want = json.loads(SNAPSHOT.read_text())
    rtol = {"lap_time_s": LAP_TIME_REL, "fit_lap_time_s": LAP_TIME_REL, "energy_kwh": ENERGY_REL,
            "delta_t_k": DELTA_T_REL}
    assert set(want) == set(rtol), "the snapshot's quantities changed: regenerate it (FE_UPDATE_SNAPSHOT=1)"
    for key, values in want.items():
        np.testing.assert_allclose(got[key], values, rtol=rtol[key], err_msg=key)
