"""`fe-strategy compare`: a logged lap against a solved one (a synthetic lap, no solve): the segment deltas
add up to the lap-time difference, closed-form cases (an identical log, a uniformly slower one, a shifted
one), energy per segment, the figure and the command line."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fe_strategy.data.logged_lap import read_logged_lap
from fe_strategy.data.track import load_track
from fe_strategy.ocp.conditions import LapConditions
from fe_strategy.ocp.mesh import Mesh
from fe_strategy.report.compare import compare_laps


@pytest.fixture(scope="module")
def track():
    return load_track("test_circuit")


@pytest.fixture(scope="module")
def sol(track):
    from conftest import FakeLapProblem

    from fe_strategy.data.cars import load_car

    return FakeLapProblem(track, load_car("gen2"), Mesh(intervals=60)).solve(LapConditions(power_limit_kw=200.0))


def speed(sol) -> np.ndarray:
    return np.hypot(sol.channels["u"], sol.channels["v"])


def write_log(path, columns: dict[str, np.ndarray]):
    names = list(columns)
    rows = np.column_stack([columns[n] for n in names])
    path.write_text(",".join(names) + "\n" + "\n".join(",".join(f"{v:.12g}" for v in r) for r in rows) + "\n")
    return path


def node_log(tmp_path, sol, speed_factor=1.0, with_time=True, with_power=False, name="log.csv"):
    """A log on the optimal lap's nodes (distance 0..L closes the lap): its speed times ``speed_factor``."""
    ch = sol.channels
    cols = {"Distance [m]": ch["s"], "Speed [m/s]": speed(sol) * speed_factor}
    if with_time:
        cols["Time [s]"] = ch["t"] / speed_factor
    if with_power:
        cols["RESS Power [W]"] = ch["power_ress"]
    return write_log(tmp_path / name, cols)


@pytest.mark.parametrize("with_time", [True, False])
def test_a_log_identical_to_the_optimal_lap_has_no_delta(tmp_path, track, sol, with_time):
    log = read_logged_lap(node_log(tmp_path, sol, with_time=with_time, with_power=True), track)
    comp = compare_laps(log, sol, track)
    assert comp.lap_time_opt_s == pytest.approx(sol.lap_time_s)
    assert comp.delta_s == pytest.approx(0.0, abs=1e-9)
    assert np.max(np.abs(comp.curves.delta_t_s)) < 1e-9
    assert all(abs(seg.delta_s) < 1e-9 for seg in comp.segments)
    assert len(comp.corners) == len(track.corners()) > 0
    for c in comp.corners:
        assert (c.entry_log_kmh, c.min_log_kmh, c.exit_log_kmh) == pytest.approx(
            (c.entry_opt_kmh, c.min_opt_kmh, c.exit_opt_kmh))
        assert c.brake_log_s_m == c.brake_opt_s_m and c.s_min_log_m == c.s_min_opt_m


@pytest.mark.parametrize("with_time", [True, False])
def test_a_log_5_percent_slower_everywhere_loses_5_in_95_of_the_lap(tmp_path, track, sol, with_time):
    log = read_logged_lap(node_log(tmp_path, sol, speed_factor=0.95, with_time=with_time), track)
    comp = compare_laps(log, sol, track)
    # t_log = t_opt / 0.95 at every s: the closed form.
    expected = sol.lap_time_s * (1 / 0.95 - 1)
    assert comp.delta_s == pytest.approx(expected, rel=1e-9)
    for seg in comp.segments:
        assert seg.delta_s == pytest.approx(seg.time_opt_s * (1 / 0.95 - 1), rel=1e-9)
    for c in comp.corners:
        assert c.min_log_kmh == pytest.approx(0.95 * c.min_opt_kmh)
    assert comp.energy_log_kwh is None and all(seg.energy_log_kwh is None for seg in comp.segments)


def gps_log(tmp_path, track, sol, slow_corner=None, dip=0.10, noise=True, name="gps.csv"):
    """A 10 Hz GPS log of a driver on the optimal line, ``dip`` slower around one corner's apex (and 1 %
    slower everywhere), with 0.3 m/s of speed noise and 1 m of GPS noise."""
    ch = sol.channels
    L = float(track.length_m)
    s = np.linspace(0.0, L, 4001)
    v_opt = np.interp(s, ch["s"], speed(sol))
    factor = np.full_like(s, 0.99)
    if slow_corner is not None:
        d = (s - slow_corner.s_apex_m + L / 2) % L - L / 2
        factor -= dip * np.clip(1 - np.abs(d) / 60.0, 0, 1)
    v = v_opt * factor
    dtds = np.interp(s, ch["s"], np.asarray(ch["sf"]) * speed(sol)) / v
    t = np.concatenate([[0.0], np.cumsum(0.5 * (dtds[1:] + dtds[:-1]) * np.diff(s))])
    rng = np.random.default_rng(7)
    t_k = np.arange(0.0, t[-1], 0.1)
    s_k = np.interp(t_k, t, s)
    sd_v, sd_xy = (0.3, 1.0) if noise else (0.0, 0.0)
    cols = {"Time [s]": t_k, "GPS Speed [km/h]": (np.interp(s_k, s, v) + rng.normal(0, sd_v, len(t_k))) * 3.6,
            "x [m]": np.interp(s_k, ch["s"], ch["x"]) + rng.normal(0, sd_xy, len(t_k)),
            "y [m]": np.interp(s_k, ch["s"], ch["y"]) + rng.normal(0, sd_xy, len(t_k))}
    return write_log(tmp_path / name, cols), float(t[-1])


def test_the_segments_add_up_to_the_lap_time_difference_and_the_loss_is_where_the_driver_lost_it(
        tmp_path, track, sol):
    corners = track.corners()
    slow = max(corners, key=lambda c: abs(c.turning_rad))
    path, true_lap_s = gps_log(tmp_path, track, sol, slow_corner=slow)
    log = read_logged_lap(path, track)
    comp = compare_laps(log, sol, track)
    total = sum(seg.delta_s for seg in comp.segments)
    assert total == pytest.approx(comp.delta_s, rel=0.01)
    assert total == pytest.approx(comp.delta_s, abs=1e-9)                  # exact: the deltas telescope
    assert comp.lap_time_log_s == pytest.approx(log.lap_time_s)
    assert comp.lap_time_log_s == pytest.approx(true_lap_s, abs=0.1)      # within one 10 Hz sample
    assert comp.delta_s > 0
    # The corner the driver was slow in is where most time went, and its minimum speed shows it.
    worst = max(comp.segments, key=lambda seg: seg.delta_s)
    assert slow.number in worst.corners
    row = next(c for c in comp.corners if c.number == slow.number)
    assert row.min_log_kmh < 0.95 * row.min_opt_kmh


def test_a_log_shifted_15_m_earlier_brakes_15_m_earlier(tmp_path, track, sol):
    ch = sol.channels
    L = float(track.length_m)
    s = np.linspace(0.0, L, 3000, endpoint=False)
    v_shift = np.interp((s + 15.0) % L, ch["s"], speed(sol))   # every feature of the trace 15 m earlier
    log = read_logged_lap(write_log(tmp_path / "shift.csv", {"s [m]": s, "Speed [m/s]": v_shift}), track)
    comp = compare_laps(log, sol, track)
    pairs = [(c.brake_log_s_m, c.brake_opt_s_m) for c in comp.corners
             if c.brake_log_s_m is not None and c.brake_opt_s_m is not None]
    assert len(pairs) >= 2
    for b_log, b_opt in pairs:
        assert (b_opt - b_log) % L == pytest.approx(15.0, abs=2.0)
    # The minimum speed is the corner's own (its curvature region): 15 m earlier where that is inside it.
    inside = [c for c in comp.corners if (c.s_min_opt_m - c.s_start_m) % L > 17.0]
    assert inside
    for c in inside:
        assert (c.s_min_opt_m - c.s_min_log_m) % L == pytest.approx(15.0, abs=2.0)


def test_energy_per_segment_where_the_log_has_power(tmp_path, track, sol):
    log = read_logged_lap(node_log(tmp_path, sol, with_power=True), track)
    comp = compare_laps(log, sol, track)
    assert sum(seg.energy_log_kwh for seg in comp.segments) == pytest.approx(comp.energy_log_kwh, rel=1e-9)
    assert sum(seg.energy_opt_kwh for seg in comp.segments) == pytest.approx(sol.energy_kwh, rel=1e-9)
    # The log's energy is its power's trapezoids over its time.  The synthetic lap's own energy channel is
    # a rectangle rule over 8 m nodes where the power jumps from drive to regen (8 % apart here), so the
    # reference is the same power's trapezoids, node by node.
    s, p, t = (np.asarray(sol.channels[k], dtype=float) for k in ("s", "power_ress", "t"))
    e_nodes = np.concatenate([[0.0], np.cumsum(0.5 * (p[1:] + p[:-1]) * np.diff(t))])

    def energy_kwh(at_m):
        # Power and time both linear in s between nodes: the integral to a fraction f of the interval.
        i = min(int(np.searchsorted(s, at_m, side="right")) - 1, len(s) - 2)
        f = (at_m - s[i]) / (s[i + 1] - s[i])
        return (e_nodes[i] + (t[i + 1] - t[i]) * (p[i] * f + 0.5 * (p[i + 1] - p[i]) * f * f)) / 3.6e6

    assert comp.energy_log_kwh == pytest.approx(e_nodes[-1] / 3.6e6, rel=1e-6)
    for seg in comp.segments:
        expected = energy_kwh(seg.s_end_m) - energy_kwh(seg.s_start_m)
        assert seg.energy_log_kwh == pytest.approx(expected, abs=1e-5 * abs(sol.energy_kwh))


def test_the_figure_has_the_overlay_the_delta_and_the_corner_labels(tmp_path, track, sol):
    from fe_strategy.plots.compare import compare_figure

    path, _ = gps_log(tmp_path, track, sol, slow_corner=track.corners()[0])
    comp = compare_laps(read_logged_lap(path, track), sol, track, case_id="a")
    fig = compare_figure(comp)
    speed_ax, delta_ax = fig.axes
    assert len(speed_ax.get_lines()) >= 2 and "speed" in speed_ax.get_ylabel()
    assert "delta" in delta_ax.get_ylabel()
    labels = {t.get_text() for t in speed_ax.texts}
    assert {f"T{c.number}" for c in track.corners()} <= labels
    drawn = delta_ax.get_lines()[0].get_ydata()
    assert drawn[-1] == pytest.approx(comp.delta_s)


def test_compare_through_the_cli(cli, fake_problem, write_study, tmp_path, track):
    from fe_strategy.study import store

    out = tmp_path / "r.h5"
    assert cli("solve", write_study('[[cases]]\nid = "a"\npower_limit_kw = 200.0\n', name="r"), "--out", out)[0] == 0
    sol = store.load_solution(out, "a")
    path, _ = gps_log(tmp_path, track, sol, slow_corner=track.corners()[1])
    code, stdout, err = cli("compare", path, out, "--case", "a")
    assert code == 0, err
    assert "T1" in stdout and "S/F" in stdout and "lap" in stdout and "projected on the centreline" in stdout
    figure = tmp_path / "figs" / "cmp.png"
    code, stdout, err = cli("compare", path, out, "--case", "a", "--json", "--figure", figure)
    assert code == 0, err
    data = json.loads(stdout)
    assert sum(seg["delta_s"] for seg in data["segments"]) == pytest.approx(data["delta_s"], rel=0.01)
    assert data["lap_time_opt_s"] == pytest.approx(sol.lap_time_s)
    assert len(data["corners"]) == len(track.corners()) and data["energy_log_kwh"] is None
    assert data["figure"] == str(figure) and figure.read_bytes()[:4] == b"\x89PNG"
    for argv, words in (([path, out, "--case", "nope"], "nope"),
                        ([tmp_path / "missing.csv", out, "--case", "a"], "file not found"),
                        ([path, out, "--case", "a", "--figure", tmp_path / "f.nosuchformat"], "cannot write")):
        code, stdout, err = cli("compare", *argv)
        assert code == 2 and words in err and len(err.strip().splitlines()) == 1, (argv, err)
        assert "Traceback" not in err + stdout
