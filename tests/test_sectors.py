"""The sector sheet: sectors add up to the lap, boundaries at corner exits, lift points, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fe_strategy.data.track import load_track
from fe_strategy.errors import UserError
from fe_strategy.ocp.conditions import LapConditions
from fe_strategy.ocp.mesh import Mesh
from fe_strategy.report.sectors import corner_boundaries, lift_points, sector_sheet


@pytest.fixture(scope="module")
def track():
    return load_track("test_circuit")


def _solution(track, cap=None, intervals=60):
    from conftest import FakeLapProblem

    return FakeLapProblem(track, _car(), Mesh(intervals=intervals)).solve(
        LapConditions(power_limit_kw=200.0, energy_cap_kwh=cap))


def _car():
    from fe_strategy.data.cars import load_car

    return load_car("gen2")


@pytest.mark.parametrize("cap", [None, 0.5])
@pytest.mark.parametrize("n", [None, 1, 5, 17])
def test_sectors_add_up_to_the_lap(track, cap, n):
    sol = _solution(track, cap)
    sheet = sector_sheet(sol, track, n)
    secs = sheet.sectors
    assert sum(s.time_s for s in secs) == pytest.approx(sol.lap_time_s, rel=1e-12)
    assert sum(s.energy_kwh for s in secs) == pytest.approx(sol.energy_kwh, rel=1e-12)
    assert sum(s.regen_kwh for s in secs) == pytest.approx(sol.regen_kwh, rel=1e-12)
    assert sum(s.propel_kwh for s in secs) == pytest.approx(sol.propel_kwh, rel=1e-12)
    assert sum(s.lift_and_coast_m for s in secs) == pytest.approx(sol.lift_and_coast_m(), rel=1e-12, abs=1e-9)
    assert sheet.lap_time_s == pytest.approx(sol.lap_time_s) and sheet.energy_kwh == pytest.approx(sol.energy_kwh)
    # Contiguous, covering the lap, every sector non-empty.
    assert secs[0].s_start_m == 0.0 and secs[-1].s_end_m == pytest.approx(track.length_m)
    for a, b in zip(secs[:-1], secs[1:], strict=True):
        assert a.s_end_m == b.s_start_m and a.s_end_m > a.s_start_m
    if n is not None:
        assert len(secs) == n and sheet.definition == f"{n} equal sectors"


def test_corner_sectors_end_at_corner_exits(track):
    sol = _solution(track)
    sheet = sector_sheet(sol, track)
    corners = track.corners()
    assert sheet.definition == "corner exits"
    assert [s.name for s in sheet.sectors] == [f"T{c.number}" for c in corners] + ["S/F"]
    s_nodes = sol.channels["s"]
    spacing = np.max(np.diff(s_nodes))
    for sec, c in zip(sheet.sectors, corners, strict=False):
        assert abs(sec.s_end_m - c.s_end_m) <= spacing  # snapped to the nearest node
        assert c.number in sec.corners  # the corner itself lies in its sector
    assert corner_boundaries(track) == pytest.approx(sorted(c.s_end_m for c in corners))


def test_lift_points_come_before_braking(track):
    sol = _solution(track, cap=0.5)
    lifts = lift_points(sol)
    assert lifts, "the energy-capped fake lap lifts before its braking zones"
    ch = sol.channels
    for p in lifts:
        assert 0 < p.coast_m < 300
        k = int(np.argmin(np.abs(ch["s"] - p.brake_s_m)))
        assert ch["torque_brake"][k] < -5.0  # braking where the lift ends
        # Between the lift and the brake: no drive torque.
        between = (ch["s"] > p.s_m + 1e-6) & (ch["s"] < p.brake_s_m - 1e-6)
        assert np.all(ch["torque_drive"][between] <= 5.0)
    # A tighter energy cap coasts longer.
    assert sum(p.coast_m for p in lifts) > sum(p.coast_m for p in lift_points(_solution(track)))
    sheet = sector_sheet(sol, track)
    assert sorted(p.s_m for p in sheet.lift_points) == sorted(p.s_m for p in lifts)
    for sec in sheet.sectors:
        for p in sec.lift_points:
            assert sec.s_start_m <= p.s_m <= sec.s_end_m and p.sector == sec.name


def test_bad_sector_counts(track):
    sol = _solution(track)
    for bad in (0, -3, 10_000, True):
        # The library names its argument; the CLI words the same message with the flag.
        with pytest.raises(UserError, match="^sectors: ") as raised:
            sector_sheet(sol, track, bad)
        assert raised.value.worded_for().startswith("--sectors: ")


def test_sectors_through_the_cli(cli, fake_problem, write_study, tmp_path):
    out = tmp_path / "sec.h5"
    body = '[[cases]]\nid = "capped"\nenergy_cap_kwh = 0.5\n[[cases]]\nid = "slow"\nlap_time_max_s = 5\n'
    assert cli("solve", write_study(body, name="sec"), "--out", out)[0] == 1
    code, stdout, err = cli("show", out, "--case", "capped", "--sectors")
    assert code == 0, err
    assert "corner exits" in stdout and "T1" in stdout and "S/F" in stdout and "lap" in stdout
    code, stdout, err = cli("show", out, "--case", "capped", "--sectors", "4", "--json")
    assert code == 0, err
    sheet = json.loads(stdout)
    assert sheet["definition"] == "4 equal sectors" and len(sheet["sectors"]) == 4
    rows = json.loads(cli("show", out, "--json")[1])
    lap = next(r for r in rows if r["case_id"] == "capped")
    assert sum(s["time_s"] for s in sheet["sectors"]) == pytest.approx(lap["lap_time_s"])
    assert sum(s["energy_kwh"] for s in sheet["sectors"]) == pytest.approx(lap["energy_kwh"])
    assert sum(s["regen_kwh"] for s in sheet["sectors"]) == pytest.approx(lap["regen_kwh"])
    for argv, words in ((["--sectors"], "--case"), (["--case", "capped", "--sectors", "0"], "--sectors"),
                        (["--case", "capped", "--sectors", "x"], "--sectors"), (["7"], "after --sectors"),
                        (["--case", "slow", "--sectors"], "infeasible")):
        code, _, err = cli("show", out, *argv)
        assert code == 2 and words in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err, argv
