"""Car files: the loader, the shipped cars, bad files, and the `fe-strategy car` commands."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

import fe_strategy.cli.car  # noqa: F401  (registers `car` on the app until the lead's _register does)
from fe_strategy.cli import main
from fe_strategy.data.cars import (
    AS_PRINTED_SIGN,
    CARS_DIR,
    DEFAULT_SOURCE,
    PAPER_RESULTS_SIGN,
    Car,
    load_car,
    shipped_cars,
)
from fe_strategy.errors import UserError

GEN2_TOML = (CARS_DIR / "gen2.toml").read_text()


def _cli(argv, capsys):
    """Run the CLI in-process; returns (exit code, stdout, stderr)."""
    try:
        main(argv)
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    out, err = capsys.readouterr()
    return code, out, err


# ---- shipped cars --------------------------------------------------------------------------------

def test_shipped_cars():
    assert set(shipped_cars()) == {"gen2", "gen2-fit", "gen3-paper", "gen3"}


@pytest.mark.parametrize("name", ["gen2", "gen2-fit", "gen3-paper", "gen3"])
def test_every_parameter_has_a_value_a_unit_and_a_source(name):
    car = load_car(name)
    assert car.name == name and car.description
    params = car.parameters()
    assert len(params) == len(car.parameter_names()) > 60
    for key, item in params.items():
        assert set(item) == {"value", "unit", "source"}, key
        assert math.isfinite(item["value"]), key
        assert item["unit"].strip(), key
        assert item["source"].strip(), key
        assert car.value(key) == item["value"]
    assert load_car(CARS_DIR / f"{name}.toml").parameters() == params     # by path, too


def test_gen2_holds_the_paper_values():
    car = load_car("gen2")
    assert car.body.mass_kg == 900.0                                         # Table 1
    front, rear = car.tyre_front, car.tyre_rear                               # Table 2
    assert (front.mu_x_max1, front.mu_x_max2, front.mu_y_max1, front.mu_y_max2) == (1.4, 1.12, 1.62, 1.3)
    assert (rear.mu_x_max1, rear.mu_x_max2, rear.mu_y_max1, rear.mu_y_max2) == (1.75, 1.4, 1.8, 1.45)
    for t in (front, rear):
        assert (t.fz_ref1_n, t.fz_ref2_n, t.kappa_max1, t.kappa_max2) == (2000.0, 6000.0, 0.11, 0.10)
        assert (t.alpha_max1_deg, t.alpha_max2_deg, t.shape_x, t.shape_y) == (9.0, 8.0, 1.9, 1.9)
    b = car.battery                                                            # Table A1
    assert (b.cells_series, b.battery_mass_kg, b.battery_cp_jkgk, b.coolant_mass_kg, b.coolant_cp_jkgk) == \
        (209.0, 317.0, 1015.0, 20.0, 1800.0)
    power = car.power                                                          # sec. 1
    assert (power.race_kw, power.attack_kw, power.qualifying_kw) == (200.0, 235.0, 250.0)
    assert not car.has_front_motor and car.driveline.diff_damping_front_nms == 0.0


def test_gen3_paper_differs_from_gen2_fit_only_where_sec_4_4_says():
    """'the vehicle specs of Gen 3 remain the same as Gen 2 except a front differential and 300 kW race
    power'; k_r = 0.65; the front MGU regenerates (sec. 1); 51 kWh (Table 1).  Everything else, aero, tyres,
    brake bias, battery and cooling included, is the fitted Gen2's (tools/carry_over.py)."""
    gen2, gen3p = load_car("gen2-fit").parameters(), load_car("gen3-paper").parameters()
    differ = {k for k in gen2 if gen2[k]["value"] != gen3p[k]["value"]}
    assert differ <= {"driveline.regen_share", "driveline.diff_damping_front_nms", "driveline.front_motor",
                      "driveline.motor_front_max_torque_nm", "driveline.regen_front_max_kw", "power.race_kw",
                      "power.attack_kw", "power.qualifying_kw", "battery.usable_energy_kwh"}
    assert {"driveline.diff_damping_front_nms", "driveline.front_motor", "power.race_kw"} <= differ
    assert gen3p["power.race_kw"]["value"] == 300.0 and gen3p["driveline.regen_share"]["value"] == 0.65
    assert gen3p["driveline.regen_rear_max_kw"]["value"] == gen2["driveline.regen_rear_max_kw"]["value"] == 250.0


@pytest.mark.parametrize("name, sign, fitted_by", [("gen2", -1.0, None), ("gen3", -1.0, None),
                                                   ("gen2-fit", 1.0, "paper_energy_heat_paddle.toml"),
                                                   ("gen3-paper", 1.0, "paper_energy_heat_paddle.toml")])
def test_reversible_heat_sign_of_each_shipped_car(name, sign, fitted_by):
    """The fitted cars use the sign of the paper's results (+1) and say which fit set their battery with it;
    gen2 and gen3 keep eq. 46 as printed, the sign their hand-set cooling was chosen with."""
    car = load_car(name)
    assert car.battery.reversible_heat_sign == sign
    source = car.battery.sources["reversible_heat_sign"]
    if fitted_by is None:
        assert sign == AS_PRINTED_SIGN and "as printed" in source
    else:
        assert "paper's results" in source and fitted_by in source
        assert fitted_by in car.battery.sources["resistance_scale"]
        assert fitted_by in car.cooling.sources["cooling_scale"]


def test_a_car_file_without_the_sign_gets_the_papers_results_sign(tmp_path):
    lines = [line for line in GEN2_TOML.splitlines() if not line.startswith("reversible_heat_sign")]
    path = tmp_path / "unsigned.toml"
    path.write_text("\n".join(lines) + "\n")
    car = load_car(path)
    assert car.battery.reversible_heat_sign == PAPER_RESULTS_SIGN == 1.0
    assert car.parameters()["battery.reversible_heat_sign"]["source"] == DEFAULT_SOURCE
    assert car.with_overrides({"reversible_heat_sign": -1.0}).battery.reversible_heat_sign == -1.0
    with pytest.raises(UserError, match="reversible_heat_sign.*allowed: \\+1"):
        car.with_overrides({"reversible_heat_sign": 0.0})


def test_overrides():
    car = load_car("gen2")
    heavy = car.with_overrides({"mass_kg": 950.0, "aero.drag_coefficient": 0.8}, source="sweep")
    assert heavy.body.mass_kg == 950.0 and heavy.aero.drag_coefficient == 0.8
    assert heavy.parameters()["body.mass_kg"]["source"] == "sweep"
    assert heavy.parameters()["body.cg_height_m"] == car.parameters()["body.cg_height_m"]
    assert car.body.mass_kg == 900.0                                          # the original is unchanged
    with pytest.raises(UserError, match="unknown"):
        car.with_overrides({"mass_lb": 2000.0})
    with pytest.raises(UserError, match="greater than 0"):
        car.with_overrides({"mass_kg": -1.0})


# ---- bad car files -------------------------------------------------------------------------------

def _edit(old: str, new: str) -> str:
    assert old in GEN2_TOML
    return GEN2_TOML.replace(old, new, 1)


MASS = 'mass_kg = { value = 900.0, source = "P: paper Table 1 (900 kg incl. driver)" }'
BAD_FILES = {
    "malformed": (_edit(MASS, 'mass_kg = { value = 900.0, source = "P" '), "not valid TOML"),
    "no_source": (_edit(MASS, "mass_kg = { value = 900.0 }"), "mass_kg"),
    "empty_source": (_edit(MASS, 'mass_kg = { value = 900.0, source = " " }'), "source must not be empty"),
    "bare_value": (_edit(MASS, "mass_kg = 900.0"), "needs a value and a source"),
    "unknown_key": (_edit(MASS, MASS + '\nmass_lb = { value = 1984.0, source = "x" }'), "body.mass_lb"),
    "unknown_table": (GEN2_TOML + '\n[bodywork]\nx = { value = 1.0, source = "x" }\n', "bodywork"),
    "negative_mass": (_edit(MASS, 'mass_kg = { value = -900.0, source = "x" }'), "body.mass_kg"),
    "nan_value": (_edit('lift_coefficient = { value = 1.50,', 'lift_coefficient = { value = nan,'),
                  "aero.lift_coefficient"),
    "text_value": (_edit(MASS, 'mass_kg = { value = "heavy", source = "x" }'), "body.mass_kg"),
    "share_above_one": (_edit("lateral_transfer_front_share = { value = 0.5,",
                              "lateral_transfer_front_share = { value = 1.5,"),
                        "lateral_transfer_front_share"),
    "equal_reference_loads": (_edit('fz_ref2_n = { value = 6000.0,', 'fz_ref2_n = { value = 2000.0,'),
                              "fz_ref2_n"),
    "missing_table": (GEN2_TOML.replace("[load_transfer]", "[load_transfer_x]"), "load_transfer"),
    "reversible_heat_sign_not_a_sign": (_edit("reversible_heat_sign = { value = -1.0,",
                                              "reversible_heat_sign = { value = 0.5,"),
                                        "battery.reversible_heat_sign: Value error, 0.5 is not allowed; allowed: +1"),
    "entropic_scale_above_3": (_edit("entropic_scale = { value = 1.0,", "entropic_scale = { value = 3.5,"),
                               "battery.entropic_scale"),
    "low_soc_factor_below_half": (_edit("low_soc_resistance_factor = { value = 1.0,",
                                        "low_soc_resistance_factor = { value = 0.2,"),
                                  "battery.low_soc_resistance_factor"),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_car_file_gives_one_clear_line(tmp_path, capsys, case):
    text, expect = BAD_FILES[case]
    path = tmp_path / f"{case}.toml"
    path.write_text(text)
    with pytest.raises(UserError):
        load_car(path)
    code, out, err = _cli(["car", "info", str(path)], capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("error: ") and str(path) in lines[0] and expect in lines[0]
    assert "Traceback" not in err + out


@pytest.mark.parametrize("arg, expect", [("gen5", "shipped cars: gen2, gen2-fit, gen3, gen3-paper"),
                                         ("no/such/car.toml", "car file not found")])
def test_unknown_car_name_or_file(capsys, arg, expect):
    code, out, err = _cli(["car", "info", arg], capsys)
    assert code == 2 and err.count("\n") == 1 and err.startswith("error: ") and expect in err
    assert "Traceback" not in err + out


def test_directory_is_not_a_car(tmp_path, capsys):
    code, _, err = _cli(["car", "info", str(tmp_path)], capsys)
    assert code == 2 and err.startswith("error: ") and "cannot read" in err


def test_real_entry_point_prints_no_traceback(tmp_path):
    path = tmp_path / "negative.toml"
    path.write_text(BAD_FILES["negative_mass"][0])
    code = "import fe_strategy.cli.car; from fe_strategy.cli import main; main()"
    proc = subprocess.run([sys.executable, "-c", code, "car", "info", str(path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr
    assert proc.stderr.startswith(f"error: {path}: body.mass_kg: ") and "greater than 0" in proc.stderr
    assert proc.stdout == ""


# ---- the `car` commands --------------------------------------------------------------------------

def test_car_list(capsys):
    code, out, _ = _cli(["car", "list"], capsys)
    assert code == 0
    for name in shipped_cars():
        assert name in out
    assert "Formula E Gen2 as in the paper" in out


def test_car_info_json(capsys):
    code, out, err = _cli(["car", "info", "gen2", "--json"], capsys)
    assert code == 0, err
    data = json.loads(out)                                     # one JSON object, nothing else
    assert isinstance(data, dict)
    car = load_car("gen2")
    assert data["parameters"] == car.parameters()
    perf = data["performance"]
    assert {"accel_0_100_s", "top_speed_kmh", "max_lateral_g"} <= set(perf)
    assert 2.0 < perf["accel_0_100_s"] < 4.0
    assert 230.0 < perf["top_speed_kmh"] < 320.0
    assert 1.4 < perf["max_lateral_g"] < 2.3


def test_car_info_table(capsys, tmp_path):
    path = tmp_path / "my-car.toml"
    path.write_text(_edit(MASS, 'mass_kg = { value = 950.0, source = "E: [heavier] driver" }'))
    code, out, err = _cli(["car", "info", str(path)], capsys)
    assert code == 0, err
    for section in Car.SECTIONS:
        assert f"[{section}]" in out
    assert "mass_kg" in out and "950" in out and "[heavier]" in out     # sources are printed verbatim
    assert "0-100 km/h" in out and "top speed" in out and "lateral" in out


def test_cli_module_has_no_physics():
    """The command module only loads, simulates through fe_strategy.model.simulate and prints."""
    source = Path(fe_strategy.cli.car.__file__).read_text()
    for word in ("casadi", "solve_ivp", "numpy"):
        assert word not in source
