"""Write studies/examples/logged_lap_motec.csv: a MoTeC-style logged lap made from a solved optimal lap.

    .venv/bin/fe-strategy solve studies/reference.toml --mesh-intervals 60    # results/reference_k60.h5
    .venv/bin/python tools/make_example_log.py [RESULTS.h5] [--case ref1] [--out studies/examples/...]

The "driver" is slower than the optimal lap where drivers are: each corner's minimum speed 4-9 % lower
(the dip reaching back 60 m into the braking zone and 80 m out of the corner), braking at 75 % of the
optimal lap's hard deceleration (so earlier), and 1.5 % below it everywhere else.  The driver is taken to
follow the optimal line, so the time along the lap is the integral of (path length per metre of
centreline) / speed.  Sampled at 10 Hz in time from the line, with 0.3 m/s of speed noise and 1 m of GPS
noise (seeded: the file is the same on every run), and written the way MoTeC i2 exports a CSV.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

from fe_strategy.data.track import load_track
from fe_strategy.data.track.io import xy_to_lat_lon
from fe_strategy.study import store

ROOT = Path(__file__).resolve().parents[1]
SAMPLE_RATE_HZ = 10.0
SPEED_NOISE_MS = 0.3
GPS_NOISE_M = 1.0
DIP_RANGE = (0.04, 0.09)        # the driver's corner minimum speed, below the optimal's
DIP_BEFORE_M, DIP_AFTER_M = 60.0, 80.0
BRAKE_SHARE = 0.75              # of the optimal lap's hard deceleration (its 95th percentile)
STRAIGHT_SLOWER = 0.015
SEED = 24


def driver_speed(track, s, v_opt, rng) -> np.ndarray:
    """The slower driver's speed on the grid ``s`` (uniform, periodic) from the optimal lap's ``v_opt``."""
    L = float(track.length_m)
    dip = np.zeros_like(s)
    for c in track.corners():
        seg = (np.arange(0.0, (c.s_end_m - c.s_start_m) % L + 0.5, 0.5) + c.s_start_m) % L
        s_min = float(seg[int(np.argmin(np.interp(seg, s, v_opt)))])
        depth = rng.uniform(*DIP_RANGE)
        d = (s - s_min + L / 2) % L - L / 2          # signed distance to the minimum, periodic
        shape = np.where(d < 0, np.clip(1 + d / DIP_BEFORE_M, 0, 1), np.clip(1 - d / DIP_AFTER_M, 0, 1))
        dip = np.maximum(dip, depth * (3 * shape**2 - 2 * shape**3))   # smoothstep: no kinks
    cap = v_opt * (1.0 - np.maximum(dip, STRAIGHT_SLOWER))
    # The optimal lap's hard deceleration, and the driver's braking at a share of it (backward passes).
    h = float(s[1] - s[0])
    decel = -(np.roll(0.5 * v_opt**2, -1) - np.roll(0.5 * v_opt**2, 1)) / (2 * h)
    brake = BRAKE_SHARE * np.percentile(decel[decel > 0], 95)
    v = cap.copy()
    for _ in range(2):                                # twice round: the lap is periodic
        for i in range(len(s) - 1, -1, -1):
            nxt = v[(i + 1) % len(s)]
            v[i] = min(cap[i], np.sqrt(nxt**2 + 2 * brake * h))
    return v


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", nargs="?", default=str(ROOT / "results" / "reference_k60.h5"))
    ap.add_argument("--case", default="ref1")
    ap.add_argument("--out", default=str(ROOT / "studies" / "examples" / "logged_lap_motec.csv"))
    args = ap.parse_args(argv)

    summ = store.read_summary(args.results, args.case)
    sol = store.load_solution(args.results, args.case)
    track = load_track(summ.spec["track"]["ref"])
    ch = sol.channels
    L = float(track.length_m)
    s_n = np.asarray(ch["s"], float)
    rng = np.random.default_rng(SEED)

    s = np.linspace(0.0, L, int(L / 0.5), endpoint=False)
    speed_n = np.hypot(ch["u"], ch["v"])
    v_opt = np.interp(s, s_n, speed_n)
    v_drv = driver_speed(track, s, v_opt, rng)
    # Path length per metre of centreline of the optimal line, S_f V: the driver drives the same line.
    rho = np.interp(s, s_n, np.asarray(ch["sf"]) * speed_n)
    s_c = np.append(s, L)
    dtds = np.append(rho / v_drv, rho[0] / v_drv[0])
    t_c = np.concatenate([[0.0], np.cumsum(0.5 * (dtds[1:] + dtds[:-1]) * np.diff(s_c))])
    lap_s = float(t_c[-1])

    t_k = np.arange(0.0, lap_s, 1.0 / SAMPLE_RATE_HZ)
    s_k = np.interp(t_k, t_c, s_c)
    v_k = np.interp(s_k, s_c, np.append(v_drv, v_drv[0])) + rng.normal(0.0, SPEED_NOISE_MS, len(t_k))
    x_k = np.interp(s_k, s_n, ch["x"]) + rng.normal(0.0, GPS_NOISE_M, len(t_k))
    y_k = np.interp(s_k, s_n, ch["y"]) + rng.normal(0.0, GPS_NOISE_M, len(t_k))
    lat, lon = xy_to_lat_lon(np.column_stack([x_k, y_k]), track.fit_info["geo_origin_deg"])
    ratio = np.interp(s_k, s_c, np.append(v_drv, v_drv[0])) / np.interp(s_k, s_n, speed_n)
    # Same forces on the same line at a lower speed: power scales with speed.
    power_kw = np.interp(s_k, s_n, ch["power_ress"]) * ratio / 1e3
    drive = np.asarray(ch["torque_drive"], float)
    throttle_pct = np.clip(np.interp(s_k, s_n, drive) / max(drive.max(), 1.0), 0, 1) * 100
    # The driver's brake pressure from the driver's own deceleration beyond lift-and-coast (6 m/s^2).
    h = float(s[1] - s[0])
    decel = -(np.roll(0.5 * v_drv**2, -1) - np.roll(0.5 * v_drv**2, 1)) / (2 * h)
    brake_bar = np.clip(np.interp(s_k, s, (decel - 6.0) / (decel.max() - 6.0)), 0, 1) * 80.0
    t_batt = np.interp(s_k, s_n, ch["t_batt_c"])

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    names = ["Time", "Ground Speed", "GPS Latitude", "GPS Longitude", "Throttle Pos", "Brake Pres Front",
             "RESS Power", "Battery Temp"]
    units = ["s", "km/h", "deg", "deg", "%", "bar", "kW", "C"]
    with open(out, "w", newline="") as fh:
        w = csv.writer(fh, quoting=csv.QUOTE_ALL, lineterminator="\n")
        fh.write('"Format","MoTeC CSV File",,,"Workbook",""\n')
        w.writerow(["Venue", track.title, "", "", "Worksheet", ""])
        w.writerow(["Vehicle", summ.spec.get("car_ref", ""), "", "", "Vehicle Desc", "example log"])
        w.writerow(["Driver", f"synthetic, slower than {args.case} (tools/make_example_log.py)", "", "",
                    "Engine ID", ""])
        w.writerow(["Device", "fe-strategy example"])
        w.writerow(["Comment", f"made from {Path(args.results).name}:{args.case}", "", "", "Session", "example"])
        w.writerow(["Sample Rate", f"{SAMPLE_RATE_HZ:.3f}", "Hz", "", "End Time", f"{t_k[-1]:.3f}", "s"])
        w.writerow(["Duration", f"{t_k[-1]:.3f}", "s"])
        fh.write("\n\n")
        w.writerow(names)
        w.writerow(units)
        fh.write("\n\n")
        for row in zip(t_k, v_k * 3.6, lat, lon, throttle_pct, brake_bar, power_kw, t_batt, strict=True):
            w.writerow([f"{row[0]:.3f}", f"{row[1]:.2f}", f"{row[2]:.7f}", f"{row[3]:.7f}", f"{row[4]:.1f}",
                        f"{row[5]:.1f}", f"{row[6]:.2f}", f"{row[7]:.2f}"])
    print(f"wrote {out} ({len(t_k)} rows, {out.stat().st_size / 1e3:.0f} kB): the driver's lap {lap_s:.3f} s "
          f"on the samples' clock, the optimal {sol.lap_time_s:.3f} s")


if __name__ == "__main__":
    main()
