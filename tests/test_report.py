"""The paper report's parts: the paper's values file, the lap metrics of a solution, the report on an empty batch."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest
from conftest import FakeLapProblem

from fe_strategy.ocp.lap_metrics import TORQUE_TOL_NM, LapMetrics
from fe_strategy.ocp.solution import LapSolution
from fe_strategy.report.paper_values import VALUES_FILE, PaperValue, paper_value, paper_values, printed

REPO = Path(__file__).resolve().parent.parent
VALUES_PATH = REPO / "fe_strategy" / "report" / VALUES_FILE


def test_every_paper_value_has_a_number_a_unit_and_its_place():
    raw = tomllib.loads(VALUES_PATH.read_text())
    values = paper_values()
    assert len(values) == sum(len(t) for t in raw.values()) > 60
    for key, v in values.items():
        assert isinstance(v, PaperValue), key
        assert v.unit and v.where, key
        numbers = v.value if isinstance(v.value, tuple) else (v.value,)
        assert all(isinstance(x, float) and np.isfinite(x) for x in numbers), key
        location = v.where.lower()
        assert any(w in location for w in ("table", "sec.", "eq.", "fig.")), (key, v.where)
    assert printed("table5.ref1_lap_time") == 80.48 and paper_value("table5.ref1_lap_time").unit == "s"
    assert printed("eq54a.gen2_curve") == (2.717, -20.53, 64.13, -97.43, 139.6)
    with pytest.raises(KeyError, match="nope"):
        paper_value("table5.nope")


def test_the_values_file_ships_with_the_package():
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert "report/*.toml" in pyproject["tool"]["setuptools"]["package-data"]["fe_strategy"]


def test_the_report_code_holds_no_paper_number():
    """The paper's numbers live in paper_values.toml: none of the distinctive ones is typed into the report."""
    sources = "\n".join(p.read_text() for p in (REPO / "fe_strategy" / "report").rglob("*.py"))
    for number in ("80.48", "78.57", "1.558", "2.071", "139.6", "-97.43", "138.3", "-100.1", "81.59", "81.89",
                   "83.01", "83.8975", "84.8694", "81.6203", "44.4185", "16.97", "19.99", "2.332", "2.733",
                   "54.67", "117.6", "79.62", "78.82", "1.178", "0.557"):
        assert number not in sources, number


# ---------------------------------------------------------------------------------------------------
# Lap metrics


@pytest.fixture(scope="module")
def lap():
    from fe_strategy.data.cars import load_car
    from fe_strategy.data.track import load_track
    from fe_strategy.ocp.mesh import Mesh
    from fe_strategy.ocp.problem import LapConditions

    problem = FakeLapProblem(load_track("test_circuit"), load_car("gen2"), Mesh(intervals=40))
    return problem.solve(LapConditions(power_limit_kw=200.0, energy_cap_kwh=0.5, t_batt0_c=30.0))


def test_lap_solution_has_the_lap_metrics():
    assert issubclass(LapSolution, LapMetrics)


def test_lap_metrics_on_a_lap(lap):
    ch = lap.channels
    length = float(ch["s"][-1])
    assert lap.lap_length_m == length
    lac = lap.lift_and_coast_fraction
    assert lac == lap.lift_and_coast_m(TORQUE_TOL_NM) / length and 0 < lac < 1
    paddle = lap.paddle_distance_m
    assert 0 < paddle < length
    assert lap.time_mean(np.ones_like(ch["s"])) == pytest.approx(1.0)
    assert lap.time_mean_where(np.full_like(ch["s"], 3.0), ch["power_ress"] > 0) == pytest.approx(3.0)
    assert lap.time_mean_where(ch["s"], np.zeros_like(ch["s"], dtype=bool)) == 0.0
    np.testing.assert_array_equal(lap.battery_heat_w, ch["q_irr"] + ch["q_rev"])
    np.testing.assert_array_equal(lap.longitudinal_accel_ms2, ch["ax"])
    assert lap.regen_front_kwh == 0.0  # Gen2 has no front motor
    assert lap.top_speed_ms == float(np.max(ch["u"]))
    assert lap.battery_temp_end_c == float(ch["t_batt_c"][-1])
    release = lap.drive_power_release
    assert release.distance_m > 0 and release.rate_pct_per_m > 0
    assert tuple(release) == (release.distance_m, release.rate_pct_per_m)


def test_regen_splits_by_axle_in_the_ratio_of_the_motors_regenerating(lap):
    import dataclasses

    ch = dict(lap.channels)
    rear_regen_w = np.maximum(-ch["power_motor_rear"], 0.0)
    assert lap.regen_rear_kwh == pytest.approx(lap.regen_kwh, rel=1e-12)      # Gen2: all of it at the rear
    # A front MGU taking 3.6 MW of shaft power all lap, RESS power 0.9 of the shaft power on both axles.
    ch["power_motor_front"] = np.full_like(ch["s"], -3.6e6)
    ch["power_regen_ress"] = 0.9 * (3.6e6 + rear_regen_w)
    front = dataclasses.replace(lap, channels=ch)
    assert front.regen_front_kwh == pytest.approx(0.9 * lap.lap_time_s, rel=1e-9)   # 1 kWh per s of shaft power
    assert front.regen_rear_kwh == pytest.approx(0.9 * lap.integrate_t(rear_regen_w) / 3.6e6, rel=1e-9)
    assert front.regen_front_kwh + front.regen_rear_kwh == pytest.approx(front.regen_kwh, rel=1e-12)
    ch["power_motor_front"] = -ch["power_motor_front"]            # driving: nothing regenerated in front
    ch["power_regen_ress"] = 0.9 * rear_regen_w
    assert dataclasses.replace(lap, channels=ch).regen_front_kwh == 0.0


def test_friction_brake_energy_is_the_time_integral_of_its_power(lap):
    import dataclasses

    ch = dict(lap.channels)
    assert lap.friction_brake_kwh > 0.0
    ch["power_friction_brake"] = np.full_like(ch["s"], 3.6e6)     # 1 kWh per second of lap
    assert dataclasses.replace(lap, channels=ch).friction_brake_kwh == pytest.approx(lap.lap_time_s, rel=1e-9)


# ---------------------------------------------------------------------------------------------------
# The report of a batch without the paper's studies


def test_a_batch_without_the_papers_studies_lists_every_section_as_not_run(tmp_path):
    from fe_strategy.report.comparison import SECTION_STUDIES
    from fe_strategy.report.markdown import render
    from fe_strategy.report.paper import build_sections
    from fe_strategy.study.batch import BatchRun

    batch = BatchRun(tmp_path, tmp_path, [])
    sections, figures, notes = build_sections(batch, {}, tmp_path)
    assert [s.key for s in sections] == list(SECTION_STUDIES) and not figures and not notes
    # Only the race plans on the paper's printed curve need no study.
    assert all(r.status == "missing" for s in sections for r in s.rows if "printed Gen3 curve" not in r.label)
    text = render(batch, [], sections, "abc")
    for name in SECTION_STUDIES.values():
        assert f"Not run: study `{name}` is not in this batch." in text
    assert "| Ref 1 (200 kW): lap time [s] |" not in text       # rows of a section not run are not listed
