"""A logged lap against the optimal one (``fe-strategy compare``): where the time went, corner by corner.

Both laps live on the circuit's centreline distance s.  On a common grid (every metre, the optimal lap's
nodes and the segment boundaries):

* the optimal lap's time t_opt(s) is its own time channel (the integral of S_f ds, S_f = dt/ds);
* the log's time t_log(s) is its time channel, placed on s (``LoggedLap.time_at``); a log without one
  gets t_log(s) = integral of S_f V / v_log ds: its speed v_log along the optimal lap's line, whose path
  length per metre of centreline is S_f V (V the optimal lap's speed), i.e. t_opt(s) plus the integral of
  (V / v_log - 1) dt_opt;
* delta_t(s) = t_log(s) - t_opt(s), positive where the log has lost time.

Segments cover the lap as the sector sheet's do (``report.sectors``): from the exit of one corner to the
exit of the next, ``Tk`` ending at the exit of corner k, ``S/F`` from the last exit to the line.  A
segment's delta is delta_t(end) - delta_t(start), so the segments add up to the lap-time difference
exactly (delta_t(0) = 0).

Per corner (``Track.corners()``): the speed at its entry and exit (curvature region) and its minimum in
between, log and optimal; the braking point of each, where the deceleration from the speed trace
(smoothed over ``BRAKE_SMOOTH_M``) last rises above ``BRAKE_DECEL_MS2`` before the corner's minimum speed.
With RESS power in the log, the energy of each segment, log and optimal.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from fe_strategy.data.logged_lap import LoggedLap, read_logged_lap
from fe_strategy.errors import UserError
from fe_strategy.report.sectors import corner_boundaries

# Spacing of the common grid, m.
GRID_STEP_M = 1.0
# Braking: a deceleration above this, m/s^2: between lift-and-coast and hard braking (docs/decisions.md,
# "Logged laps: the braking threshold").
BRAKE_DECEL_MS2 = 8.0
# The deceleration is the speed trace's, averaged over this distance (a logged speed is noisy), m.
BRAKE_SMOOTH_M = 20.0
# A lighter moment inside one braking zone (a two-stage stop, logger noise) shorter than this, m.
BRAKE_GAP_M = 25.0
# A braking point is looked for at most this far before the corner's minimum speed, m.
BRAKE_SEARCH_M = 500.0
# Speeds this close to a corner's minimum are its minimum-speed stretch, m/s.
MIN_PLATEAU_MS = 0.01
KWH_J = 3.6e6


@dataclass
class CornerComparison:
    number: int
    name: str                       # "T3"
    direction: str
    s_start_m: float
    s_end_m: float
    entry_log_kmh: float
    entry_opt_kmh: float
    min_log_kmh: float
    min_opt_kmh: float
    s_min_log_m: float
    s_min_opt_m: float
    exit_log_kmh: float
    exit_opt_kmh: float
    brake_log_s_m: float | None     # None: no braking before the corner (taken flat out or coasting)
    brake_opt_s_m: float | None
    segment: str                    # the segment ending at this corner's exit
    delta_s: float                  # its time lost (+) or gained (-)


@dataclass
class SegmentComparison:
    name: str
    s_start_m: float
    s_end_m: float
    corners: list[int]              # corners whose apex lies in the segment
    time_log_s: float
    time_opt_s: float
    delta_s: float                  # time_log_s - time_opt_s
    energy_log_kwh: float | None    # None without a RESS power channel in the log
    energy_opt_kwh: float


@dataclass
class CompareCurves:
    """The figure's curves on the common grid (not in the JSON)."""

    s_m: np.ndarray
    speed_log_kmh: np.ndarray
    speed_opt_kmh: np.ndarray
    delta_t_s: np.ndarray


@dataclass
class LapComparison:
    log_path: str
    results_path: str
    case_id: str
    track: str
    length_m: float
    lap_time_log_s: float
    lap_time_opt_s: float
    delta_s: float                  # lap_time_log_s - lap_time_opt_s
    energy_log_kwh: float | None
    energy_opt_kwh: float
    time_source: str                # how the log's time along s was found
    channels: dict[str, str]        # the log's columns by field
    corners: list[CornerComparison]
    segments: list[SegmentComparison]
    curves: CompareCurves = field(repr=False)

    def to_dict(self) -> dict:
        """Every figure but the curves, JSON-ready (None where a value does not exist)."""
        out = asdict(self)
        out.pop("curves")
        return _plain(out)


def _plain(value):
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


# --------------------------------------------------------------------------------------------- the pieces


def segment_bounds(track) -> tuple[list[float], list[str], list[list[int]]]:
    """Boundaries [0, exits..., L], each segment's name and the corners with an apex in it."""
    L = float(track.length_m)
    bounds = [0.0, *corner_boundaries(track), L]
    corners = track.corners()
    names, inside = [], []
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        ending = [c for c in corners if abs(float(c.s_end_m) % L - b) < 1e-3]
        names.append(f"T{ending[0].number}" if ending else "S/F")
        inside.append([c.number for c in corners if a <= float(c.s_apex_m) % L < b])
    return bounds, names, inside


def deceleration(speed_of_s, length_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(s, -dv/dt) on a periodic 1 m grid from a speed trace v(s): d(v^2/2)/ds averaged over BRAKE_SMOOTH_M."""
    n = max(int(math.ceil(length_m / GRID_STEP_M)), 8)
    h = length_m / n
    s = np.arange(n) * h
    e = 0.5 * np.asarray(speed_of_s(s), dtype=float) ** 2
    a = (np.roll(e, -1) - np.roll(e, 1)) / (2 * h)          # v dv/ds = dv/dt, periodic
    w = max(int(round(BRAKE_SMOOTH_M / h)), 1)
    padded = np.concatenate([a[-w:], a, a[:w]])
    smooth = np.convolve(padded, np.ones(w) / w, mode="same")[w:-w]
    return s, -smooth


def braking_point(s: np.ndarray, decel: np.ndarray, s_min_m: float, search_m: float) -> float | None:
    """Where the braking that ends at the minimum-speed point ``s_min_m`` began: going back from it (at most
    ``search_m``), the first stretch of deceleration above BRAKE_DECEL_MS2, to its start."""
    n = len(s)
    h = float(s[1] - s[0])
    k0 = int(round(s_min_m / h)) % n
    steps = int(search_m / h)
    braking = decel > BRAKE_DECEL_MS2
    j = 0
    while j < steps and not braking[(k0 - j) % n]:
        j += 1
    if j >= steps:
        return None
    gap = int(round(BRAKE_GAP_M / h))
    start = j
    while j < steps:
        # Back over the braking stretch, and over a lighter moment of it shorter than BRAKE_GAP_M.
        ahead = [(k0 - j - 1 - g) % n for g in range(min(gap, steps - j - 1) + 1)]
        nxt = next((g for g, k in enumerate(ahead) if braking[k]), None)
        if nxt is None:
            break
        j += nxt + 1
        start = j
    return float(s[(k0 - start) % n])


def _corner_speeds(speed_of_s, c, L: float) -> tuple[float, float, float, float]:
    """(entry, minimum, its s, exit) speed of a corner, m/s; a corner may wrap through the line.  The
    minimum's s is the middle of the stretch within MIN_PLATEAU_MS of it (a steady-state arc is one)."""
    end = float(c.s_end_m) if c.s_end_m >= c.s_start_m else float(c.s_end_m) + L
    s = np.append(np.arange(float(c.s_start_m), end, 0.25), end)
    v = np.asarray(speed_of_s(np.mod(s, L)), dtype=float)
    k = int(np.argmin(v))
    near = v <= v[k] + MIN_PLATEAU_MS
    lo = hi = k
    while lo > 0 and near[lo - 1]:
        lo -= 1
    while hi < len(v) - 1 and near[hi + 1]:
        hi += 1
    return float(v[0]), float(v[k]), float(s[(lo + hi) // 2] % L), float(v[-1])


# --------------------------------------------------------------------------------------------- comparison


def compare_laps(log: LoggedLap, solution, track, case_id: str = "", results_path: str = "") -> LapComparison:
    """The comparison of a logged lap with a solved one (``LapSolution``) on ``track`` (module docstring)."""
    ch = solution.channels
    L = float(track.length_m)
    s_n = np.asarray(ch["s"], dtype=float)
    if abs(float(s_n[-1]) - L) > 1e-3 * L:
        raise UserError(f"{results_path}: case {case_id!r}: its lap is {s_n[-1]:.1f} m, the circuit {track.name} "
                        f"{L:.1f} m; compare a log with a lap of the same circuit")
    v_n = np.hypot(np.asarray(ch["u"], dtype=float), np.asarray(ch["v"], dtype=float))
    t_n = np.asarray(ch["t"], dtype=float) - float(ch["t"][0])
    e_n = np.asarray(ch["energy_j"], dtype=float) - float(ch["energy_j"][0])

    bounds, names, inside = segment_bounds(track)
    grid = np.unique(np.concatenate([np.linspace(0.0, L, max(int(math.ceil(L / GRID_STEP_M)), 8) + 1), s_n,
                                     np.asarray(bounds)]))
    grid = grid[(grid >= 0.0) & (grid <= L)]

    def opt_speed(s):
        return np.interp(s, s_n, v_n)

    v_opt = opt_speed(grid)
    t_opt = np.interp(grid, s_n, t_n)
    v_log = log.speed_at(grid)
    if log.time_s is not None:
        t_log = log.time_at(grid)
        time_source = f"time channel {log.channels.get('time_s', '')}".strip()
    else:
        # dt of the log on the optimal line: S_f V / v_log ds = dt_opt + (V / v_log - 1) dt_opt, integrated
        # over the optimal lap's own time so that a uniformly slower log is exactly t_opt / factor.
        extra = v_opt / v_log - 1.0
        t_log = t_opt + np.concatenate([[0.0], np.cumsum(0.5 * (extra[1:] + extra[:-1]) * np.diff(t_opt))])
        time_source = "no time channel: the integral of ds / v along the optimal lap's line"
    delta = t_log - t_opt

    e_log = None
    if log.power_kw is not None:
        p = log.at(log.power_kw, grid)
        e_log = np.concatenate([[0.0], np.cumsum(0.5 * (p[1:] + p[:-1]) * np.diff(t_log))]) * 1e3  # J

    def on_grid(values, s):
        return float(np.interp(s, grid, values))

    segments = []
    for (a, b), name, corners_in in zip(zip(bounds[:-1], bounds[1:], strict=True), names, inside, strict=True):
        segments.append(SegmentComparison(
            name=name, s_start_m=a, s_end_m=b, corners=corners_in,
            time_log_s=on_grid(t_log, b) - on_grid(t_log, a), time_opt_s=on_grid(t_opt, b) - on_grid(t_opt, a),
            delta_s=on_grid(delta, b) - on_grid(delta, a),
            energy_log_kwh=None if e_log is None else (on_grid(e_log, b) - on_grid(e_log, a)) / KWH_J,
            energy_opt_kwh=float(np.interp(b, s_n, e_n) - np.interp(a, s_n, e_n)) / KWH_J))

    s_dec, dec_log = deceleration(log.speed_at, L)
    _, dec_opt = deceleration(opt_speed, L)
    corners = list(track.corners())
    by_segment = {seg.name: seg for seg in segments}
    rows = []
    opt = [_corner_speeds(opt_speed, c, L) for c in corners]
    logged = [_corner_speeds(log.speed_at, c, L) for c in corners]

    def search_m(mins: list[tuple], i: int) -> float:
        # Braking for a corner starts after the previous corner's minimum speed.
        back = (mins[i][2] - mins[i - 1][2]) % L if len(mins) > 1 else L
        return min(BRAKE_SEARCH_M, back) if back > 0 else BRAKE_SEARCH_M

    for i, c in enumerate(corners):
        entry_l, min_l, s_min_l, exit_l = logged[i]
        entry_o, min_o, s_min_o, exit_o = opt[i]
        seg = by_segment.get(f"T{c.number}")
        rows.append(CornerComparison(
            number=c.number, name=f"T{c.number}", direction=c.direction, s_start_m=float(c.s_start_m),
            s_end_m=float(c.s_end_m), entry_log_kmh=entry_l * 3.6, entry_opt_kmh=entry_o * 3.6,
            min_log_kmh=min_l * 3.6, min_opt_kmh=min_o * 3.6, s_min_log_m=s_min_l, s_min_opt_m=s_min_o,
            exit_log_kmh=exit_l * 3.6, exit_opt_kmh=exit_o * 3.6,
            brake_log_s_m=braking_point(s_dec, dec_log, s_min_l, search_m(logged, i)),
            brake_opt_s_m=braking_point(s_dec, dec_opt, s_min_o, search_m(opt, i)),
            segment=seg.name if seg else "", delta_s=seg.delta_s if seg else float("nan")))

    lap_log, lap_opt = float(t_log[-1]), float(t_opt[-1])
    return LapComparison(
        log_path=str(log.path), results_path=str(results_path), case_id=case_id, track=track.name, length_m=L,
        lap_time_log_s=lap_log, lap_time_opt_s=lap_opt, delta_s=lap_log - lap_opt,
        energy_log_kwh=None if e_log is None else float(e_log[-1]) / KWH_J,
        energy_opt_kwh=float(e_n[-1]) / KWH_J, time_source=time_source, channels=dict(log.channels),
        corners=rows, segments=segments,
        curves=CompareCurves(s_m=grid, speed_log_kmh=v_log * 3.6, speed_opt_kmh=v_opt * 3.6, delta_t_s=delta))


def compare_from_file(log_path, results_path, case_id: str) -> LapComparison:
    """Read the case's lap from a results file and its circuit from the case's spec, read the log on that
    circuit, and compare them."""
    from fe_strategy.data.track import load_track
    from fe_strategy.study import store as results

    results.check_results_file(results_path)
    summ = results.read_summary(results_path, case_id)
    if not summ.ok:
        raise UserError(f"{results_path}: case {case_id!r} is {summ.status} ({summ.message}); it has no lap to "
                        "compare a log with")
    track_spec = summ.spec.get("track")
    ref = track_spec.get("ref") if isinstance(track_spec, dict) else None
    if not ref:
        raise UserError(f"{results_path}: case {case_id!r} does not name its track; the log is placed on the "
                        "case's circuit")
    try:
        track = load_track(ref)
    except UserError as exc:
        raise UserError(f"{results_path}: case {case_id!r}: cannot load its track {ref} ({exc})") from None
    solution = results.load_solution(results_path, case_id)
    log = read_logged_lap(Path(log_path), track)
    return compare_laps(log, solution, track, case_id=case_id, results_path=str(results_path))


def write_figure(comparison: LapComparison, path) -> Path:
    """The figure of ``fe_strategy.plots.compare`` as a PNG (or any format matplotlib knows by suffix)."""
    from fe_strategy.plots.compare import DPI, compare_figure

    path = Path(path)
    fig = compare_figure(comparison)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=DPI)
    except OSError as exc:
        raise UserError(f"{path}: cannot write the figure ({exc.strerror})") from None
    except ValueError as exc:  # an unknown suffix
        raise UserError(f"{path}: cannot write the figure ({exc}); give a .png, .pdf or .svg path") from None
    return path
