"""Speed traces as calibration observations: which points of a logged lap are fitted, and the model's speed there.

An observation ``quantity = "speed_trace"`` names a logged lap (``log``, read by
``fe_strategy.data.logged_lap.read_logged_lap`` onto the circuit's centreline distance s) and the points of
the centreline where the model's speed is compared with the log's:

* ``points = "corners"``: each corner of the circuit's corner list (``Track.corners()``) at the log's
  minimum speed inside it, and each stretch between two consecutive corners at the log's top speed there
  (kept only where that maximum lies strictly inside the stretch: a true top speed, not the edge of a
  corner that is taken flat out).  The points are located on the log smoothed over ``LOCATE_SAMPLES``
  samples, so the noise of one sample does not choose the point it is then compared at (the minimum of noisy
  samples is biased low, the maximum high); the value compared is the log's own speed there.
* ``points = 50.0``: every 50 m of s from 0 (a log that closes the lap is interpolated across the line).

Speeds are in m/s throughout: the log's (whatever unit its file gives) and the model's, the speed of the
centre of mass over the ground, sqrt(u^2 + v^2), linearly interpolated in s between the solution's nodes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["LOCATE_SAMPLES", "TracePoint", "corner_points", "model_speed_ms", "model_trace", "spaced_points",
           "trace_points"]

#: Samples of the centred moving average on which the corner points are located (7 samples: 0.7 s at 10 Hz).
LOCATE_SAMPLES = 7
# Points closer than this along s are one point, m.
SAME_POINT_M = 0.5


@dataclass(frozen=True)
class TracePoint:
    s_m: float
    kind: str            # "corner minimum", "top speed" or "" (a regular spacing)
    label: str           # "T4" (a corner's number), "T3-T4" (the stretch between two corners) or ""


def model_speed_ms(solution, s_m) -> np.ndarray:
    """The solved lap's ground speed sqrt(u^2 + v^2) at centreline distances ``s_m``, m/s."""
    s, speed = model_trace(solution)
    return np.interp(np.asarray(s_m, dtype=float), s, speed)


def model_trace(solution) -> tuple[np.ndarray, np.ndarray]:
    """(s at the nodes, m; ground speed there, m/s) of a solved lap."""
    s = np.asarray(solution["s"], dtype=float)
    return s, np.hypot(np.asarray(solution["u"], dtype=float), np.asarray(solution["v"], dtype=float))


def _smoothed(v: np.ndarray, samples: int = LOCATE_SAMPLES) -> np.ndarray:
    """Centred moving average; at the ends over the samples there are."""
    k = np.ones(min(samples, len(v)))
    return np.convolve(v, k, mode="same") / np.convolve(np.ones_like(v), k, mode="same")


def _in_region(s: np.ndarray, start: float, end: float) -> np.ndarray:
    """Samples with s in [start, end]; a region with end < start wraps past the start line."""
    return (s >= start) & (s <= end) if start <= end else (s >= start) | (s <= end)


def corner_points(s_m: np.ndarray, speed_ms: np.ndarray, corners) -> list[TracePoint]:
    """Each corner's minimum-speed point and each straight's top-speed point of a log (s increasing)."""
    s_m, smooth = np.asarray(s_m, dtype=float), _smoothed(np.asarray(speed_ms, dtype=float))
    minima: list[tuple[float, int, str]] = []            # (s, sample index, corner label)
    for c in corners:
        inside = np.flatnonzero(_in_region(s_m, c.s_start_m, c.s_end_m))
        if inside.size:
            i = int(inside[np.argmin(smooth[inside])])
            minima.append((float(s_m[i]), i, f"T{c.number}"))
    minima.sort()
    out = [TracePoint(s, "corner minimum", label) for s, _, label in minima]
    n = len(s_m)
    for k, (_, i, label) in enumerate(minima):
        j, next_label = (minima[k + 1][1], minima[k + 1][2]) if k + 1 < len(minima) else (minima[0][1], minima[0][2])
        # The samples strictly between two corner minima, in driving order (the last stretch crosses the line).
        between = np.arange(i + 1, j) if j > i else np.concatenate([np.arange(i + 1, n), np.arange(0, j)])
        if between.size < 3:
            continue
        top = int(np.argmax(smooth[between]))
        if 0 < top < between.size - 1:                   # strictly inside: a top speed, not a flat-out corner
            out.append(TracePoint(float(s_m[between[top]]), "top speed", f"{label}-{next_label}"))
    return _distinct(out)


def spaced_points(s_m: np.ndarray, step_m: float, length_m: float, periodic: bool = True) -> list[TracePoint]:
    """Every ``step_m`` of s from 0 below the lap length: all of them on a lap the log closes (its speed is
    interpolated across the line as between any two rows), else those between its first and last rows."""
    grid = np.arange(0.0, float(length_m), float(step_m))
    lo, hi = (-np.inf, np.inf) if periodic else (float(np.min(s_m)), float(np.max(s_m)))
    return [TracePoint(float(s), "", "") for s in grid if lo <= s <= hi]


def _distinct(points: list[TracePoint]) -> list[TracePoint]:
    out: list[TracePoint] = []
    for p in sorted(points, key=lambda p: p.s_m):
        if not out or p.s_m - out[-1].s_m > SAME_POINT_M:
            out.append(p)
    return out


def trace_points(log, track, points: str | float) -> list[TracePoint]:
    """The points of ``log`` (a LoggedLap on ``track``'s centreline) that ``points`` chooses, by increasing s."""
    if points == "corners":
        return corner_points(log.s_m, log.speed_ms, track.corners())
    periodic = getattr(log, "length_m", None) is not None      # the reader's logs close the lap
    return spaced_points(log.s_m, float(points), float(track.length_m), periodic)
