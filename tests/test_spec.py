"""Study specs: validation (one line, exit 2, through the CLI), grid expansion, case ids and resolution."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fe_strategy.errors import UserError
from fe_strategy.model.parameters import base_values
from fe_strategy.ocp.conditions import PARAMETERS, LapConditions, Phase
from fe_strategy.ocp.mesh import Mesh
from fe_strategy.study.spec import expand_cases, grid_case_id, load_study, parse_study, resolve_study

REPO = Path(__file__).resolve().parents[1]
from fe_strategy.data.track import TRACKS_DIR  # noqa: E402

GOOD = """\
[defaults]
t_ambient_c = 25.0
[[cases]]
id = "ref1"
power_mode = "race"
"""

# (name, study text after the [mesh] table, words the one-line error must contain)
BAD_SPECS = [
    ("malformed_toml", "[[cases]]\nid = \"a\"\nsoc0 = = 1\n", ["not valid TOML"]),
    ("unknown_top_key", GOOD + "colour = \"red\"\n", ["colour", "unknown key"]),
    ("unknown_case_key", "[[cases]]\nid = \"a\"\nsoc = 0.5\n", ["cases[0]", "soc", "unknown key"]),
    ("unknown_mesh_key", GOOD.replace("[defaults]", "smooth = 1\n[defaults]"), ["mesh.smooth", "unknown key"]),
    ("soc_above_one", "[[cases]]\nid = \"a\"\nsoc0 = 1.5\n", ["cases[0]", "'a'", "soc0", "1.5", "[0, 1]"]),
    ("soc_as_text", "[[cases]]\nid = \"a\"\nsoc0 = \"full\"\n", ["soc0", "valid number"]),
    ("ambient_too_hot", GOOD.replace("25.0", "95.0"), ["defaults.t_ambient_c", "95", "[-20, 80]"]),
    ("battery_too_cold", "[[cases]]\nid = \"a\"\nt_batt0_c = -40\n", ["t_batt0_c", "-40", "[-20, 80]"]),
    ("resistance_zero", "[[cases]]\nid = \"a\"\nresistance_scale = 0\n", ["resistance_scale", "(0, 5]"]),
    ("resistance_huge", "[[cases]]\nid = \"a\"\nresistance_scale = 6\n", ["resistance_scale", "(0, 5]"]),
    ("regen_share_above_one", "[[cases]]\nid = \"a\"\nregen_share = 1.2\n", ["regen_share", "[0, 1]"]),
    ("brake_bias_zero", "[[cases]]\nid = \"a\"\nbrake_bias_front = 0\n", ["brake_bias_front", "(0, 1]"]),
    ("entropic_scale_huge", "[[cases]]\nid = \"a\"\nentropic_scale = 3.5\n", ["entropic_scale", "[0, 3]"]),
    ("low_soc_factor_small", "[[cases]]\nid = \"a\"\nlow_soc_resistance_factor = 0.4\n",
     ["low_soc_resistance_factor", "[0.5, 3]"]),
    ("energy_cap_negative", "[[cases]]\nid = \"a\"\nenergy_cap_kwh = -1.0\n", ["energy_cap_kwh", "-1.0"]),
    ("delta_t_cap_zero", "[[cases]]\nid = \"a\"\ndelta_t_cap_k = 0\n", ["delta_t_cap_k", "greater than 0"]),
    ("bad_power_mode", "[[cases]]\nid = \"a\"\npower_mode = \"turbo\"\n", ["power_mode", "turbo", "race"]),
    ("two_power_fields", "[[cases]]\nid = \"a\"\npower_mode = \"race\"\npower_limit_kw = 150\n",
     ["power_mode and power_limit_kw"]),
    ("missing_id", "[[cases]]\nsoc0 = 1.0\n", ["cases[0].id", "required"]),
    ("bad_id", "[[cases]]\nid = \"a b\"\n", ["id", "'a b'", "not a valid case id"]),
    ("duplicate_ids", "[[cases]]\nid = \"a\"\n[[cases]]\nid = \"a\"\n", ["'a'", "twice"]),
    ("grid_duplicates_case", "[[cases]]\nid = \"e1.4\"\n[grid]\nenergy_cap_kwh = [1.4]\n", ["'e1.4'", "twice"]),
    ("grid_empty", "[grid]\nenergy_cap_kwh = []\n", ["grid.energy_cap_kwh", "empty"]),
    ("grid_not_a_list", "[grid]\nenergy_cap_kwh = 1.4\n", ["grid.energy_cap_kwh", "valid list"]),
    ("grid_unknown_field", "[grid]\nenergy_kwh = [1.4]\n", ["grid.energy_kwh", "unknown case field"]),
    ("grid_bad_value", "[grid]\nsoc0 = [1.0, 2.0]\n", ["grid.soc0[1]", "2.0", "[0, 1]"]),
    ("no_cases", "[defaults]\nsoc0 = 1.0\n", ["no cases"]),
    ("phase_backwards", GOOD + "[[phases]]\ns_start_m = 100\ns_end_m = 50\n", ["phases[0]", "s_end_m"]),
    ("phase_beyond_lap", GOOD + "[[phases]]\ns_start_m = 100\ns_end_m = 5000\n", ["phases[0].s_end_m", "lap length"]),
    ("unknown_car_parameter", GOOD + "[car_overrides]\nmass_kgs = 950\n", ["car_overrides.mass_kgs", "unknown"]),
    ("car_override_out_of_range", GOOD + "[car_overrides]\nmass_kg = -5\n", ["car_overrides", "mass_kg"]),
]


@pytest.mark.parametrize("name,body,words", BAD_SPECS, ids=[b[0] for b in BAD_SPECS])
def test_bad_spec_is_one_line_exit_2(cli, write_study, tmp_path, name, body, words):
    study = write_study(body, name="bad")
    code, out, err = cli("solve", study, "--out", tmp_path / "bad.h5")
    assert code == 2, (out, err)
    assert "Traceback" not in err + out
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert str(study) in lines[0]
    for word in words:
        assert word in lines[0], lines[0]
    assert not (tmp_path / "bad.h5").exists()  # nothing solved, nothing written


@pytest.mark.parametrize("key,value,words", [
    ("track", "\"monza\"", ["track", "monza", "known circuits"]),
    ("track", "\"missing_track.csv\"", ["track", "missing_track.csv", "not found"]),
    ("car", "\"gen9\"", ["car", "gen9", "shipped cars"]),
])
def test_unknown_track_or_car(cli, tmp_path, key, value, words):
    text = f"name = \"x\"\ntrack = \"test_circuit\"\ncar = \"gen2\"\n{GOOD}".replace(f"{key} = ", f"{key}_old = ", 1)
    text = f"{key} = {value}\n" + text.replace(f"{key}_old = ", "# ", 1)
    study = tmp_path / "x.toml"
    study.write_text(text)
    code, out, err = cli("solve", study, "--out", tmp_path / "x.h5")
    assert code == 2 and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    for word in words:
        assert word in err, err
    assert str(study) in err


@pytest.mark.parametrize("args,words", [
    (["--workers", "0"], ["--workers", "'0'"]),
    (["--workers", "two"], ["--workers", "'two'"]),
    (["--mesh-intervals", "3"], ["--mesh-intervals", "[8, 20000]"]),
])
def test_bad_options_are_one_line(cli, write_study, tmp_path, args, words):
    code, _, err = cli("solve", write_study(GOOD), "--out", tmp_path / "o.h5", *args)
    assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1
    for word in words:
        assert word in err


def test_missing_study_file(cli, tmp_path):
    code, _, err = cli("solve", tmp_path / "nope.toml")
    assert code == 2 and "nope.toml" in err and "not found" in err and len(err.strip().splitlines()) == 1


def test_grid_expansion_ids_and_order():
    spec = parse_study({
        "name": "g", "track": "test_circuit", "car": "gen2",
        "defaults": {"t_ambient_c": 30.0, "energy_cap_kwh": 1.6},
        "cases": [{"id": "base"}],
        "grid": {"soc0": [1.0, 0.5, 0.1], "energy_cap_kwh": [1.4, "none"]},
    })
    cases = expand_cases(spec)
    ids = [cid for cid, _ in cases]
    assert ids == ["base", "soc1_e1.4", "soc1_enone", "soc0.5_e1.4", "soc0.5_enone", "soc0.1_e1.4", "soc0.1_enone"]
    fields = dict(cases)
    assert fields["base"] == {"t_ambient_c": 30.0, "energy_cap_kwh": 1.6}
    # grid values override the defaults; "none" switches the cap off
    assert fields["soc0.5_e1.4"] == {"t_ambient_c": 30.0, "energy_cap_kwh": 1.4, "soc0": 0.5}
    assert fields["soc0.1_enone"]["energy_cap_kwh"] is None
    assert grid_case_id({"power_mode": "qualifying", "t_ambient_c": 35}) == "qualifying_ta35"
    assert grid_case_id({"delta_t_cap_k": 0.67, "resistance_scale": 1.2}) == "dt0.67_r1.2"
    assert grid_case_id({"car": "/some/where/gen3-paper.toml"}) == "gen3-paper"


def test_resolution_to_lap_conditions():
    spec = parse_study({
        "name": "r", "track": "test_circuit", "car": "gen2",
        "defaults": {"t_ambient_c": 30.0, "power_mode": "qualifying"},
        "cases": [{"id": "a"}, {"id": "b", "power_limit_kw": 150.0, "t_batt0_c": 43.0, "soc0": 0.5,
                                "energy_cap_kwh": 1.6, "delta_t_cap_k": 1.5, "resistance_scale": 1.2},
                  {"id": "c", "power_mode": "race", "cooling_scale": 2.0, "lap_time_max_s": 100}],
        "phases": [{"s_start_m": 100.0, "s_end_m": 300.0, "power_mode": "attack", "name": "attack zone"},
                   {"s_start_m": 500.0, "s_end_m": 600.0, "speed_cap_kmh": 80.0}],
    })
    study = resolve_study(spec)
    a, b, c = study.cases
    car = a.car
    # Left unset, the model parameters (mass, aero, battery scales, ...) are the car's own values.
    car_values = base_values(car)
    assert car_values["cooling_scale"] == car.cooling.cooling_scale and car_values["mass_kg"] == car.body.mass_kg
    assert a.conditions == LapConditions(power_mode="qualifying", power_limit_kw=car.power_limit_kw("qualifying"),
                                         soc0=1.0, t_batt0_c=30.0, t_ambient_c=30.0, **car_values)
    assert a.fields["power_mode"] == "qualifying" and a.fields["t_batt0_c"] == 30.0  # battery at the ambient
    assert b.conditions == LapConditions(power_limit_kw=150.0, energy_cap_kwh=1.6, delta_t_cap_k=1.5, soc0=0.5,
                                         t_batt0_c=43.0, t_ambient_c=30.0, **{**car_values, "resistance_scale": 1.2})
    assert b.fields["power_mode"] is None  # the limit was given directly, replacing the defaults' mode
    assert c.conditions.power_limit_kw == car.power_limit_kw("race")
    assert c.conditions.cooling_scale == 2.0 and c.conditions.lap_time_max_s == 100.0
    assert study.mesh == Mesh(intervals=Mesh().intervals, degree=Mesh().degree)  # the OCP's default mesh
    assert a.phases == (Phase(100.0, 300.0, power_limit_kw=car.power_limit_kw("attack"), name="attack zone"),
                        Phase(500.0, 600.0, speed_cap_kmh=80.0, name="phase2"))


def test_regeneration_and_battery_shape_are_case_fields_and_nlp_parameters():
    """regen_share, brake_bias_front, entropic_scale and low_soc_resistance_factor: the car's values unless set,
    set per case (or per grid value), and NLP parameters: they reach the parameter vector, in PARAMETERS order."""
    spec = parse_study({
        "name": "k", "track": "test_circuit", "car": "gen3-paper",
        "cases": [{"id": "car"}, {"id": "set", "regen_share": 0.4, "brake_bias_front": 0.7, "entropic_scale": 1.5,
                                  "low_soc_resistance_factor": 2.0}],
        "grid": {"regen_share": [0.5, "none"]},
    })
    study = resolve_study(spec)
    by_id = {c.case_id: c for c in study.cases}
    assert set(by_id) == {"car", "set", "kr0.5", "krnone"}
    car = by_id["car"].car
    own = by_id["car"].conditions
    assert (own.regen_share, own.brake_bias_front, own.entropic_scale, own.low_soc_resistance_factor) == \
        (car.driveline.regen_share, car.driveline.brake_bias_front, car.battery.entropic_scale,
         car.battery.low_soc_resistance_factor)
    assert own.regen_share == 0.65   # sec. 4.4
    assert by_id["krnone"].conditions.regen_share == 0.65 and by_id["kr0.5"].conditions.regen_share == 0.5
    params = dict(zip(PARAMETERS, by_id["set"].conditions.params(car), strict=True))
    assert (params["regen_share"], params["brake_bias_front"], params["entropic_scale"],
            params["low_soc_resistance_factor"]) == (0.4, 0.7, 1.5, 2.0)
    # What the NLP's parameters make of the car, for guesses and checks outside the NLP.
    moved = by_id["set"].conditions.car(car)
    assert (moved.driveline.regen_share, moved.driveline.brake_bias_front, moved.battery.entropic_scale,
            moved.battery.low_soc_resistance_factor) == (0.4, 0.7, 1.5, 2.0)


def test_resistance_factor_multiplies_the_resistance_scale_in_use():
    """sec. 4.3.3's R + 20 % on a fitted car: the NLP's scale is the car's (or the case's) times the factor."""
    spec = parse_study({"name": "r", "track": "test_circuit", "car": "gen2-fit",
                        "cases": [{"id": "car"}, {"id": "up", "resistance_factor": 1.2},
                                  {"id": "set", "resistance_scale": 0.5, "resistance_factor": 1.2}]})
    by_id = {c.case_id: c for c in resolve_study(spec).cases}
    car = by_id["car"].car
    fitted = car.battery.resistance_scale
    assert fitted != 1.0   # a fitted car: a factor and an absolute scale of 1.2 differ
    scales = {cid: dict(zip(PARAMETERS, c.conditions.params(car), strict=True))["resistance_scale"]
              for cid, c in by_id.items()}
    assert scales == pytest.approx({"car": fitted, "up": 1.2 * fitted, "set": 0.6})
    assert by_id["up"].conditions.car(car).battery.resistance_scale == pytest.approx(1.2 * fitted)
    with pytest.raises(UserError, match="resistance_factor"):
        resolve_study(parse_study({"name": "r", "track": "test_circuit", "car": "gen2",
                                   "cases": [{"id": "bad", "resistance_factor": 0.0}]}))


def test_mesh_override_and_car_overrides():
    spec = parse_study({"name": "m", "track": "test_circuit", "car": "gen2", "mesh": {"intervals": 50, "degree": 2},
                        "cases": [{"id": "a"}, {"id": "b", "car": "gen3-paper"}],
                        "car_overrides": {"mass_kg": 950.0}})
    study = resolve_study(spec, mesh_intervals=12)
    assert (study.mesh.intervals, study.mesh.degree) == (12, 2)
    assert study.cases[0].car.body.mass_kg == 950.0
    assert study.cases[1].car.name == "gen3-paper" and study.cases[1].car.body.mass_kg == 950.0
    assert study.cases[1].fields["car"] == "gen3-paper"


def test_relative_track_path_is_relative_to_the_study(tmp_path):
    (tmp_path / "sub").mkdir()
    src = TRACKS_DIR / "test_circuit.toml"
    (tmp_path / "sub" / "my_circuit.toml").write_text(src.read_text().replace('name = "test_circuit"',
                                                                               'name = "my_circuit"'))
    study = tmp_path / "sub" / "s.toml"
    study.write_text('name = "s"\ntrack = "my_circuit.toml"\ncar = "gen2"\n[[cases]]\nid = "a"\n')
    resolved = resolve_study(load_study(study), study)
    assert resolved.track.name == "my_circuit"
    assert resolved.track_ref == str((tmp_path / "sub" / "my_circuit.toml").resolve())


def test_reference_study_is_table_5():
    path = REPO / "studies" / "reference.toml"
    study = resolve_study(load_study(path), path)
    # The calibrated circuit and car (docs/correlation.md): Marrakesh with the fitted width, gen2 fitted.
    assert study.name == "reference" and study.track.name == "marrakesh-fit"
    assert [c.case_id for c in study.cases] == ["ref1", "ref2"]
    ref1, ref2 = (c.conditions for c in study.cases)
    assert (ref1.power_limit_kw, ref2.power_limit_kw) == (200.0, 250.0)
    for cond in (ref1, ref2):
        assert cond.energy_cap_kwh is None and cond.delta_t_cap_k is None and cond.lap_time_max_s is None
        assert cond.t_ambient_c == 25.0 and cond.t_batt0_c == 25.0 and cond.soc0 == 1.0
        assert cond.resistance_scale == study.cases[0].car.battery.resistance_scale   # the car's fitted scale
    assert study.cases[0].car.name == "gen2-fit"
    assert study.mesh == Mesh()


def test_name_defaults_to_the_file_stem(tmp_path):
    path = tmp_path / "my-study.toml"
    path.write_text('track = "test_circuit"\ncar = "gen2"\n[[cases]]\nid = "a"\n')
    assert load_study(path).name == "my-study"


def test_parse_errors_are_user_errors():
    with pytest.raises(UserError, match="soc0"):
        parse_study({"name": "x", "track": "t", "car": "c", "cases": [{"id": "a", "soc0": -0.1}]})


def test_paddle_torque_share_bounds_the_paddle_torque_per_solve():
    """The paddle's share is a bound of the paddle-torque variable: -share x the rear motor's per-wheel limit,
    the car's share unless the case sets one; the same car, no rebuild."""
    from fe_strategy.ocp import variables
    from fe_strategy.ocp.problem import LapProblem

    spec = parse_study({"name": "tp", "track": "test_circuit", "car": "gen2-fit",
                        "cases": [{"id": "car"}, {"id": "half", "paddle_torque_share": 0.5}]})
    study = resolve_study(spec)
    by_id = {c.case_id: c for c in study.cases}
    car = by_id["car"].car
    car_share = car.driveline.paddle_torque_share
    assert by_id["car"].conditions.paddle_torque_share == car_share != 0.5
    limit_nm = 0.5 * car.driveline.gear_ratio_rear * car.driveline.motor_rear_max_torque_nm
    problem = LapProblem(study.track, car, study.mesh, [])
    for cid, share in (("car", car_share), ("half", 0.5)):
        lower, upper = variables.node_bounds(("torque_regen",), problem.bound_context(by_id[cid].conditions), 4)
        assert np.all(lower == -share * limit_nm) and np.all(upper == 0.0)
    with pytest.raises(UserError, match="paddle_torque_share"):
        resolve_study(parse_study({"name": "tp", "track": "test_circuit", "car": "gen2",
                                   "cases": [{"id": "bad", "paddle_torque_share": 1.5}]}))
