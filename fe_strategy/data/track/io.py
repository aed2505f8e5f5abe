"""Readers for raw circuit data: centreline CSV, zaggyai JSON, GeoJSON and the sidecar TOML.

Every reader returns a ``RawTrace`` in local metres; every problem with a file is a ``UserError``
naming the file, the field and what is allowed.
"""

from __future__ import annotations

import csv
import io
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fe_strategy.data.toml_file import read_text_file
from fe_strategy.errors import UserError, where

# Mean Earth radius (IUGG R1), m.  An equirectangular projection about the first point agrees with
# haversine to under 0.1 m over a 3 km circuit, below the noise of any trace we read.
EARTH_RADIUS_M = 6371008.8

# Data files a sidecar (or a bare path) may name, by suffix.
DATA_SUFFIXES = (".csv", ".json", ".geojson")

# How a width was obtained: surveyed, estimated from public knowledge, exact by construction, or fitted
# to known laps (``fe-strategy calibrate``).
WIDTH_STATUSES = ("measured", "estimated", "exact", "calibrated")
# The fields of a sidecar's [width] table.
WIDTH_FIELDS = ("total_m", "offset_m", "status", "reason")

# Column names of the TUMFTM centreline format (x, y, right half-width, left half-width).
TUMFTM_COLUMNS = ("x_m", "y_m", "w_tr_right_m", "w_tr_left_m")


@dataclass
class RawTrace:
    """Raw circuit geometry in local metres, in the data's driving direction."""

    path: Path
    xy: np.ndarray  # (m, 2), m, open loop as read (closing duplicate still present if the file has one)
    w_right_m: np.ndarray | None = None  # (m,), m, half-width to the right edge, if the file has it
    w_left_m: np.ndarray | None = None
    start_xy: np.ndarray | None = None  # start/finish point if the file names one (else the first point)
    kind: str = "centreline"  # "centreline" (surveyed, with widths) or "gps" (lat/lon trace)
    meta: dict = field(default_factory=dict)


@dataclass
class Sidecar:
    """The small TOML beside a data file: what it is, where it came from, the width if the data lacks it."""

    path: Path
    name: str
    title: str
    source: str
    licence: str
    data: Path | None = None  # the data file (None for an analytic circuit)
    licence_file: Path | None = None
    width_total_m: float | None = None  # total usable width, split equally left/right
    width_status: str | None = None  # one of WIDTH_STATUSES
    width_reason: str | None = None
    width_offset_m: float = 0.0  # added to both usable half-widths (of the data or of total_m)
    generator: str | None = None  # name of an analytic generator instead of a data file
    analytic: dict = field(default_factory=dict)


def _positive_width(path, fieldname: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) \
            or value <= 0:
        raise UserError(f"{where(path, fieldname)}: width must be a positive number of metres, got {value!r}")
    return float(value)


def _width_offset(path, value) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise UserError(f"{where(path, 'width.offset_m')}: must be a number of metres added to both half-widths "
                        f"(negative narrows), got {value!r}")
    return float(value)


def read_toml(path: Path) -> dict:
    """The document of a TOML file; a file that cannot be read, is not UTF-8 or is not TOML is a UserError."""
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise UserError(f"{path}: not a text file (byte {exc.start} cannot be decoded as UTF-8; TOML files "
                        "must be UTF-8)") from None
    except OSError as exc:
        raise UserError(f"{path}: cannot read the file ({exc.strerror})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{path}: not valid TOML ({exc})") from None


def sidecar_data_name(doc: dict) -> str | None:
    """The data file a sidecar document names (its 'data' field), if it names one."""
    value = doc.get("data")
    return value.strip() if isinstance(value, str) and value.strip() else None


def read_sidecar(path: Path) -> Sidecar:
    """Read a circuit's sidecar TOML (see docs/tracks.md for the fields)."""
    doc = read_toml(path)

    known = {"name", "title", "data", "source", "licence", "licence_file", "width", "generator", "analytic"}
    unknown = sorted(set(doc) - known)
    if unknown:
        raise UserError(f"{where(path, unknown[0])}: unknown field; allowed fields are "
                        f"{', '.join(sorted(known))}")

    def text_field(key: str, required: bool = True) -> str | None:
        value = doc.get(key)
        if value is None and not required:
            return None
        if not isinstance(value, str) or not value.strip():
            raise UserError(f"{where(path, key)}: required text field is missing or empty")
        return value.strip()

    name = text_field("name", required=False) or path.stem
    source = text_field("source")
    licence = text_field("licence")
    title = text_field("title", required=False) or name
    generator = text_field("generator", required=False)
    data_name = text_field("data", required=False)
    if (generator is None) == (data_name is None):
        raise UserError(f"{path}: give exactly one of 'data' (a data file beside this TOML) or 'generator'")

    data = None
    if data_name is not None:
        data = (path.parent / data_name).resolve()
        if data.suffix.lower() not in DATA_SUFFIXES:
            raise UserError(f"{where(path, 'data')}: '{data_name}' has an unknown format; allowed suffixes "
                            f"are {', '.join(DATA_SUFFIXES)}")
        if not data.is_file():
            raise UserError(f"{where(path, 'data')}: data file '{data_name}' not found beside the TOML")
    licence_file = None
    lf = text_field("licence_file", required=False)
    if lf is not None:
        licence_file = (path.parent / lf).resolve()
        if not licence_file.is_file():
            raise UserError(f"{where(path, 'licence_file')}: licence file '{lf}' not found beside the TOML")

    width_total = status = reason = None
    offset = 0.0
    width = doc.get("width")
    if width is not None:
        if not isinstance(width, dict):
            raise UserError(f"{where(path, 'width')}: must be a table with total_m (or offset_m), status and "
                            "reason")
        extra = sorted(set(width) - set(WIDTH_FIELDS))
        if extra:
            raise UserError(f"{where(path, 'width.' + extra[0])}: unknown field; allowed: {', '.join(WIDTH_FIELDS)}")
        if "total_m" not in width and "offset_m" not in width:
            raise UserError(f"{where(path, 'width.total_m')}: missing (total usable track width in metres; or "
                            "offset_m alone for data with their own widths)")
        if "total_m" in width:
            width_total = _positive_width(path, "width.total_m", width["total_m"])
        if "offset_m" in width:
            offset = _width_offset(path, width["offset_m"])
        status = width.get("status", "estimated")
        if status not in WIDTH_STATUSES:
            raise UserError(f"{where(path, 'width.status')}: '{status}' is not allowed; use one of "
                            f"{', '.join(WIDTH_STATUSES)}")
        reason = width.get("reason")
        if not isinstance(reason, str) or not reason.strip():
            raise UserError(f"{where(path, 'width.reason')}: say where the width comes from (required)")

    analytic = doc.get("analytic", {})
    if generator is not None and not isinstance(analytic, dict):
        raise UserError(f"{where(path, 'analytic')}: must be a table of generator parameters")
    return Sidecar(path=path, name=name, title=title, source=source, licence=licence, data=data,
                   licence_file=licence_file, width_total_m=width_total, width_status=status,
                   width_reason=reason.strip() if reason else None, width_offset_m=offset, generator=generator,
                   analytic=analytic)


def read_data(path: Path) -> RawTrace:
    """Read a data file by its suffix."""
    suffix = path.suffix.lower()
    if suffix not in DATA_SUFFIXES:
        raise UserError(f"{path}: unknown file format '{path.suffix or '(no suffix)'}'; allowed are "
                        f"{', '.join(DATA_SUFFIXES)} data files or a .toml sidecar")
    text = read_text_file(path)
    if suffix == ".csv":
        return _read_csv(path, text)
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise UserError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    if isinstance(doc, dict) and "pts" in doc:
        return _read_zaggyai(path, doc)
    if isinstance(doc, dict) and doc.get("type") in ("FeatureCollection", "Feature", "LineString"):
        return _read_geojson(path, doc)
    raise UserError(f"{path}: unknown JSON layout; expected a zaggyai track ({{name, pts:[{{lat, lon}}]}}) "
                    "or a GeoJSON LineString / FeatureCollection")


def _read_csv(path: Path, text: str) -> RawTrace:
    """Centreline CSV: ``x_m,y_m,w_tr_right_m,w_tr_left_m`` (TUMFTM), comment lines start with '#'.

    The header may be the last comment line before the data (TUMFTM writes ``# x_m,y_m,...``) or a
    plain first line; ',' or ';' separates fields.  Without widths (only x_m, y_m) the width must
    come from a sidecar or ``--width-m``.
    """
    lines = text.splitlines()
    header: list[str] | None = None
    data_lines: list[tuple[int, str]] = []
    for lineno, line in enumerate(lines, start=1):
        stripped = line.strip()
        if not stripped:
            continue
        if stripped.startswith("#"):
            if not data_lines and "x_m" in stripped:
                header = _split(stripped.lstrip("#"))
            continue
        if not data_lines and header is None and not _looks_numeric(stripped):
            header = _split(stripped)
            continue
        data_lines.append((lineno, stripped))
    if not data_lines:
        raise UserError(f"{path}: no data rows (need columns {','.join(TUMFTM_COLUMNS)})")

    if header is None:
        ncols = len(_split(data_lines[0][1]))
        if ncols == len(TUMFTM_COLUMNS):
            header = list(TUMFTM_COLUMNS)
        else:
            raise UserError(f"{path}: no header line and {ncols} columns; need columns "
                            f"{','.join(TUMFTM_COLUMNS)} (header as '# x_m,y_m,w_tr_right_m,w_tr_left_m')")
    header = [h.strip() for h in header]
    for col in ("x_m", "y_m"):
        if col not in header:
            raise UserError(f"{where(path, 'header')}: missing column '{col}'; columns found: "
                            f"{','.join(header)}; need {','.join(TUMFTM_COLUMNS)}")
    has_right, has_left = "w_tr_right_m" in header, "w_tr_left_m" in header
    if has_right != has_left:
        missing = "w_tr_left_m" if has_right else "w_tr_right_m"
        raise UserError(f"{where(path, 'header')}: missing column '{missing}'; give both half-widths "
                        "w_tr_right_m and w_tr_left_m, or neither (and a width in a sidecar or --width-m)")
    wanted = ["x_m", "y_m"] + (["w_tr_right_m", "w_tr_left_m"] if has_right else [])
    idx = [header.index(c) for c in wanted]

    rows = np.empty((len(data_lines), len(wanted)))
    for r, (lineno, line) in enumerate(data_lines):
        fields = _split(line)
        if len(fields) < len(header):
            raise UserError(f"{where(path, f'line {lineno}')}: {len(fields)} fields, the header has "
                            f"{len(header)}")
        for c, i in enumerate(idx):
            try:
                value = float(fields[i])
            except ValueError:
                raise UserError(f"{where(path, f'line {lineno}, column {wanted[c]}')}: '{fields[i]}' is not "
                                "a number") from None
            if not math.isfinite(value):
                raise UserError(f"{where(path, f'line {lineno}, column {wanted[c]}')}: {fields[i]} is not a "
                                "finite number (NaN or inf are not allowed)")
            rows[r, c] = value
    trace = RawTrace(path=path, xy=rows[:, :2].copy(), kind="centreline")
    if has_right:
        trace.w_right_m, trace.w_left_m = rows[:, 2].copy(), rows[:, 3].copy()
        for name, w in (("w_tr_right_m", trace.w_right_m), ("w_tr_left_m", trace.w_left_m)):
            bad = np.flatnonzero(w <= 0)
            if bad.size:
                lineno = data_lines[bad[0]][0]
                raise UserError(f"{where(path, f'line {lineno}, column {name}')}: half-width {w[bad[0]]:g} "
                                "m; widths must be > 0")
    return trace


def _split(line: str) -> list[str]:
    sep = ";" if line.count(";") > line.count(",") else ","
    return [f.strip() for f in next(csv.reader(io.StringIO(line), delimiter=sep))]


def _looks_numeric(line: str) -> bool:
    try:
        float(_split(line)[0])
    except (ValueError, IndexError):
        return False
    return True


def _project(path: Path, lat_deg: np.ndarray, lon_deg: np.ndarray) -> np.ndarray:
    """Equirectangular projection about the first point: x east, y north, m."""
    if not (np.all(np.isfinite(lat_deg)) and np.all(np.isfinite(lon_deg))):
        raise UserError(f"{path}: a latitude or longitude is not a finite number")
    if np.any(np.abs(lat_deg) > 90) or np.any(np.abs(lon_deg) > 180):
        raise UserError(f"{path}: latitude outside [-90, 90] or longitude outside [-180, 180] degrees")
    return lat_lon_to_xy(lat_deg, lon_deg, (float(lat_deg[0]), float(lon_deg[0])))


def lat_lon_to_xy(lat_deg, lon_deg, origin_deg: tuple[float, float]) -> np.ndarray:
    """Equirectangular projection about ``origin_deg`` (lat, lon): x east, y north, m, one row per point.

    A GPS circuit's ``Track.fit_info["geo_origin_deg"]`` is its origin: a logged lap's latitudes and
    longitudes projected about it land in the circuit's own x/y frame."""
    lat0, lon0 = math.radians(origin_deg[0]), math.radians(origin_deg[1])
    dlon = np.radians(np.asarray(lon_deg, dtype=float)) - lon0
    dlon = (dlon + np.pi) % (2 * np.pi) - np.pi  # a circuit on the antimeridian stays in one piece
    x = EARTH_RADIUS_M * dlon * math.cos(lat0)
    y = EARTH_RADIUS_M * (np.radians(np.asarray(lat_deg, dtype=float)) - lat0)
    return np.column_stack([x, y])


def xy_to_lat_lon(xy, origin_deg: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of ``lat_lon_to_xy``: (lat, lon) in degrees of points (x east, y north, m)."""
    xy = np.atleast_2d(np.asarray(xy, dtype=float))
    lat0, lon0 = math.radians(origin_deg[0]), math.radians(origin_deg[1])
    lat = lat0 + xy[:, 1] / EARTH_RADIUS_M
    lon = lon0 + xy[:, 0] / (EARTH_RADIUS_M * math.cos(lat0))
    return np.degrees(lat), np.degrees(lon)


def _read_zaggyai(path: Path, doc: dict) -> RawTrace:
    """zaggyai/track_data: ``{name, short_name, start_finish, pts: [{lat, lon, elev}]}``, lat/lon 1e-7 deg."""
    pts = doc["pts"]
    if not isinstance(pts, list) or not pts:
        raise UserError(f"{where(path, 'pts')}: must be a non-empty list of {{lat, lon}} points")

    def latlon(p, label: str) -> tuple[float, float]:
        if not isinstance(p, dict) or "lat" not in p or "lon" not in p:
            raise UserError(f"{where(path, label)}: each point needs 'lat' and 'lon'")
        out = []
        for key in ("lat", "lon"):
            v = p[key]
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise UserError(f"{where(path, f'{label}.{key}')}: {v!r} is not a number")
            # The format stores integers in 1e-7 deg; plain floats are taken as degrees.
            out.append(v * 1e-7 if isinstance(v, int) else float(v))
        return out[0], out[1]

    ll = np.array([latlon(p, f"pts[{i}]") for i, p in enumerate(pts)], dtype=float)
    start = None
    if isinstance(doc.get("start_finish"), dict):
        start = np.array([latlon(doc["start_finish"], "start_finish")])
    allpts = ll if start is None else np.vstack([ll, start])
    xy = _project(path, allpts[:, 0], allpts[:, 1])
    trace = RawTrace(path=path, xy=xy[: len(ll)], kind="gps",
                     meta={"name": doc.get("name"), "geo_origin_deg": (float(allpts[0, 0]), float(allpts[0, 1]))})
    if start is not None:
        trace.start_xy = xy[-1]
    return trace


def _read_geojson(path: Path, doc: dict) -> RawTrace:
    """A GeoJSON LineString of [lon, lat] (bare, as a Feature, or the only one in a FeatureCollection)."""
    lines = []
    if doc["type"] == "LineString":
        lines = [doc]
    elif doc["type"] == "Feature":
        lines = [doc.get("geometry") or {}]
    else:
        for feat in doc.get("features") or []:
            geom = (feat or {}).get("geometry") or {}
            if geom.get("type") == "LineString":
                lines.append(geom)
    lines = [g for g in lines if g.get("type") == "LineString"]
    if len(lines) != 1:
        raise UserError(f"{path}: found {len(lines)} LineString geometries; need exactly one (the circuit)")
    coords = lines[0].get("coordinates")
    try:
        arr = np.array([[float(c[0]), float(c[1])] for c in coords], dtype=float)
    except (TypeError, ValueError, IndexError):
        raise UserError(f"{where(path, 'coordinates')}: must be a list of [lon, lat] number pairs") from None
    if arr.ndim != 2 or len(arr) == 0:
        raise UserError(f"{where(path, 'coordinates')}: empty LineString")
    return RawTrace(path=path, xy=_project(path, arr[:, 1], arr[:, 0]), kind="gps",
                    meta={"geo_origin_deg": (float(arr[0, 1]), float(arr[0, 0]))})


def _path_from(target_dir: Path, file: Path) -> str:
    """``file`` relative to ``target_dir`` when it is below it, else absolute (a sidecar names its files so)."""
    try:
        return file.resolve().relative_to(target_dir.resolve()).as_posix()
    except ValueError:
        return str(file.resolve())


def write_offset_sidecar(source: Path, target: Path, offset_m: float, reason: str) -> Path:
    """Write a copy of the sidecar ``source`` at ``target`` whose [width] adds ``offset_m`` to both half-widths.

    The copy names the same data (and licence) file, by a path relative to the new sidecar's folder or an
    absolute one; an offset the source already has is added to (the calibration solved on top of it).  The
    width becomes ``status = "calibrated"`` with ``reason`` (the previous width's reason kept after it)."""
    from fe_strategy.data.toml_writer import dumps, write_atomic

    source, target = Path(source), Path(target)
    sidecar = read_sidecar(source)
    doc = {k: v for k, v in read_toml(source).items() if k != "name"}  # the new file's name is its own stem
    if sidecar.data is not None:
        doc["data"] = _path_from(target.parent, sidecar.data)
    if sidecar.licence_file is not None:
        doc["licence_file"] = _path_from(target.parent, sidecar.licence_file)
    width = dict(doc.get("width") or {})
    before = f"{sidecar.width_status or 'given'}: {sidecar.width_reason}" if sidecar.width_reason else ""
    width["offset_m"] = float(sidecar.width_offset_m + offset_m)
    width["status"] = "calibrated"
    width["reason"] = reason + (f"; the width before the offset ({before})" if before else "")
    # The width table goes last so that every plain key of the document stays above the tables.
    doc = {**{k: v for k, v in doc.items() if k != "width"}, "width": width}
    target.parent.mkdir(parents=True, exist_ok=True)
    header = f"Written by fe-strategy from {source} with a calibrated width offset (docs/tracks.md)."
    write_atomic(target, dumps(doc, header))
    read_sidecar(target)  # what we wrote must read back
    return target
