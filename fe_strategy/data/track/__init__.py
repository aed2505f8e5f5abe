"""Circuit (track) model: load a circuit by name or path into a smooth, closed ``Track``.

    from fe_strategy.data.track import load_track
    track = load_track("marrakesh")          # a shipped circuit (data/circuits/marrakesh.toml) or a path
    track.curvature(s); track.w_left(s); track.w_right(s); track.xy(s); track.heading(s)

See docs/tracks.md for the formats, the smoothing and the shipped circuits.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from fe_strategy.data.track.analytic import GENERATORS, clothoid_loop
from fe_strategy.data.track.io import (
    DATA_SUFFIXES,
    RawTrace,
    Sidecar,
    read_data,
    read_sidecar,
    read_toml,
    sidecar_data_name,
    write_offset_sidecar,
)
from fe_strategy.data.track.model import CORNER_CURVATURE_PER_M, GRID_STEP_M, Corner, Track, find_crossing
from fe_strategy.data.track.smoothing import fit_closed_curve, project_to_curve, resample_by_arc_length
from fe_strategy.errors import OptionError, UserError

__all__ = ["CORNER_CURVATURE_PER_M", "Corner", "Track", "TRACKS_DIR", "load_track", "shipped_tracks", "track_sidecar",
           "write_offset_sidecar"]

# The shipped circuits are package data: they install with the package (wheel included).
TRACKS_DIR = Path(__file__).resolve().parents[1] / "circuits"

# Points closer than this to the previous kept point are duplicates, m: they carry no shape at
# the 1 m knot spacing and make the chord-length parameter degenerate.
DUPLICATE_M = 0.1
# Fewest unique points that still describe a closed circuit.
MIN_POINTS = 10
# A trace whose ends are further apart than this is open, not closed (m, and fraction of the lap).
# TUMFTM files leave a one-spacing gap (5 m), Berlin 2018 one of 1.4 m; both are closed.
OPEN_GAP_MAX_M = 50.0
OPEN_GAP_MAX_FRACTION = 0.05
# Raw segments this close along the path may tangle through noise without being a crossing, m.
RAW_CROSSING_MIN_SEPARATION_M = 30.0

# Built tracks by (files, modification times, width): a build is not free and the optimal-control
# code asks for the same circuit many times.  Treat a Track as read-only.
_CACHE: dict[tuple, Track] = {}


def shipped_tracks() -> list[str]:
    """Names of the circuits shipped in fe_strategy/data/circuits/ (one sidecar TOML each)."""
    return sorted(p.stem for p in TRACKS_DIR.glob("*.toml"))


def load_track(name_or_path: str | Path, width_m: float | None = None) -> Track:
    """Load a circuit by shipped name (``marrakesh``) or by path (.toml sidecar, .csv, .json, .geojson).

    ``width_m`` (total usable width, m, split equally left/right) replaces the file's widths; it is
    required for a GPS trace without a sidecar.
    """
    if width_m is not None:
        if isinstance(width_m, bool) or not isinstance(width_m, int | float) or not math.isfinite(width_m) \
                or width_m <= 0:
            raise OptionError("width_m", f"{{option}}: {width_m!r} is not allowed; give the total track width in "
                              "metres (> 0)")
        width_m = float(width_m)
    sidecar, data = _resolve(name_or_path)
    stamp = tuple((str(p), p.stat().st_mtime_ns) for p in (sidecar.path if sidecar else None, data) if p)
    key = (stamp, width_m)
    if key not in _CACHE:
        _CACHE[key] = _build(sidecar, data, width_m)
    return _CACHE[key]


def track_sidecar(name_or_path: str | Path) -> Path | None:
    """The sidecar TOML a circuit loads from (a shipped name's, a .toml path, or a data file's own); None for a
    data file without one."""
    sidecar, _ = _resolve(name_or_path)
    return sidecar.path if sidecar is not None else None


def _resolve(name_or_path: str | Path) -> tuple[Sidecar | None, Path | None]:
    text = str(name_or_path)
    path = Path(text).expanduser()
    looks_like_path = isinstance(name_or_path, Path) or "/" in text or "\\" in text or path.suffix != ""
    if not looks_like_path:
        sidecar_path = TRACKS_DIR / f"{text}.toml"
        if not sidecar_path.is_file():
            known = ", ".join(shipped_tracks()) or "(none)"
            raise UserError(f"unknown circuit '{text}'; known circuits: {known} (or give a path to a "
                            ".toml, .csv, .json or .geojson file)")
        path = sidecar_path
    if not path.exists():
        raise UserError(f"{path}: file not found")
    if path.is_dir():
        raise UserError(f"{path}: is a directory; give a circuit name or a file")
    path = path.resolve()
    if path.suffix.lower() == ".toml":
        sidecar = read_sidecar(path)
        return sidecar, sidecar.data
    if path.suffix.lower() not in DATA_SUFFIXES:
        raise UserError(f"{path}: unknown file format '{path.suffix}'; allowed are .toml (sidecar), "
                        f"{', '.join(DATA_SUFFIXES)}")
    return _find_sidecar(path), path


def _find_sidecar(data: Path) -> Sidecar | None:
    """The sidecar TOML of a data file: <stem>.toml beside it, else a TOML there whose 'data' names it.

    A problem with either is the user's to fix and raised.  Any other TOML in the folder (a study, a
    sidecar of another file, something not UTF-8 or not TOML) is someone else's and skipped unread.
    """
    own = data.with_suffix(".toml")
    if own.is_file():
        sidecar = read_sidecar(own)  # the file's own sidecar: broken is an error, not "no sidecar"
        if sidecar.data == data:
            return sidecar
    for cand in sorted(p for p in data.parent.glob("*.toml") if p != own and p.is_file()):
        try:
            name = sidecar_data_name(read_toml(cand))
        except UserError:
            continue  # unreadable, so it cannot name this file: not its sidecar
        if name is not None and (cand.parent / name).resolve() == data:
            return read_sidecar(cand)
    return None


def _build(sidecar: Sidecar | None, data: Path | None, width_m: float | None) -> Track:
    if sidecar is not None and sidecar.generator is not None:
        return _build_analytic(sidecar, width_m)
    assert data is not None
    trace = read_data(data)
    name = sidecar.name if sidecar else data.stem
    title = sidecar.title if sidecar else (trace.meta.get("name") or data.stem)

    # Widths: --width-m, else the data's own, else the sidecar's.
    has_data_widths = trace.w_left_m is not None
    if sidecar is not None and sidecar.width_total_m is not None and has_data_widths and width_m is None:
        raise UserError(f"{sidecar.path}: [width] given but {data.name} has its own widths; remove [width] "
                        "(or override on the command line with --width-m)")
    if width_m is not None:
        width_total, width_note = width_m, f"width {width_m:g} m from --width-m"
    elif has_data_widths:
        width_total, width_note = None, "widths from the data"
    elif sidecar is not None and sidecar.width_total_m is not None:
        width_total = sidecar.width_total_m
        width_note = f"width {width_total:g} m {sidecar.width_status}"
    else:
        raise UserError(f"{data}: the data has no track widths; give the total width with --width-m W or "
                        "in a sidecar TOML beside it ([width] total_m = ..., see docs/tracks.md)")

    xy, wl, wr, closed_gap = _prepare(trace)
    if width_total is not None:
        wl = wr = np.full(len(xy), 0.5 * width_total)
    offset = _width_offset_m(sidecar, width_m)
    if offset:
        wl, wr = wl + offset, wr + offset
        width_note = width_note.removesuffix(f" {sidecar.width_status}") + _offset_note(sidecar)

    curve = fit_closed_curve(xy)
    if trace.start_xy is not None:
        t0, _ = project_to_curve(curve.x, curve.y, trace.start_xy[None, :],
                                 curve.t_raw[[int(np.argmin(np.linalg.norm(xy - trace.start_xy, axis=1)))]],
                                 max_step=2.0)
        t_start = float(t0[0])
    else:
        t_start = float(curve.t_raw[0])
    n = int(math.ceil(curve.period / GRID_STEP_M))
    length, x, y, psi = resample_by_arc_length(curve, t_start, n)

    if sidecar is not None:
        source = f"{sidecar.source}; licence {sidecar.licence}; {width_note}"
    else:
        source = f"{data.name} (no sidecar: source and licence not recorded); {width_note}"
    info = {"noise_sigma_m": curve.sigma_m, "smoothing_lambda_m3": curve.lam, "pseudo_points": curve.n_pseudo,
            "closing_gap_m": closed_gap, "kind": trace.kind}
    if "geo_origin_deg" in trace.meta:  # where x = y = 0 lies: a logged lap's lat/lon land in this frame
        info["geo_origin_deg"] = trace.meta["geo_origin_deg"]
    return Track(name=name, title=title, source=source, length_m=length, x=x, y=y, psi=psi, raw_xy=xy,
                 raw_w_left_m=wl, raw_w_right_m=wr, n_points=len(xy), fit_info=info, origin=str(data))


def _prepare(trace: RawTrace) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, float]:
    """Drop duplicates, check the trace is a closed, simple loop of enough points."""
    path, xy = trace.path, np.asarray(trace.xy, dtype=float)
    if len(xy) == 0:
        raise UserError(f"{path}: no points")
    keep = [0]
    for i in range(1, len(xy)):
        if np.hypot(*(xy[i] - xy[keep[-1]])) >= DUPLICATE_M:
            keep.append(i)
    # A last point on top of the first closes the loop explicitly (zaggyai, GeoJSON): drop it.
    explicit = len(keep) > 1 and np.hypot(*(xy[keep[-1]] - xy[0])) < DUPLICATE_M
    if explicit:
        keep.pop()
    keep = np.array(keep)
    if len(keep) < MIN_POINTS:
        raise UserError(f"{path}: only {len(keep)} distinct points; need at least {MIN_POINTS} to describe "
                        "a circuit")
    pts = xy[keep]
    wl = trace.w_left_m[keep] if trace.w_left_m is not None else None
    wr = trace.w_right_m[keep] if trace.w_right_m is not None else None
    seg = np.linalg.norm(np.diff(np.vstack([pts, pts[:1]]), axis=0), axis=1)
    lap = float(seg.sum())
    gap = 0.0 if explicit else float(seg[-1])
    limit = min(OPEN_GAP_MAX_M, OPEN_GAP_MAX_FRACTION * lap)
    if gap > limit:
        raise UserError(f"{path}: the trace is open: its ends are {gap:.1f} m apart (more than "
                        f"{limit:.1f} m, the smaller of {OPEN_GAP_MAX_M:g} m and "
                        f"{100 * OPEN_GAP_MAX_FRACTION:g} % of the {lap:.0f} m lap); a circuit must end near "
                        "its start (or repeat its first point)")
    s = np.concatenate([[0.0], np.cumsum(seg)[:-1]])
    hit = find_crossing(pts, s, lap, RAW_CROSSING_MIN_SEPARATION_M)
    if hit is not None:
        raise UserError(f"{path}: the centreline crosses itself (near {hit[0]:.0f} m and {hit[1]:.0f} m "
                        "along the trace); a circuit must be a simple loop (figure-eight layouts are not "
                        "supported)")
    return pts, wl, wr, gap


def _build_analytic(sidecar: Sidecar, width_m: float | None) -> Track:
    if sidecar.generator not in GENERATORS:
        raise UserError(f"{sidecar.path}: generator '{sidecar.generator}' is unknown; allowed: "
                        f"{', '.join(GENERATORS)}")
    width_total = width_m if width_m is not None else sidecar.width_total_m
    if width_total is None:
        raise UserError(f"{sidecar.path}: [width] total_m is required for an analytic circuit")
    length, x, y, psi = clothoid_loop(sidecar.path, sidecar.analytic, GRID_STEP_M)
    note = f"width {width_total:g} m " + ("from --width-m" if width_m is not None else sidecar.width_status)
    offset = _width_offset_m(sidecar, width_m)
    if offset:
        note = f"width {width_total:g} m" + _offset_note(sidecar)
    half = np.array(0.5 * width_total + offset)
    return Track(name=sidecar.name, title=sidecar.title,
                 source=f"{sidecar.source}; licence {sidecar.licence}; {note}",
                 length_m=length, x=x, y=y, psi=psi, raw_xy=None, raw_w_left_m=half,
                 raw_w_right_m=half.copy(), n_points=0, fit_info={"kind": "analytic"},
                 origin=str(sidecar.path))


def _width_offset_m(sidecar: Sidecar | None, width_m: float | None) -> float:
    """The sidecar's [width] offset_m, added to both half-widths; --width-m replaces every width, offset too."""
    if sidecar is None or width_m is not None:
        return 0.0
    return sidecar.width_offset_m


def _offset_note(sidecar: Sidecar) -> str:
    return f", offset {sidecar.width_offset_m:+g} m per side ({sidecar.width_status})"
