"""A logged lap (a driven lap from a data logger's CSV) placed on a circuit's centreline distance s.

    lap = read_logged_lap(Path("lap.csv"), load_track("marrakesh-fit"))
    lap.s_m, lap.speed_ms, lap.speed_at(s_m), lap.lap_time_s, lap.channels

The CSV (docs/logged-laps.md):

* a header row of channel names, and the units either in a second row (as MoTeC i2's CSV export writes
  them, after its metadata rows ``"Format","MoTeC CSV File"`` ... and before the blank line(s) and the
  data) or in the names (``Speed [km/h]``, ``Speed (km/h)``, ``speed_kmh``);
* channels recognised by name (``CHANNEL_NAMES``): time, distance, speed, latitude/longitude or x/y,
  throttle, brake, RESS power (+ discharging) and battery temperature; the others are ignored.

Distance along the lap, in order of preference:

1. a distance channel, scaled to the circuit's length (the first row is the start/finish line, the line
   comes again half a step after the last row);
2. the GPS points (lat/lon in the circuit's own projection, or x/y in its frame) projected onto the
   centreline, the nearest point searched forward from the previous one so the projection follows the
   lap, then made increasing (noise at low speed can step back a metre);
3. the speed integrated over time, scaled to the circuit's length.

Every bad log is a ``UserError``: one line naming the file, the column or field, what is wrong and what
is allowed.
"""

from __future__ import annotations

import csv
import io
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fe_strategy.data.toml_file import read_text_file
from fe_strategy.data.track.io import lat_lon_to_xy
from fe_strategy.errors import UserError

# --------------------------------------------------------------------------------------------- channels

#: Recognised column names per field, normalised (lower case, '_', '-' and '.' as spaces), in order of
#: preference when a log has several (MoTeC loggers often carry both a ground speed and a GPS speed).
CHANNEL_NAMES: dict[str, tuple[str, ...]] = {
    "time_s": ("time", "t", "elapsed time", "session time", "time elapsed"),
    "distance_m": ("distance", "lap distance", "dist", "lap dist", "s", "d", "distance travelled"),
    "speed_ms": ("ground speed", "gps speed", "speed", "vehicle speed", "corr speed", "car speed", "velocity",
                 "speed over ground", "v", "vcar"),
    "lat_deg": ("gps latitude", "latitude", "lat", "gps lat"),
    "lon_deg": ("gps longitude", "longitude", "lon", "long", "lng", "gps lon", "gps long"),
    "x_m": ("x", "pos x", "position x", "gps x", "x position", "x pos"),
    "y_m": ("y", "pos y", "position y", "gps y", "y position", "y pos"),
    "throttle": ("throttle", "throttle pos", "throttle position", "throttle pedal", "throttle pedal pos",
                 "accelerator", "accelerator pedal", "pedal pos", "tps"),
    "brake": ("brake", "brake pos", "brake position", "brake pedal", "brake pedal pos", "brake pres",
              "brake pressure", "brake press", "brake pres front", "brake pressure front", "front brake pressure"),
    "power_kw": ("ress power", "battery power", "hv power", "hv battery power", "pack power", "power ress",
                 "batt power", "dc power"),
    "t_batt_c": ("battery temp", "battery temperature", "batt temp", "t batt", "t batt c", "ress temp",
                 "ress temperature", "pack temp", "hv battery temp"),
}

# Units per field: normalised unit -> (scale, offset) to the field's unit (value * scale + offset).
_TIME = {"s": (1.0, 0.0), "sec": (1.0, 0.0), "secs": (1.0, 0.0), "ms": (1e-3, 0.0), "min": (60.0, 0.0)}
_LENGTH = {"m": (1.0, 0.0), "km": (1e3, 0.0), "ft": (0.3048, 0.0), "mi": (1609.344, 0.0)}
_SPEED = {"km/h": (1 / 3.6, 0.0), "kph": (1 / 3.6, 0.0), "kmh": (1 / 3.6, 0.0), "km/hr": (1 / 3.6, 0.0),
          "m/s": (1.0, 0.0), "mps": (1.0, 0.0), "ms": (1.0, 0.0), "mph": (0.44704, 0.0)}
_ANGLE = {"deg": (1.0, 0.0), "degrees": (1.0, 0.0), "degree": (1.0, 0.0)}
_FRACTION = {"%": (0.01, 0.0), "pct": (0.01, 0.0), "percent": (0.01, 0.0), "-": (1.0, 0.0), "frac": (1.0, 0.0),
             "ratio": (1.0, 0.0), "0-1": (1.0, 0.0)}
_PRESSURE = {"bar": (1.0, 0.0), "kpa": (0.01, 0.0), "psi": (0.0689476, 0.0), "mpa": (10.0, 0.0)}
_POWER = {"kw": (1.0, 0.0), "w": (1e-3, 0.0), "mw": (1e3, 0.0)}
_TEMPERATURE = {"c": (1.0, 0.0), "degc": (1.0, 0.0), "k": (1.0, -273.15)}
UNITS: dict[str, dict[str, tuple[float, float]]] = {
    "time_s": _TIME, "distance_m": _LENGTH, "speed_ms": _SPEED, "lat_deg": _ANGLE, "lon_deg": _ANGLE,
    "x_m": {"m": (1.0, 0.0)}, "y_m": {"m": (1.0, 0.0)}, "throttle": _FRACTION,
    "brake": {**_FRACTION, **_PRESSURE}, "power_kw": _POWER, "t_batt_c": _TEMPERATURE,
}
# How each field is described in messages.
FIELD_TITLES = {"time_s": "time", "distance_m": "distance", "speed_ms": "speed", "lat_deg": "latitude",
                "lon_deg": "longitude", "x_m": "x", "y_m": "y", "throttle": "throttle", "brake": "brake",
                "power_kw": "RESS power", "t_batt_c": "battery temperature"}
_ALL_UNITS = {u for table in UNITS.values() for u in table}

# A distance channel (or integrated speed) this far from the circuit's length is not one lap of it.
MAX_LENGTH_MISMATCH = 0.10
# A distance spanning the circuit's length to this fraction already is its centreline s, closing the lap
# (``fe-strategy export``'s ``s [m]``): taken unscaled, the last row on the line again.
CLOSED_LAP_TOLERANCE = 5e-4
# Largest step between two rows along s (and the gap left at either end of the lap), m.
MAX_GAP_M = 100.0
# Fewest rows that make a lap.
MIN_ROWS = 10
# A GPS row this close behind the line (or past it at the end) is on it: rounding of the coordinates, m.
LINE_TOLERANCE_M = 0.05
# Spacing of the candidates of the forward search of the GPS projection, m.
GPS_SEARCH_STEP_M = 0.5
# The forward search looks back this far (GPS noise) and ahead this far plus twice the step between the
# two fixes, m.
GPS_SEARCH_BACK_M = 5.0
GPS_SEARCH_AHEAD_M = 10.0


# --------------------------------------------------------------------------------------------- the lap


@dataclass
class LoggedLap:
    """One logged lap on a circuit's centreline distance, SI-like units named in each field.

    ``throttle`` is a fraction 0..1; ``brake`` a fraction 0..1 from a pedal position (%), or a pressure in
    bar from a pressure channel (``channels["brake"]`` says which); ``power_kw`` is RESS power, positive
    when the battery discharges.  ``channels`` maps each field to the CSV column that fed it, with its unit
    (``s_m`` to how the distance was placed)."""

    path: Path
    s_m: np.ndarray                         # centreline distance, strictly increasing, in [0, length_m]
    speed_ms: np.ndarray
    time_s: np.ndarray | None
    power_kw: np.ndarray | None
    throttle: np.ndarray | None
    brake: np.ndarray | None
    t_batt_c: np.ndarray | None
    channels: dict[str, str]
    length_m: float | None = None           # the circuit's length: the lap is periodic in s
    n_m: np.ndarray | None = None           # lateral offset from the centreline of a GPS trace, m (> 0 left)

    def _wrap_gap_m(self) -> float:
        """Distance from the last row over the line to the first, m (0 when the rows close the lap)."""
        if self.length_m is None:
            return 0.0
        return max(float(self.s_m[0] + self.length_m - self.s_m[-1]), 0.0)

    def at(self, values: np.ndarray, s_m) -> np.ndarray:
        """A per-row channel (``speed_ms``, ``power_kw``...) at centreline distance ``s_m``, linear between
        rows and, the lap being periodic, across the line."""
        s = np.asarray(s_m, dtype=float)
        xp, vp = self.s_m, np.asarray(values, dtype=float)
        if self.length_m is None:
            return np.interp(s, xp, vp)
        L = float(self.length_m)
        if self._wrap_gap_m() > 0.0:
            xp = np.concatenate([[self.s_m[-1] - L], xp, [self.s_m[0] + L]])
            vp = np.concatenate([[vp[-1]], vp, [vp[0]]])
        # Inside the lap as it is (a closed log's last row is at L), outside it wrapped.
        return np.interp(np.where((s >= 0.0) & (s <= L), s, np.mod(s, L)), xp, vp)

    def speed_at(self, s_m) -> np.ndarray:
        """Speed at centreline distance ``s_m``, m/s, linear between rows and across the line."""
        return self.at(self.speed_ms, s_m)

    def _sample_times(self) -> tuple[np.ndarray, float]:
        """Time of each row from the first, s, and the lap time (the wrap step included)."""
        gap = self._wrap_gap_m()
        v = self.speed_ms
        if self.time_s is not None:
            t = np.asarray(self.time_s, dtype=float) - float(self.time_s[0])
            wrap = gap / (0.5 * (v[0] + v[-1])) if gap > 0 else 0.0
        else:  # trapezoids of 1/v over s
            inv = 1.0 / v
            t = np.concatenate([[0.0], np.cumsum(0.5 * (inv[1:] + inv[:-1]) * np.diff(self.s_m))])
            wrap = gap * 0.5 * (inv[0] + inv[-1])
        return t, float(t[-1] + wrap)

    @property
    def lap_time_s(self) -> float:
        """The lap time: from the time channel when logged, else the integral of ds / v, s."""
        return self._sample_times()[1]

    def time_at(self, s_m) -> np.ndarray:
        """Time since the start/finish line at centreline distance ``s_m`` in [0, length], s: the time
        channel (or the integral of ds / v) linear between rows and across the line; ``lap_time_s`` at the
        lap's length."""
        t, lap = self._sample_times()
        xp, tp = self.s_m, t
        if self.length_m is not None and self._wrap_gap_m() > 0.0:
            L = float(self.length_m)
            xp = np.concatenate([[self.s_m[-1] - L], xp, [self.s_m[0] + L]])
            tp = np.concatenate([[t[-1] - lap], tp, [t[0] + lap]])
        t0 = float(np.interp(0.0, xp, tp))
        return np.interp(np.asarray(s_m, dtype=float), xp, tp) - t0


# --------------------------------------------------------------------------------------------- reading


@dataclass
class _Column:
    index: int
    name: str
    base: str                               # normalised name without its unit
    unit: str | None                        # as written (None: none given)
    unit_in_name: bool = False

    @property
    def label(self) -> str:
        """The column with its unit, as ``LoggedLap.channels`` names it: ``Speed [km/h]``."""
        return self.name if self.unit_in_name else f"{self.name} [{self.unit}]"


def _norm_name(text: str) -> str:
    return " ".join(re.sub(r"[_\-.]+", " ", text.strip().lower()).split())


def _norm_unit(text: str) -> str:
    u = text.strip().lower().replace("°", "deg").replace(" ", "")
    return {"degreesc": "degc", "degcelsius": "degc", "celsius": "c", "kelvin": "k"}.get(u, u)


def split_name(name: str) -> tuple[str, str | None]:
    """(normalised base name, unit or None) of a column name: ``Speed [km/h]``, ``Speed (km/h)``,
    ``speed_kmh`` (a last ``_token`` that is a known unit) or a bare ``Speed``."""
    m = re.match(r"^(.*?)\s*[\[(]\s*([^\])]*?)\s*[\])]\s*$", name.strip())
    if m:
        return _norm_name(m.group(1)), m.group(2)
    if "_" in name:
        head, tail = name.strip().rsplit("_", 1)
        if head and _norm_unit(tail) in _ALL_UNITS and _norm_unit(tail) not in ("-", "%"):
            return _norm_name(head), tail
    return _norm_name(name), None


def _read_rows(path: Path) -> list[tuple[int, list[str]]]:
    text = read_text_file(path, encoding="utf-8-sig", hint="give a CSV log")
    lines = text.splitlines()
    last = next((ln for ln in reversed(lines) if ln.strip()), "")
    delimiter = ";" if ";" in last else "\t" if "\t" in last else ","
    rows = []
    for lineno, line in enumerate(lines, start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        cells = [c.strip() for c in next(csv.reader(io.StringIO(line), delimiter=delimiter))]
        while cells and cells[-1] == "":
            cells.pop()
        if cells:
            rows.append((lineno, cells))
    return rows


def _is_number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True


def _numeric_row(cells: list[str]) -> bool:
    filled = [c for c in cells if c != ""]
    return bool(filled) and all(_is_number(c) for c in filled)


def _parse_table(path: Path) -> tuple[list[_Column], list[tuple[int, list[str]]]]:
    """The columns (name, normalised base, unit) and the data rows (line number, cells)."""
    rows = _read_rows(path)
    if not rows:
        raise UserError(f"{path}: empty file; give a CSV log with a header row of channel names and the data")
    motec = rows[0][1][0].lower() == "format" and len(rows[0][1]) > 1 and "motec" in rows[0][1][1].lower()
    first = next((k for k, (_, cells) in enumerate(rows) if _numeric_row(cells)), None)
    if first is None:
        raise UserError(f"{path}: no data rows (rows of numbers after the header)")
    if first == 0:
        raise UserError(f"{path}: no header row; the first row must name the channels (e.g. Time [s], "
                        "Speed [km/h]), or the units go in a second row")
    header_k, units_k = first - 1, None
    if first >= 2:
        cand, above = rows[first - 1][1], rows[first - 2][1]
        filled = [c for c in cand if c]
        looks_like_units = sum(_norm_unit(c) in _ALL_UNITS for c in filled) >= 0.5 * max(len(filled), 1)
        if motec or (len(above) >= len(cand) and looks_like_units):
            header_k, units_k = first - 2, first - 1
    header = rows[header_k][1]
    units = rows[units_k][1] if units_k is not None else None
    columns = []
    for i, name in enumerate(header):
        if not name:
            continue
        base, unit = split_name(name)
        in_name = unit is not None
        if units is not None and i < len(units) and units[i] != "":
            unit, in_name = units[i], False
        columns.append(_Column(i, name, base, unit, in_name))
    data = rows[first:]
    for lineno, cells in data:
        if not _numeric_row(cells):
            bad = next(c for c in cells if c and not _is_number(c))
            col = header[cells.index(bad)] if cells.index(bad) < len(header) else f"field {cells.index(bad) + 1}"
            raise UserError(f"{path}: line {lineno}, column {col!r}: {bad!r} is not a number; data rows hold "
                            "numbers only (an empty cell is a missing value)")
    return columns, data


def _values(path: Path, col: _Column, data, lines: list[int]) -> np.ndarray:
    out = np.full(len(data), np.nan)
    for r, (_, cells) in enumerate(data):
        if col.index < len(cells) and cells[col.index] != "":
            out[r] = float(cells[col.index])
    bad = np.flatnonzero(~np.isfinite(out) & ~np.isnan(out))
    if bad.size:
        raise UserError(f"{path}: line {lines[bad[0]]}, column {col.name!r}: not a finite number")
    return out


def _find(columns: list[_Column], fieldname: str) -> _Column | None:
    for alias in CHANNEL_NAMES[fieldname]:
        for col in columns:
            if col.base == alias:
                return col
    return None


def _converted(path: Path, col: _Column, fieldname: str, raw: np.ndarray) -> tuple[np.ndarray, str]:
    table = UNITS[fieldname]
    allowed = ", ".join(table)
    title = FIELD_TITLES[fieldname]
    if col.unit is None or col.unit.strip() == "":
        raise UserError(f"{path}: column {col.name!r} ({title}): no unit; give it in a units row below the "
                        f"names (MoTeC) or in the name, e.g. '{col.name} [{next(iter(table))}]'; allowed units: "
                        f"{allowed}")
    key = _norm_unit(col.unit)
    if key not in table:
        raise UserError(f"{path}: column {col.name!r} ({title}): unknown unit {col.unit!r}; allowed units: "
                        f"{allowed}")
    scale, offset = table[key]
    return raw * scale + offset, col.label


def read_logged_lap(path: Path, track) -> LoggedLap:
    """Read a logged lap CSV (module docstring, docs/logged-laps.md) and place it on ``track``'s centreline.

    A bad log raises ``UserError``: no speed channel, a unit missing or unknown, a distance or time that
    does not increase, a GPS trace off the circuit by more than its width, a log that is not one lap."""
    path = Path(path)
    columns, data = _parse_table(path)
    lines = [ln for ln, _ in data]
    found = {f: _find(columns, f) for f in CHANNEL_NAMES}
    if found["speed_ms"] is None:
        names = ", ".join(repr(c.name) for c in columns) or "(none)"
        raise UserError(f"{path}: no speed channel; columns found: {names}; name one 'Speed', 'Ground Speed' or "
                        "'GPS Speed' with a unit (km/h, m/s or mph)")
    # What places the rows on s; only the channels used need units (lat/lon or x/y, not both).
    placing = (["distance_m"] if found["distance_m"] is not None else _gps_fields(found, track) or ["time_s"])
    used_fields = {"speed_ms", "time_s", "power_kw", "throttle", "brake", "t_batt_c", *placing}
    values, channels = {}, {}
    for f, col in found.items():
        if col is not None and f in used_fields:
            values[f], channels[f] = _converted(path, col, f, _values(path, col, data, lines))

    # Rows missing what places them or their speed are dropped (a GPS fix lost for a sample).
    needed = ["speed_ms", *[f for f in placing if f in values]]
    if "time_s" in values:
        needed.append("time_s")
    keep = np.all([np.isfinite(values[f]) for f in needed], axis=0)
    if keep.sum() < MIN_ROWS:
        raise UserError(f"{path}: {int(keep.sum())} rows with speed and position; a lap needs at least {MIN_ROWS}")
    lines_kept = [ln for ln, k in zip(lines, keep, strict=True) if k]
    values = {f: v[keep] for f, v in values.items()}

    speed = values["speed_ms"]
    k = int(np.argmin(speed))
    if speed[k] <= 0.0:
        raise UserError(f"{path}: line {lines_kept[k]}, column {found['speed_ms'].name!r}: speed {speed[k]:g}; a "
                        "flying lap has speed > 0 on every row")
    time = values.get("time_s")
    if time is not None:
        _check_increasing(path, time, lines_kept, found["time_s"].name, "time")

    L = float(track.length_m)
    n_m = None
    if "distance_m" in values:
        d = values["distance_m"]
        _check_increasing(path, d, lines_kept, found["distance_m"].name, "distance")
        s, how = _scaled_to_lap(path, d - d[0], L, f"distance {channels['distance_m']}")
        channels["s_m"] = how
        keep = np.ones(len(s), dtype=bool)
    elif placing != ["time_s"]:
        s, n_m, keep, how = _place_gps(path, values, placing, track, lines_kept, channels)
        channels["s_m"] = how
    elif time is not None:
        d = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(time))])
        s, how = _scaled_to_lap(path, d, L, f"speed {channels['speed_ms']} integrated over time "
                                f"{channels['time_s']}")
        channels["s_m"] = how
        keep = np.ones(len(s), dtype=bool)
    else:
        raise UserError(f"{path}: no channel places the rows on the lap; give a distance (m, km), GPS position "
                        "(GPS Latitude / GPS Longitude in deg, or x / y in m in the circuit's frame) or a time (s) "
                        "to integrate the speed over")
    values = {f: v[keep] for f, v in values.items()}
    lines_kept = [ln for ln, k in zip(lines_kept, keep, strict=True) if k]
    _check_covers_lap(path, s, L, lines_kept)

    def optional(name: str) -> np.ndarray | None:
        v = values.get(name)
        if v is None or not np.isfinite(v).any():
            return None
        ok = np.isfinite(v)
        return v if ok.all() else np.interp(s, s[ok], v[ok])  # a missing sample between two logged ones

    used = {"s_m", "speed_ms", "time_s", "power_kw", "throttle", "brake", "t_batt_c"}
    channels = {f: c for f, c in channels.items() if f in used}
    for name in ("power_kw", "throttle", "brake", "t_batt_c"):
        if optional(name) is None:
            channels.pop(name, None)
    return LoggedLap(path=path, s_m=s, speed_ms=values["speed_ms"], time_s=values.get("time_s"),
                     power_kw=optional("power_kw"), throttle=optional("throttle"), brake=optional("brake"),
                     t_batt_c=optional("t_batt_c"), channels=channels, length_m=L, n_m=n_m)


def _check_increasing(path: Path, v: np.ndarray, lines: list[int], column: str, what: str) -> None:
    step = np.diff(v)
    bad = np.flatnonzero(step <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise UserError(f"{path}: line {lines[i]}, column {column!r}: {what} not increasing ({v[i]:g} after "
                        f"{v[i - 1]:g}); one lap's {what} must increase from row to row")


def _scaled_to_lap(path: Path, d: np.ndarray, L: float, source: str) -> tuple[np.ndarray, str]:
    """A distance from the first row (the line) scaled to the lap: the lap's logged length is the last row
    plus half a step (the line lies somewhere in the step after the last row: half a step is never more
    than half a step wrong), unless the rows already close a lap of this length."""
    span = float(d[-1])
    if abs(span - L) <= CLOSED_LAP_TOLERANCE * L:
        logged = span
    else:
        logged = span + 0.25 * (float(d[1] - d[0]) + float(d[-1] - d[-2]))
    if abs(logged / L - 1.0) > MAX_LENGTH_MISMATCH:
        raise UserError(f"{path}: {source}: covers {logged:.0f} m, the circuit is {L:.0f} m long; a log holds one "
                        f"lap of this circuit (its distance within {MAX_LENGTH_MISMATCH:.0%} of the length)")
    scale = L / logged
    return d * scale, f"{source}, scaled x{scale:.5f} to the circuit's {L:.1f} m"


def _gps_fields(found: dict, track) -> list[str] | None:
    def has(*names):
        return all(found.get(n) is not None for n in names)

    if has("lat_deg", "lon_deg") and "geo_origin_deg" in track.fit_info:
        return ["lat_deg", "lon_deg"]
    if has("x_m", "y_m"):
        return ["x_m", "y_m"]
    if has("lat_deg", "lon_deg"):
        return ["lat_deg", "lon_deg"]  # an error below: this circuit has no geographic origin
    return None


def _place_gps(path: Path, values: dict, fields: list[str], track, lines: list[int], channels: dict):
    """s (increasing, in [0, L]) and lateral offset of the GPS rows, the rows kept and how s was found."""
    L = float(track.length_m)
    if fields == ["lat_deg", "lon_deg"]:
        origin = track.fit_info.get("geo_origin_deg")
        if origin is None:
            raise UserError(f"{path}: columns {channels['lat_deg']!r}, {channels['lon_deg']!r}: latitude and "
                            f"longitude need a circuit surveyed in them; {track.name} has no geographic origin: "
                            "give x / y in m in the circuit's frame, or a distance channel")
        lat, lon = values["lat_deg"], values["lon_deg"]
        if np.any(np.abs(lat) > 90) or np.any(np.abs(lon) > 180):
            raise UserError(f"{path}: columns {channels['lat_deg']!r}, {channels['lon_deg']!r}: latitude outside "
                            "[-90, 90] or longitude outside [-180, 180] degrees")
        xy = lat_lon_to_xy(lat, lon, origin)
        source = f"{channels['lat_deg']}, {channels['lon_deg']}"
    else:
        xy = np.column_stack([values["x_m"], values["y_m"]])
        source = f"{channels['x_m']}, {channels['y_m']}"
    s_run, n = project_along_lap(track, xy)
    s_mod = np.mod(s_run, L)
    width = np.asarray(track.w_left(s_mod) + track.w_right(s_mod), dtype=float)
    k = int(np.argmax(np.abs(n) - width))
    if abs(n[k]) > width[k]:
        raise UserError(f"{path}: line {lines[k]}, columns {source}: the GPS point lies {abs(n[k]):.0f} m from the "
                        f"centreline of {track.name} (near s = {s_mod[k]:.0f} m), more than the circuit's width there "
                        f"({width[k]:.1f} m); GPS must lie on the circuit (lat/lon in deg, x/y in m in its frame)")
    s = strictly_increasing(s_run)
    # A row just before the line, or past it at the end, is another lap's (a rounding error is not).
    keep = (s >= -LINE_TOLERANCE_M) & (s <= L + LINE_TOLERANCE_M)
    s = np.clip(s, 0.0, L)
    keep &= np.concatenate([np.diff(s) > 0, [True]])  # of rows clipped onto the line, one stays
    return s[keep], n[keep], keep, f"{source} projected on the centreline"


def project_along_lap(track, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centreline distance (continuous along the lap: it may start just below 0 and run past L) and lateral
    offset of each point, searched forward from the previous point's foot so that the projection never
    jumps to another part of the circuit that passes close by."""
    xy = np.atleast_2d(np.asarray(xy, dtype=float))
    L = float(track.length_m)
    s0, _ = track.project(xy[:1])
    s_prev = float(s0[0]) if s0[0] < 0.5 * L else float(s0[0]) - L
    out = np.empty(len(xy))
    out[0] = s_prev
    for i in range(1, len(xy)):
        chord = float(np.hypot(*(xy[i] - xy[i - 1])))
        cand = np.arange(s_prev - GPS_SEARCH_BACK_M - chord, s_prev + GPS_SEARCH_AHEAD_M + 2 * chord,
                         GPS_SEARCH_STEP_M)
        cx, cy = track.xy(cand)
        s_prev = float(cand[int(np.argmin((cx - xy[i, 0]) ** 2 + (cy - xy[i, 1]) ** 2))])
        out[i] = s_prev
    # Newton on the foot-point condition from the nearest candidate, in steps no longer than the search's.
    return track.foot_points(xy, out, max_step_m=GPS_SEARCH_STEP_M, tol_m=1e-9)


def strictly_increasing(values: np.ndarray) -> np.ndarray:
    """The closest non-decreasing sequence (least squares: pool adjacent violators), with each run of equal
    values spread evenly inside the gaps to its neighbours so the result increases strictly."""
    v = np.asarray(values, dtype=float)
    means: list[float] = []
    counts: list[int] = []
    for x in v:
        means.append(float(x))
        counts.append(1)
        while len(means) > 1 and means[-2] >= means[-1]:
            m2, c2 = means.pop(), counts.pop()
            m1, c1 = means.pop(), counts.pop()
            means.append((m1 * c1 + m2 * c2) / (c1 + c2))
            counts.append(c1 + c2)
    out = np.empty(len(v))
    k = 0
    for j, (m, c) in enumerate(zip(means, counts, strict=True)):
        if c == 1:
            out[k] = m
        else:
            below = 0.5 * (m - means[j - 1]) if j > 0 else None
            above = 0.5 * (means[j + 1] - m) if j + 1 < len(means) else None
            below = below if below is not None else above if above is not None else 0.5
            above = above if above is not None else below
            out[k:k + c] = m - below + (np.arange(c) + 0.5) / c * (below + above)
        k += c
    return out


def _check_covers_lap(path: Path, s: np.ndarray, L: float, lines: list[int]) -> None:
    if len(s) < MIN_ROWS:
        raise UserError(f"{path}: {len(s)} rows on the lap; a lap needs at least {MIN_ROWS}")
    steps = np.diff(s)
    k = int(np.argmax(steps))
    if steps[k] > MAX_GAP_M:
        raise UserError(f"{path}: lines {lines[k]}-{lines[k + 1]}: {steps[k]:.0f} m between two rows (s = "
                        f"{s[k]:.0f} to {s[k + 1]:.0f} m); a log covers the lap with at most {MAX_GAP_M:.0f} m "
                        "between rows")
    if s[0] > MAX_GAP_M or L - s[-1] > MAX_GAP_M:
        raise UserError(f"{path}: the rows cover s = {s[0]:.0f} to {s[-1]:.0f} m of the {L:.0f} m lap; a log holds "
                        f"one whole lap (at most {MAX_GAP_M:.0f} m missing at the line)")


__all__ = ["CHANNEL_NAMES", "UNITS", "LoggedLap", "project_along_lap", "read_logged_lap", "split_name",
           "strictly_increasing"]
