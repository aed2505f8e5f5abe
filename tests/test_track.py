"""Track model: geometry against closed forms, smoothing, consistency of every shipped circuit."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from fe_strategy.data.track import load_track, shipped_tracks

R_EARTH_M = 6371008.8


def write_csv(path, xy, w_right=5.0, w_left=5.0):
    w_right = np.broadcast_to(w_right, (len(xy),))
    w_left = np.broadcast_to(w_left, (len(xy),))
    lines = ["# x_m,y_m,w_tr_right_m,w_tr_left_m"]
    lines += [f"{x:.6f},{y:.6f},{wr:.4f},{wl:.4f}"
              for (x, y), wr, wl in zip(xy, w_right, w_left, strict=True)]
    path.write_text("\n".join(lines) + "\n")
    return path


def circle(radius_m, spacing_m, noise_m=0.0, seed=0):
    n = int(round(2 * math.pi * radius_m / spacing_m))
    th = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    xy = np.column_stack([radius_m * np.cos(th), radius_m * np.sin(th)])
    return xy + np.random.default_rng(seed).normal(0.0, noise_m, xy.shape)


# ---------------------------------------------------------------- closed forms


def test_circle_curvature_and_length(tmp_path):
    r = 80.0
    t = load_track(write_csv(tmp_path / "circle.csv", circle(r, 2.0)))
    s = t.s_grid(0.5)
    assert t.length_m == pytest.approx(2 * math.pi * r, rel=1e-5)
    np.testing.assert_allclose(t.curvature(s), 1.0 / r, rtol=1e-4)
    assert t.turning_rad == pytest.approx(2 * math.pi)
    x, y = t.xy(s)
    np.testing.assert_allclose(np.hypot(x, y), r, atol=1e-3)
    assert t.summary()["corners"] == 1


def test_clockwise_circle_has_negative_curvature(tmp_path):
    r = 60.0
    t = load_track(write_csv(tmp_path / "cw.csv", circle(r, 2.0)[::-1]))
    np.testing.assert_allclose(t.curvature(t.s_grid(1.0)), -1.0 / r, rtol=1e-4)
    assert t.heading(t.length_m) - t.heading(0.0) == pytest.approx(-2 * math.pi, abs=1e-12)
    assert t.corners()[0].direction == "right"


def test_ellipse_curvature_matches_closed_form(tmp_path):
    a, b = 150.0, 70.0
    # Points uniform in the parameter (denser at the ends of the major axis, as a survey would not be).
    th = np.linspace(0.0, 2 * math.pi, 500, endpoint=False)
    t = load_track(write_csv(tmp_path / "ellipse.csv", np.column_stack([a * np.cos(th), b * np.sin(th)])))
    s = t.s_grid(1.0)
    x, y = t.xy(s)
    phi = np.arctan2(y / b, x / a)
    exact = a * b / (a**2 * np.sin(phi) ** 2 + b**2 * np.cos(phi) ** 2) ** 1.5
    np.testing.assert_allclose(t.curvature(s), exact, rtol=2e-3)
    # Ramanujan's second approximation to the perimeter (error ~1e-10 relative at this eccentricity).
    h = ((a - b) / (a + b)) ** 2
    perimeter = math.pi * (a + b) * (1 + 3 * h / (10 + math.sqrt(4 - 3 * h)))
    assert t.length_m == pytest.approx(perimeter, rel=1e-5)


def test_noisy_circle_recovered_within_5_percent(tmp_path):
    r = 100.0
    t = load_track(write_csv(tmp_path / "noisy.csv", circle(r, 2.0, noise_m=0.5, seed=1)))
    c = t.curvature(t.s_grid(0.5))
    assert np.max(np.abs(c * r - 1.0)) < 0.05
    assert t.length_m == pytest.approx(2 * math.pi * r, rel=0.005)
    # The noise estimate (and so the discrepancy criterion) finds the 0.5 m noise.
    assert t.fit_info["noise_sigma_m"] == pytest.approx(0.5, rel=0.2)


def test_straight_held_by_two_points_stays_straight(tmp_path):
    # A stadium: two 400 m straights given only by their end points, densely sampled semicircles.
    r, half = 40.0, 200.0
    th = np.linspace(-math.pi / 2, math.pi / 2, 64)
    right = np.column_stack([half + r * np.cos(th), r * np.sin(th)])
    left = np.column_stack([-half - r * np.cos(th), -r * np.sin(th)])
    xy = np.vstack([right, left, right[:1]])  # the closing straight needs the first point repeated
    t = load_track(write_csv(tmp_path / "stadium.csv", xy))
    assert t.fit_info["pseudo_points"] > 0
    s, _ = t.project(np.array([[0.0, r], [0.0, -r]]))  # middles of the two straights
    for s_mid in s:
        ss = s_mid + np.linspace(-150.0, 150.0, 301)
        assert np.max(np.abs(t.curvature(ss))) < 1e-4
        _, y = t.xy(ss)
        np.testing.assert_allclose(np.abs(y), r, atol=0.02)
    arc = t.curvature(t.project(np.array([[half + r, 0.0]]))[0] + np.linspace(-30, 30, 61))
    np.testing.assert_allclose(arc, 1.0 / r, rtol=0.02)


def test_geojson_circle_projected_to_metres(tmp_path):
    r, lat0, lon0 = 120.0, 48.1, 11.5
    xy = circle(r, 3.0)
    lat = lat0 + np.degrees(xy[:, 1] / R_EARTH_M)
    lon = lon0 + np.degrees(xy[:, 0] / (R_EARTH_M * math.cos(math.radians(lat0))))
    coords = [[float(lo), float(la)] for lo, la in zip(lon, lat, strict=True)]
    coords.append(coords[0])
    feature = {"type": "Feature", "properties": {"Name": "ring"},
               "geometry": {"type": "LineString", "coordinates": coords}}
    doc = {"type": "FeatureCollection", "features": [feature]}
    path = tmp_path / "ring.geojson"
    path.write_text(json.dumps(doc))
    t = load_track(path, width_m=10.0)
    assert t.length_m == pytest.approx(2 * math.pi * r, rel=1e-4)
    np.testing.assert_allclose(t.curvature(t.s_grid(2.0)), 1 / r, rtol=1e-3)
    np.testing.assert_allclose(t.w_left(t.s_grid(2.0)) + t.w_right(t.s_grid(2.0)), 10.0, atol=1e-9)


def test_zaggyai_json_with_sidecar_and_start_finish(tmp_path):
    r, lat0, lon0 = 100.0, 31.58, -7.98
    xy = circle(r, 2.5)
    lat = np.round((lat0 + np.degrees(xy[:, 1] / R_EARTH_M)) * 1e7).astype(int)
    lon_deg = lon0 + np.degrees(xy[:, 0] / (R_EARTH_M * math.cos(math.radians(lat0))))
    lon = np.round(lon_deg * 1e7).astype(int)
    pts = [{"lat": int(a), "lon": int(o), "elev": 500000} for a, o in zip(lat, lon, strict=True)]
    k = len(pts) // 4  # start/finish a quarter of the way round
    doc = {"name": "Ring", "short_name": "ring", "start_finish": dict(pts[k]), "pts": pts + [pts[0]]}
    (tmp_path / "ring.json").write_text(json.dumps(doc))
    (tmp_path / "ring.toml").write_text('data = "ring.json"\nsource = "synthetic"\nlicence = "CC0"\n'
                                        '[width]\ntotal_m = 11.0\nstatus = "estimated"\nreason = "test"\n')
    t = load_track(tmp_path / "ring.json")
    assert t.name == "ring" and "CC0" in t.source and "11 m estimated" in t.source
    # s = 0 is at start_finish; the origin of the projection is the first point.
    np.testing.assert_allclose(t.xy(0.0), xy[k] - xy[0], atol=0.05)
    np.testing.assert_allclose(t.w_left(t.s_grid(2.0)) + t.w_right(t.s_grid(2.0)), 11.0, atol=1e-9)
    assert t.n_points == len(pts)  # closing duplicate dropped


def test_edges_follow_the_raw_points(tmp_path):
    # The usable edges are the raw edges: raw point at lateral offset e, edges at e + w_l and e - w_r.
    wr, wl = 4.0, 6.0
    t = load_track(write_csv(tmp_path / "noisy.csv", circle(100.0, 2.0, noise_m=0.5, seed=2), wr, wl))
    assert t.smoothing_max_dev_m > 0.5  # the smooth line really does miss the raw points
    np.testing.assert_allclose(t.w_left(t.raw_s), wl + t.raw_e, atol=1e-9)
    np.testing.assert_allclose(t.w_right(t.raw_s), wr - t.raw_e, atol=1e-9)
    x, y = t.to_xy(t.raw_s, t.raw_e)
    np.testing.assert_allclose(np.column_stack([x, y]), t.raw_xy, atol=1e-6)
    np.testing.assert_allclose(t.w_left(t.s_grid()) + t.w_right(t.s_grid()), wl + wr, atol=1e-9)


def test_periodic_evaluation_and_to_xy(tmp_path):
    t = load_track(write_csv(tmp_path / "c.csv", circle(50.0, 2.0)))
    s = np.array([-10.0, 3.0, 120.0])
    L = t.length_m
    np.testing.assert_allclose(t.curvature(s + 3 * L), t.curvature(s), atol=1e-12)
    np.testing.assert_allclose(t.w_left(s - L), t.w_left(s), atol=1e-12)
    np.testing.assert_allclose(t.heading(s + L), t.heading(s) + 2 * math.pi, atol=1e-9)
    x, y = t.xy(s)
    xn, yn = t.to_xy(s, 2.0)  # 2 m to the left of an anticlockwise circle: towards the centre
    np.testing.assert_allclose(np.hypot(xn, yn), np.hypot(x, y) - 2.0, atol=1e-6)


# ---------------------------------------------------------------- shipped circuits


@pytest.mark.parametrize("name", shipped_tracks())
def test_shipped_circuit_is_closed_and_consistent(name):
    t = load_track(name)
    L = t.length_m
    s = t.s_grid(0.25)
    h = L / len(s)
    c = t.curvature(s)
    # Closure: position and heading (mod 2 pi), and the turning is the integral of the curvature.
    np.testing.assert_allclose(t.xy(L), t.xy(0.0), atol=1e-9)
    assert abs(t.heading(L) - t.heading(0.0)) == pytest.approx(2 * math.pi, abs=1e-9)
    assert abs(np.sum(c) * h) == pytest.approx(2 * math.pi, abs=0.01)
    assert abs(t.summary()["total_turning_rad"]) == pytest.approx(2 * math.pi, abs=0.01)
    # Heading and position agree: x(s) = x(0) + int cos psi (trapezoid on the 0.25 m grid).
    sc = np.append(s, L)
    psi = t.heading(sc)
    x, y = t.xy(sc)
    xi = x[0] + np.concatenate([[0], np.cumsum(0.5 * h * (np.cos(psi[1:]) + np.cos(psi[:-1])))])
    yi = y[0] + np.concatenate([[0], np.cumsum(0.5 * h * (np.sin(psi[1:]) + np.sin(psi[:-1])))])
    assert np.max(np.hypot(x - xi, y - yi)) < 1e-3
    assert np.all(t.w_left(s) > 0) and np.all(t.w_right(s) > 0)
    assert t.source and "licence" in t.source


def test_marrakesh_done_criteria():
    t = load_track("marrakesh")
    summ = t.summary()
    assert abs(summ["length_m"] - 2971.0) / 2971.0 < 0.015
    assert abs(summ["total_turning_rad"] - 2 * math.pi) < 0.01
    assert 7.0 < summ["min_radius_m"] < 20.0
    assert abs(summ["corners"] - 12) <= 2
    assert summ["smoothing_max_dev_m"] < 1.5
    assert summ["n_points"] == 163
    # Straights held by two points stay straight: away from their ends C is ~0 (R > 20 km).
    xy = t.raw_xy
    seg = np.linalg.norm(np.roll(xy, -1, axis=0) - xy, axis=1)
    long_ones = np.flatnonzero(seg > 300.0)
    assert len(long_ones) == 2
    for i in long_ones:
        a = t.raw_s[i]
        b = t.raw_s[(i + 1) % len(xy)]
        b += t.length_m if b < a else 0.0
        assert np.max(np.abs(t.curvature(np.linspace(a + 50.0, b - 50.0, 500)))) < 5e-5


def test_berlin_deviation_and_widths():
    summ = load_track("berlin_2018").summary()
    assert summ["smoothing_max_dev_m"] < 1.0
    assert summ["width_min_m"] == pytest.approx(6.9, abs=0.1)
    assert summ["width_max_m"] == pytest.approx(23.3, abs=0.1)
    assert summ["length_m"] == pytest.approx(2326.9, abs=2.0)


def test_test_circuit_design():
    t = load_track("test_circuit")
    assert 1000.0 <= t.length_m <= 1500.0
    s = t.s_grid(0.25)
    np.testing.assert_allclose(t.w_left(s), 5.0, atol=1e-12)
    np.testing.assert_allclose(t.w_right(s), 5.0, atol=1e-12)
    corners = t.corners()
    assert [c.direction for c in corners] == ["left", "right", "left", "left", "right", "left"]
    np.testing.assert_allclose([c.min_radius_m for c in corners], [25, 25, 40, 12, 20, 20], rtol=1e-4)
    assert t.smoothing_max_dev_m == 0.0 and t.n_points == 0
    # No curvature jumps: dC/ds stays at the smootherstep ramp's peak slope, 15/8 (1/R) / transition,
    # largest at the hairpin (R = 12 m, 10 m ramps).
    rate = np.abs(t.curvature_rate(s))
    assert np.max(rate) == pytest.approx(15 / 8 / 12 / 10, rel=0.01)
    assert np.max(np.abs(np.diff(t.curvature(s)))) <= 0.25 * np.max(rate) * 1.01
