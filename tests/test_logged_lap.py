"""Reading a logged lap: MoTeC and plain CSVs, units in a row or in the names, distance put on the centreline
(scaled distance, GPS projection, integrated speed), and every bad log as one line naming the field."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fe_strategy.data.logged_lap import read_logged_lap, split_name, strictly_increasing
from fe_strategy.data.track import load_track
from fe_strategy.data.track.io import xy_to_lat_lon
from fe_strategy.errors import UserError
from fe_strategy.ocp.conditions import LapConditions
from fe_strategy.ocp.mesh import Mesh

ROOT = Path(__file__).resolve().parents[1]
MOTEC_HEAD = ('"Format","MoTeC CSV File",,,"Workbook",""\n"Venue","test",,,"Worksheet",""\n'
              '"Sample Rate","10.000","Hz",,"End Time","1.000","s"\n"Beacon Markers",""\n\n\n')


@pytest.fixture(scope="module")
def track():
    return load_track("test_circuit")


@pytest.fixture(scope="module")
def lap(track):
    """A synthetic optimal lap (no solve) sampled at 10 Hz in time: true s, t, speed, line x/y."""
    from conftest import FakeLapProblem

    from fe_strategy.data.cars import load_car

    sol = FakeLapProblem(track, load_car("gen2"), Mesh(intervals=60)).solve(LapConditions(power_limit_kw=200.0))
    ch = sol.channels
    t_k = np.arange(0.0, sol.lap_time_s, 0.1)
    s_k = np.interp(t_k, ch["t"], ch["s"])
    return {"t": t_k, "s": s_k, "v": np.interp(s_k, ch["s"], np.hypot(ch["u"], ch["v"])),
            "x": np.interp(s_k, ch["s"], ch["x"]), "y": np.interp(s_k, ch["s"], ch["y"]),
            "n": np.interp(s_k, ch["s"], ch["n"]), "p": np.interp(s_k, ch["s"], ch["power_ress"]),
            "lap_time_s": sol.lap_time_s}


def write_csv(path: Path, names: list[str], columns: list[np.ndarray], units: list[str] | None = None,
              head: str = "", quote: bool = False, fmt: str = "{:.6f}") -> Path:
    q = (lambda c: f'"{c}"') if quote else (lambda c: c)
    lines = [",".join(q(n) for n in names)]
    if units is not None:
        lines.append(",".join(q(u) for u in units))
        if head:
            lines += ["", ""]  # MoTeC: blank lines between the units row and the data
    for row in np.column_stack(columns):
        lines.append(",".join(q(fmt.format(v)) for v in row))
    path.write_text(head + "\n".join(lines) + "\n")
    return path


# --------------------------------------------------------------------------------------------- reading


def test_motec_export_with_a_units_row_and_a_scaled_distance(tmp_path, track, lap):
    # A wheel-speed distance 1.3 % long, in km, after MoTeC's metadata rows.
    d_km = lap["s"] * 1.013 / 1e3
    path = write_csv(tmp_path / "m.csv", ["Time", "Distance", "Ground Speed", "Throttle Pos", "RESS Power"],
                     [lap["t"], d_km, lap["v"] * 3.6, np.full(len(d_km), 50.0), lap["p"] / 1e3],
                     units=["s", "km", "km/h", "%", "kW"], head=MOTEC_HEAD, quote=True)
    log = read_logged_lap(path, track)
    step = float(np.max(np.diff(lap["s"])))
    assert log.s_m[0] == 0.0 and np.all(np.diff(log.s_m) > 0) and log.s_m[-1] < track.length_m
    # Scaled to the circuit: the first row on the line, the line again half a step after the last row.
    assert np.max(np.abs(log.s_m - lap["s"])) < 0.6 * step
    assert log.speed_ms == pytest.approx(lap["v"], rel=1e-5)
    assert log.throttle == pytest.approx(0.5) and log.power_kw == pytest.approx(lap["p"] / 1e3, abs=1e-5)
    assert log.brake is None and log.t_batt_c is None
    assert log.channels["speed_ms"] == "Ground Speed [km/h]" and "Distance [km]" in log.channels["s_m"]
    assert log.lap_time_s == pytest.approx(lap["lap_time_s"], abs=0.1)
    assert log.time_at(track.length_m) == pytest.approx(log.lap_time_s)
    assert log.time_at(log.s_m[5]) == pytest.approx(lap["t"][5], abs=0.02)


@pytest.mark.parametrize("names, scale", [
    (["Time [s]", "Speed [km/h]", "Distance [m]"], 3.6),
    (["time (s)", "speed (mph)", "dist (m)"], 1 / 0.44704),
    (["t_s", "speed_kmh", "s_m"], 3.6),
    (["elapsed_time_ms", "speed_ms", "lap_distance_m"], 1.0),
])
def test_plain_csv_with_the_units_in_the_names(tmp_path, track, lap, names, scale):
    t = lap["t"] * (1e3 if names[0].endswith("_ms") else 1.0)
    path = write_csv(tmp_path / "p.csv", names, [t, lap["v"] * scale, lap["s"]])
    log = read_logged_lap(path, track)
    assert log.speed_ms == pytest.approx(lap["v"], rel=1e-5)
    assert log.time_s == pytest.approx(lap["t"], abs=1e-6)
    assert np.max(np.abs(log.s_m - lap["s"])) < 0.6 * np.max(np.diff(lap["s"]))


def test_plain_csv_with_a_units_row_and_semicolons(tmp_path, track, lap):
    path = tmp_path / "u.csv"
    rows = "\n".join(f"{a:.4f};{b:.4f};{c:.4f}" for a, b, c in zip(lap["t"], lap["v"], lap["s"], strict=True))
    path.write_text(f"Time;Speed;Distance\ns;m/s;m\n{rows}\n")
    log = read_logged_lap(path, track)
    assert log.channels["speed_ms"] == "Speed [m/s]" and log.speed_ms == pytest.approx(lap["v"], abs=1e-4)


def test_a_distance_that_already_closes_the_lap_is_kept(tmp_path, track, lap):
    # fe-strategy export's s [m] runs 0..L: the last row is the line again, nothing to scale.
    s = np.linspace(0.0, track.length_m, 500)
    v = np.full(500, 40.0)
    log = read_logged_lap(write_csv(tmp_path / "e.csv", ["s [m]", "Speed [m/s]"], [s, v]), track)
    assert log.s_m == pytest.approx(s) and log.s_m[-1] == pytest.approx(track.length_m)
    assert log.lap_time_s == pytest.approx(track.length_m / 40.0)
    assert log.speed_at([0.0, track.length_m / 2, track.length_m]) == pytest.approx(40.0)


def test_gps_xy_projection_recovers_the_centreline_distance(tmp_path, track, lap):
    rng = np.random.default_rng(1)
    x = lap["x"] + rng.normal(0.0, 1.0, len(lap["x"]))
    y = lap["y"] + rng.normal(0.0, 1.0, len(lap["y"]))
    path = write_csv(tmp_path / "g.csv", ["Time [s]", "GPS Speed [km/h]", "x [m]", "y [m]"],
                     [lap["t"], lap["v"] * 3.6, x, y])
    log = read_logged_lap(path, track)
    assert "projected on the centreline" in log.channels["s_m"]
    assert np.all(np.diff(log.s_m) > 0) and 0.0 <= log.s_m[0] and log.s_m[-1] <= track.length_m
    # Rows kept are the lap's own (a noisy first fix may fall just behind the line and go).
    true_s = np.interp(log.time_s, lap["t"], lap["s"])
    err = np.abs(log.s_m - true_s)
    assert np.median(err) < 0.8 and err.max() < 3.5      # 1 m of noise on the points
    assert len(log.s_m) >= len(lap["s"]) - 2
    # The racing line's offset from the centreline comes back too.
    assert np.median(np.abs(log.n_m - np.interp(log.time_s, lap["t"], lap["n"]))) < 1.0


def test_gps_lat_lon_follows_the_lap_where_two_parts_of_the_circuit_run_close(tmp_path):
    # Marrakesh: at s = 1274 m the lap passes 16 m from its own s = 2778 m.  A car 10 m off the centreline
    # towards the other part (inside the 12 m width) is nearer to it: the nearest point of the whole
    # centreline jumps there, the forward search does not.
    mk = load_track("marrakesh")
    origin = mk.fit_info["geo_origin_deg"]
    s_true = np.arange(0.0, mk.length_m - 3.0, 4.0)
    x0, y0 = mk.xy(1274.0)
    x1, y1 = mk.xy(2778.0)
    psi = float(mk.heading(1274.0))
    towards = float(np.sign((x1 - x0) * -np.sin(psi) + (y1 - y0) * np.cos(psi)))
    n_true = np.where(np.abs(s_true - 1274.0) < 40.0, 10.0 * towards, 5.0 * np.sin(s_true / 37.0))
    x, y = mk.to_xy(s_true, n_true)
    naive, _ = mk.project(np.column_stack([x, y]))
    assert np.max(np.abs(naive - s_true)) > 1000.0  # the trap is real
    lat, lon = xy_to_lat_lon(np.column_stack([x, y]), origin)
    path = write_csv(tmp_path / "ll.csv", ["GPS Latitude", "GPS Longitude", "Speed", "Time"],
                     [lat, lon, np.full(len(lat), 150.0), s_true / (150 / 3.6)],
                     units=["deg", "deg", "km/h", "s"], head=MOTEC_HEAD, quote=True, fmt="{:.8f}")
    log = read_logged_lap(path, mk)
    assert len(log.s_m) == len(s_true)
    assert np.max(np.abs(log.s_m - s_true)) < 0.05 and np.max(np.abs(log.n_m - n_true)) < 0.05


def test_the_speed_integral_places_a_log_with_only_time_and_speed(tmp_path, track, lap):
    path = write_csv(tmp_path / "t.csv", ["Time [s]", "Speed [m/s]"], [lap["t"], lap["v"]])
    log = read_logged_lap(path, track)
    assert "integrated over time" in log.channels["s_m"]
    # The speed is along the driven line, not the centreline: a few metres apart at most on this lap.
    assert np.max(np.abs(log.s_m - lap["s"])) < 0.02 * track.length_m
    assert log.lap_time_s == pytest.approx(lap["lap_time_s"], abs=0.15)


def test_lap_time_without_a_time_channel_is_the_integral_of_ds_over_v(tmp_path, track):
    s = np.linspace(0.0, track.length_m, 300, endpoint=False)
    v = 30.0 + 10.0 * np.sin(2 * np.pi * s / track.length_m)
    log = read_logged_lap(write_csv(tmp_path / "d.csv", ["Distance [m]", "Speed [m/s]"], [s, v]), track)
    fine = np.linspace(0.0, track.length_m, 20001)
    exact = np.trapezoid(1.0 / (30.0 + 10.0 * np.sin(2 * np.pi * fine / track.length_m)), fine)
    assert log.lap_time_s == pytest.approx(exact, rel=1e-3)
    assert log.speed_at(log.s_m[7]) == pytest.approx(v[7])


def test_names_and_units_split():
    assert split_name("Speed [km/h]") == ("speed", "km/h")
    assert split_name("Ground_Speed (m/s)") == ("ground speed", "m/s")
    assert split_name("t_batt_c") == ("t batt", "c")
    assert split_name("power_ress") == ("power ress", None)
    assert split_name("GPS Latitude") == ("gps latitude", None)


def test_strictly_increasing_is_the_nearest_monotone_sequence():
    v = np.array([0.0, 2.0, 1.6, 1.8, 3.0, 5.0, 4.0, 6.0])
    out = strictly_increasing(v)
    assert np.all(np.diff(out) > 0)
    assert out[[0, 4, 7]] == pytest.approx(v[[0, 4, 7]])          # in order already: unchanged
    assert out[1:4].mean() == pytest.approx(np.mean(v[1:4]), abs=0.3)  # a run pooled about its mean
    assert strictly_increasing(np.arange(5.0)) == pytest.approx(np.arange(5.0))


def test_the_example_log_reads_on_its_circuit():
    path = ROOT / "studies" / "examples" / "logged_lap_motec.csv"
    assert path.stat().st_size < 300_000
    log = read_logged_lap(path, load_track("marrakesh-fit"))
    assert "GPS Latitude" in log.channels["s_m"] and log.time_s is not None and log.power_kw is not None
    assert log.s_m[0] < 10.0 and log.s_m[-1] > log.length_m - 10.0
    assert 60.0 < log.lap_time_s < 100.0


# --------------------------------------------------------------------------------------------- bad logs


def _bad_logs(lap, track) -> dict[str, tuple[list[str], list[np.ndarray], list[str] | None, str]]:
    """Each bad log: (names, columns, units row, words its one-line error must hold)."""
    t, v, s = lap["t"], lap["v"] * 3.6, lap["s"]
    back = s.copy()
    back[40] = back[38]
    far_x = lap["x"].copy()
    far_x[100:110] += 60.0
    return {
        "no speed": (["Time", "Distance", "Throttle"], [t, s, t * 0], ["s", "m", "%"], "no speed channel"),
        "distance back": (["Time", "Distance", "Speed"], [t, back, v], ["s", "m", "km/h"],
                          "column 'Distance': distance not increasing"),
        "time back": (["Time", "Distance", "Speed"], [t[::-1], s, v], ["s", "m", "km/h"],
                      "column 'Time': time not increasing"),
        "unit missing": (["Time [s]", "Speed", "Distance [m]"], [t, v, s], None, "column 'Speed' (speed): no unit"),
        "unit empty": (["Time", "Speed", "Distance"], [t, v, s], ["s", "", "m"], "column 'Speed' (speed): no unit"),
        "unit unknown": (["Time", "Speed", "Distance"], [t, v, s], ["s", "knots", "m"],
                         "column 'Speed' (speed): unknown unit 'knots'; allowed units: km/h"),
        "gps off": (["Time [s]", "Speed [km/h]", "x [m]", "y [m]"], [t, v, far_x, lap["y"]], None,
                    "more than the circuit's width"),
        "lat lon on an analytic circuit": (["Time [s]", "Speed [km/h]", "lat [deg]", "lon [deg]"],
                                           [t, v, t * 0 + 31.5, t * 0 - 8.0], None, "no geographic origin"),
        "half a lap": (["Time [s]", "Speed [km/h]", "Distance [m]"], [t, v, s * 0.5], None, "covers"),
        "no placing": (["Speed [km/h]", "Throttle [%]"], [v, v * 0], None, "no channel places the rows"),
    }


@pytest.mark.parametrize("case", ["no speed", "distance back", "time back", "unit missing", "unit empty",
                                  "unit unknown", "gps off", "lat lon on an analytic circuit", "half a lap",
                                  "no placing"])
def test_a_bad_log_is_one_line_naming_the_field(tmp_path, track, lap, case):
    names, cols, units, words = _bad_logs(lap, track)[case]
    path = write_csv(tmp_path / "bad.csv", names, cols, units=units)
    with pytest.raises(UserError) as raised:
        read_logged_lap(path, track)
    msg = str(raised.value)
    assert msg.startswith(f"{path}: ") and words in msg and "\n" not in msg


def test_a_cell_that_is_not_a_number_names_its_line_and_column(tmp_path, track):
    path = tmp_path / "nan.csv"
    path.write_text("Time [s],Speed [km/h]\n0,100\n0.1,fast\n")
    with pytest.raises(UserError, match=r"line 3, column 'Speed \[km/h\]': 'fast' is not a number"):
        read_logged_lap(path, track)


def test_a_bad_log_exits_2_with_one_line(cli, fake_problem, write_study, tmp_path, track, lap):
    out = tmp_path / "r.h5"
    assert cli("solve", write_study('[[cases]]\nid = "a"\npower_limit_kw = 200.0\n', name="r"), "--out", out)[0] == 0
    for case in ("no speed", "distance back", "unit missing", "unit unknown", "gps off"):
        names, cols, units, words = _bad_logs(lap, track)[case]
        path = write_csv(tmp_path / f"{case}.csv", names, cols, units=units)
        code, stdout, err = cli("compare", path, out, "--case", "a")
        assert code == 2 and len(err.strip().splitlines()) == 1 and words in err, (case, err)
        assert "Traceback" not in err + stdout
