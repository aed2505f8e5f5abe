"""A synthetic logged lap from a solved one: a known truth to calibrate against (docs/logged-laps.md).

``sample_lap(solution, track)`` samples a solved lap as a data logger would: at ``rate_hz`` in time from the
start/finish line, the ground speed sqrt(u^2 + v^2) with Gaussian noise of ``speed_noise_ms`` and the GPS
position of the car (the centreline point at s moved by the lap's lateral offset n, in the circuit's
frame) with Gaussian noise of ``gps_noise_m`` on x and on y, from a seeded generator.  Between the
solution's nodes s(t), the speed and n are linear.  ``write_motec_csv`` writes it as MoTeC i2 exports a
CSV: metadata rows, a blank line, the names row (``Time``, ``Ground Speed``, ``GPS X``, ``GPS Y``), the
units row (s, km/h, m, m), a blank line and the data.  No distance channel: the reader would take it
before the GPS and scale it to the circuit's length, and a driven line's distance is not the centreline's.

    lap = problem.solve(LapConditions(power_mode="race", mu_scale=0.92))
    write_motec_csv("lap.csv", sample_lap(lap, track, seed=1), venue=track.name, vehicle="gen2")

``continued_lap(problem, mode, start, base, truth)`` solves the lap at ``truth`` by continuation from
``start`` (the lap at ``base``): the parameters moved in equal steps, each solve warm from the one before.
The lap NLP has more than one local optimum near a braking point (docs/decisions.md, "Synthetic logs: the
truth by continuation").  A calibration walks from the car's values in small
warm steps, so the truth it can recover is the lap such a walk reaches: a synthetic log is sampled from it.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fe_strategy.ocp.conditions import LapConditions

__all__ = ["CONTINUATION_STEPS", "SampledLap", "continued_lap", "sample_lap", "write_motec_csv"]

#: Equal steps of ``continued_lap`` from the start's values to the target's.
CONTINUATION_STEPS = 4

KMH_PER_MS = 3.6


@dataclass(frozen=True)
class SampledLap:
    """A lap sampled in time: what the logger wrote (noisy) and the truth it was sampled from."""

    time_s: np.ndarray
    speed_ms: np.ndarray          # with the speed noise
    x_m: np.ndarray               # GPS, with its noise, in the circuit's frame
    y_m: np.ndarray
    true_s_m: np.ndarray          # the centreline distance of each sample
    true_speed_ms: np.ndarray
    rate_hz: float
    speed_noise_ms: float
    gps_noise_m: float
    seed: int
    lap_time_s: float


def sample_lap(solution, track, *, rate_hz: float = 10.0, speed_noise_ms: float = 0.3, gps_noise_m: float = 1.0,
               seed: int = 0) -> SampledLap:
    """Sample a solved lap (a LapSolution: channels s, t, u, v, n) at ``rate_hz`` from the line, with noise."""
    s = np.asarray(solution["s"], dtype=float)
    t = np.asarray(solution["t"], dtype=float)
    speed = np.hypot(np.asarray(solution["u"], dtype=float), np.asarray(solution["v"], dtype=float))
    n = np.asarray(solution["n"], dtype=float)
    lap_time = float(t[-1])
    times = np.arange(0.0, lap_time, 1.0 / rate_hz)
    s_t = np.interp(times, t, s)
    v_t = np.interp(s_t, s, speed)
    x, y = track.to_xy(s_t, np.interp(s_t, s, n))
    rng = np.random.default_rng(seed)
    # One draw per channel, in this order, so that a seed gives the same log whatever the noise levels.
    dv, dx, dy = (rng.standard_normal(len(times)) for _ in range(3))
    return SampledLap(times, v_t + speed_noise_ms * dv, np.asarray(x) + gps_noise_m * dx,
                      np.asarray(y) + gps_noise_m * dy, s_t, v_t, float(rate_hz), float(speed_noise_ms),
                      float(gps_noise_m), int(seed), lap_time)


def continued_lap(problem, mode: str, start, base: dict[str, float], target: dict[str, float],
                  steps: int = CONTINUATION_STEPS):
    """The lap of ``problem`` (a LapProblem) in power mode ``mode`` at the values ``target``, by continuation
    from ``start``, its solution at ``base`` (the same names): ``steps`` equal steps, each warm from the last.
    Raises ``RuntimeError`` naming the step at which a solve fails."""
    lap = start
    for k in range(1, steps + 1):
        values = {name: base[name] + k / steps * (target[name] - base[name]) for name in target}
        lap = problem.solve(LapConditions(power_mode=mode, **values), warm_start=lap)
        if not lap.stats.ok:
            raise RuntimeError(f"the {mode} lap at step {k}/{steps} towards {values} {lap.stats.status}: "
                               f"{lap.stats.message}")
    return lap


def write_motec_csv(path: str | Path, lap: SampledLap, *, venue: str = "", vehicle: str = "", comment: str = ""
                    ) -> Path:
    """Write the sampled lap as a MoTeC i2 CSV export (speed in km/h, GPS x/y in m); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    end = float(lap.time_s[-1])
    note = comment or (f"synthetic (fe-strategy): {lap.rate_hz:g} Hz, speed noise {lap.speed_noise_ms:g} m/s, GPS "
                       f"noise {lap.gps_noise_m:g} m, seed {lap.seed}")
    meta = [
        ["Format", "MoTeC CSV File", "", "", "Workbook", "fe-strategy synthetic log"],
        ["Venue", venue, "", "", "Worksheet", "speed trace"],
        ["Vehicle", vehicle, "", "", "Vehicle Desc", ""],
        ["Driver", "optimal lap", "", "", "Engine ID", ""],
        ["Device", "synthetic"],
        ["Comment", note, "", "", "Session", "1"],
        ["Log Date", "", "", "", "Origin Time", "0.000", "s"],
        ["Log Time", "", "", "", "Start Time", "0.000", "s"],
        ["Sample Rate", f"{lap.rate_hz:.3f}", "Hz", "", "End Time", f"{end:.3f}", "s"],
        ["Duration", f"{end:.3f}", "s", "", "Start Distance", "0", "m"],
        ["Range", "lap 1", "", "", "End Distance", "", "m"],
        ["Beacon Markers", f"{lap.lap_time_s:.3f}"],
        ["Segment Times", f"{int(lap.lap_time_s // 60)}:{lap.lap_time_s % 60:06.3f}"],
    ]
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as fh:
        w = csv.writer(fh, quoting=csv.QUOTE_ALL, lineterminator="\n")
        w.writerows(meta)
        fh.write("\n")
        w.writerow(["Time", "Ground Speed", "GPS X", "GPS Y"])
        w.writerow(["s", "km/h", "m", "m"])
        fh.write("\n")
        for row in zip(lap.time_s, lap.speed_ms * KMH_PER_MS, lap.x_m, lap.y_m, strict=True):
            w.writerow([f"{row[0]:.3f}", f"{row[1]:.3f}", f"{row[2]:.3f}", f"{row[3]:.3f}"])
    tmp.replace(path)
    return path
