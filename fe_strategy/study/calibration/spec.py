"""Calibration files: the base (track, car, mesh), the free parameters and the observed laps to fit.

    name = "my_laps"                 # optional: the file name; output results/calibration/<name>.h5
    track = "test_circuit"
    car = "gen2"
    [mesh]
    intervals = 30
    [defaults]                       # case fields shared by every observation
    t_ambient_c = 25.0
    [[free]]
    name = "mass_kg"
    low = 850.0
    high = 1000.0
    start = 900.0                    # optional: the car's value
    prior_sd = 20.0                  # optional: a prior (p - prior) / prior_sd, prior defaults to start
    [[observations]]
    id = "race"                      # case fields as in a study's [[cases]] ...
    power_mode = "race"
    quantity = "lap_time_s"          # ... a quantity, its value and its standard deviation
    value = 74.21
    sd = 0.05
    source = "logger, session 3"
    [[observations]]
    id = "trace"                     # a logged lap's speeds: one residual per point, id "trace@<s_m>"
    power_mode = "race"
    quantity = "speed_trace"
    log = "laps/race_lap.csv"        # relative to this file (fe_strategy.data.logged_lap reads it)
    points = "corners"               # or a spacing in m: points = 50.0
    sd = 0.5                         # m/s, per point
    [[held_out]]                     # the same shape: solved at the fit, never fitted

``load_calibration(path)`` validates the file and ``resolve_calibration(spec, path)`` loads the track and
the car(s) and groups the observations into the cases to solve; every problem is one line naming the
file and the field (``SpecError``), before anything is solved.  The format is in README.md ("Calibration").
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field, ValidationError, field_validator

from fe_strategy.data.cars import Car, load_car
from fe_strategy.data.toml_file import read_toml_file
from fe_strategy.data.track import Track, load_track
from fe_strategy.errors import ConditionsError, SpecError, UserError
from fe_strategy.model.parameters import base_values
from fe_strategy.ocp.conditions import CONDITION_INFO, LapConditions
from fe_strategy.ocp.mesh import Mesh
from fe_strategy.study.reading import StrictModel, merge_case_fields, resolve_ref, validation_error
from fe_strategy.study.spec import CASE_ID_RE, STUDY_NAME_RE, CaseFields, MeshSpec

__all__ = [
    "FREE_PARAMETERS", "QUANTITIES", "CalibrationSpec", "FreeSpec", "ObservationSpec", "ResolvedCalibration",
    "TraceObservation", "load_calibration", "parse_calibration", "point_id", "resolve_calibration",
]

#: The parameters a calibration may fit (each a case condition of ``LapConditions``).
FREE_PARAMETERS = ("mass_kg", "mu_scale", "lift_area_m2", "drag_area_m2", "width_offset_m", "rolling_resistance",
                   "driveline_efficiency", "resistance_scale", "cooling_scale", "regen_share", "brake_bias_front",
                   "entropic_scale", "low_soc_resistance_factor", "paddle_torque_share")
#: A property of the track: it applies to every observation, whatever its car.  The others describe the
#: calibration's car and apply to the observations of that car only (another car keeps its own values).
TRACK_PARAMETERS = ("width_offset_m",)
#: What an observation may measure, and its unit: the lap's figures (``LapSolution`` properties of the same
#: name) and the time between two distances.
LAP_QUANTITY_UNITS = {"lap_time_s": "s", "energy_kwh": "kWh", "delta_t_k": "K", "peak_heat_kw": "kW",
                      "heat_propel_kj": "kJ", "heat_regen_kj": "kJ", "propel_kwh": "kWh", "regen_kwh": "kWh"}
#: ``speed_trace``: a logged lap's speed at chosen points of the centreline (``speed_trace.py``), m/s.
QUANTITY_UNITS = {**LAP_QUANTITY_UNITS, "sector_time_s": "s", "speed_trace": "m/s"}
QUANTITIES = tuple(QUANTITY_UNITS)
DEFAULT_MAX_EVALUATIONS = 60
# Points on which a width offset's bound is checked against the car's width.
WIDTH_CHECK_POINTS = 2000


def _allowed(text: str) -> dict:
    return {"allowed": text}


class FreeSpec(StrictModel):
    name: Literal[FREE_PARAMETERS] = Field(json_schema_extra=_allowed(", ".join(FREE_PARAMETERS)))
    low: float = Field(json_schema_extra=_allowed("a number below high, within what the parameter allows"))
    high: float = Field(json_schema_extra=_allowed("a number above low, within what the parameter allows"))
    start: float | None = Field(default=None, json_schema_extra=_allowed("a number in [low, high] (default: the "
                                                                         "car's value)"))
    prior: float | None = Field(default=None, json_schema_extra=_allowed("a number in [low, high] (default: "
                                                                         "start); needs prior_sd"))
    prior_sd: float | None = Field(default=None, gt=0, json_schema_extra=_allowed("a number > 0, in the "
                                                                                  "parameter's unit"))


POINTS_ALLOWED = '"corners" (each corner\'s minimum-speed point and each straight\'s top-speed point) or a ' \
    "spacing in m > 0 (speed_trace only)"


class ObservationSpec(CaseFields):
    id: str = Field(json_schema_extra=_allowed("1-64 letters, digits, '_', '.', '+', '-', starting with a letter "
                                               "or digit, unique among observations and held_out"))
    quantity: Literal[QUANTITIES] = Field(json_schema_extra=_allowed(", ".join(QUANTITIES)))
    value: float | None = Field(default=None, json_schema_extra=_allowed(
        "the observed number, in the quantity's unit (not for speed_trace: the log gives the values)"))
    sd: float = Field(gt=0, json_schema_extra=_allowed("its standard deviation, a number > 0 in the quantity's "
                                                       "unit (m/s per point for speed_trace)"))
    sector: list[float] | None = Field(default=None, min_length=2, max_length=2, json_schema_extra=_allowed(
        "[s_start_m, s_end_m] along the centreline, 0 <= s_start_m < s_end_m <= the lap length (sector_time_s "
        "only)"))
    log: str | None = Field(default=None, min_length=1, json_schema_extra=_allowed(
        "a logged lap's CSV file, relative to the calibration file (speed_trace only)"))
    points: float | str | None = Field(default=None, json_schema_extra=_allowed(POINTS_ALLOWED))
    source: str = Field(default="", json_schema_extra=_allowed("text: where the number comes from"))

    @field_validator("id")
    @classmethod
    def _id_shape(cls, value: str) -> str:
        if not CASE_ID_RE.match(value):
            raise ValueError("not a valid observation id")
        return value

    @field_validator("points", mode="before")
    @classmethod
    def _points_shape(cls, value):
        if value is None or value == "corners":
            return value
        if isinstance(value, int | float) and not isinstance(value, bool) and np.isfinite(value) and value > 0:
            return float(value)
        raise ValueError("not a choice of points")


class CalibrationSpec(StrictModel):
    name: str = Field(json_schema_extra=_allowed("1-64 letters, digits, '_', '.', '+', '-'"))
    description: str = Field(default="", json_schema_extra=_allowed("text"))
    track: str = Field(min_length=1, json_schema_extra=_allowed("a shipped circuit name or a path to a track file"))
    car: str = Field(min_length=1, json_schema_extra=_allowed("a shipped car name or a path to a car .toml"))
    fitted_car: str | None = Field(default=None, min_length=1, json_schema_extra=_allowed(
        "a path for the fitted car file (default: <name>-car.toml beside the output)"))
    fitted_track: str | None = Field(default=None, min_length=1, json_schema_extra=_allowed(
        "a path for the calibrated track sidecar (default: <name>-track.toml beside the output)"))
    max_evaluations: int = Field(default=DEFAULT_MAX_EVALUATIONS, ge=1, le=10000, json_schema_extra=_allowed(
        "a whole number in [1, 10000]: evaluations of the residuals (each solves every observed case)"))
    mesh: MeshSpec = Field(default_factory=MeshSpec, json_schema_extra=_allowed("a table [mesh]"))
    defaults: CaseFields = Field(default_factory=CaseFields, json_schema_extra=_allowed("a table [defaults]"))
    free: list[FreeSpec] = Field(min_length=1, json_schema_extra=_allowed("an array of tables [[free]], one or "
                                                                          "more"))
    observations: list[ObservationSpec] = Field(min_length=1, json_schema_extra=_allowed(
        "an array of tables [[observations]], one or more"))
    held_out: list[ObservationSpec] = Field(default_factory=list, json_schema_extra=_allowed(
        "an array of tables [[held_out]]"))

    @field_validator("name")
    @classmethod
    def _name_shape(cls, value: str) -> str:
        if not STUDY_NAME_RE.match(value):
            raise ValueError("not a valid calibration name")
        return value


# ---------------------------------------------------------------------------------------------------------
# Reading and validating the file (nothing here needs the track or the car)


def load_calibration(path: str | Path) -> CalibrationSpec:
    """Read and validate a calibration TOML file (one-line SpecError on any problem)."""
    data = read_toml_file(path, "calibration", SpecError)
    path = Path(path)
    return parse_calibration(data, path)


_LABELLED = {"observations": "id", "held_out": "id", "free": "name"}


def _where(table: str, index: int, label: str) -> str:
    return f"{table}[{index}] ({_LABELLED[table]} {label!r})"


def parse_calibration(data: dict, path: str | Path = "<calibration>") -> CalibrationSpec:
    """Validate a calibration given as a dict (the parsed TOML)."""
    data = dict(data)
    if "name" not in data and isinstance(path, Path):
        data["name"] = path.stem
    try:
        spec = CalibrationSpec.model_validate(data)
    except ValidationError as exc:
        loc = exc.errors()[0]["loc"]
        if len(loc) >= 3 and loc[0] in _LABELLED and isinstance(loc[1], int) and loc[2] != _LABELLED[loc[0]]:
            try:
                where = _where(loc[0], loc[1], data[loc[0]][loc[1]][_LABELLED[loc[0]]])
            except (KeyError, IndexError, TypeError):
                where = f"{loc[0]}[{loc[1]}]"
            raise validation_error(path, exc, CalibrationSpec, where, loc_start=2) from None
        raise validation_error(path, exc, CalibrationSpec) from None
    _check_free(spec, path)
    _check_observations(spec, path)
    return spec


def _check_free(spec: CalibrationSpec, path) -> None:
    seen: dict[str, int] = {}
    for i, p in enumerate(spec.free):
        where = f"{path}: {_where('free', i, p.name)}"
        if p.name in seen:
            raise SpecError(f"{where}: name: {p.name} is free twice (free[{seen[p.name]}] and free[{i}]); give each "
                            "parameter once")
        seen[p.name] = i
        info = CONDITION_INFO[p.name]
        for bound in ("low", "high"):
            value = getattr(p, bound)
            if not info.in_range(value):
                raise SpecError(f"{where}: {bound} = {value:g}: outside what {p.name} allows; allowed: {info.allowed}")
        if not p.low < p.high:
            raise SpecError(f"{where}: low = {p.low:g} is not below high = {p.high:g}; give low < high")
        for key in ("start", "prior"):
            value = getattr(p, key)
            if value is not None and not p.low <= value <= p.high:
                raise SpecError(f"{where}: {key} = {value:g}: outside its bounds [{p.low:g}, {p.high:g}]; allowed: a "
                                "number in [low, high]")
        if p.prior is not None and p.prior_sd is None:
            raise SpecError(f"{where}: prior = {p.prior:g} without prior_sd; give prior_sd (the prior's standard "
                            "deviation) or remove prior")


def _check_observations(spec: CalibrationSpec, path) -> None:
    free = {p.name for p in spec.free}
    given_defaults = spec.defaults.model_dump(exclude_unset=True)
    for name in sorted(free & set(given_defaults)):
        raise SpecError(f"{path}: defaults: {name}: is a free parameter of this calibration; remove it here (the "
                        "fit sets it)")
    if spec.defaults.power_mode is not None and spec.defaults.power_limit_kw is not None:
        raise SpecError(f"{path}: defaults: power_mode and power_limit_kw both given; give one of them")
    ids: dict[str, str] = {}
    for table in ("observations", "held_out"):
        for i, obs in enumerate(getattr(spec, table)):
            where = f"{path}: {_where(table, i, obs.id)}"
            if obs.id in ids:
                raise SpecError(f"{path}: {table}[{i}].id = {obs.id!r}: already used by {ids[obs.id]}; ids must be "
                                "unique among observations and held_out")
            ids[obs.id] = f"{table}[{i}]"
            own = obs.model_dump(exclude_unset=True)
            for name in sorted(free & set(own)):
                raise SpecError(f"{where}: {name}: is a free parameter of this calibration; remove it here (the "
                                "fit sets it)")
            if obs.power_mode is not None and obs.power_limit_kw is not None:
                raise SpecError(f"{where}: power_mode and power_limit_kw both given; give one of them")
            if obs.quantity == "sector_time_s":
                if obs.sector is None:
                    raise SpecError(f"{where}: sector: required for quantity sector_time_s; give sector = "
                                    "[s_start_m, s_end_m]")
                if not 0.0 <= obs.sector[0] < obs.sector[1]:
                    raise SpecError(f"{where}: sector = {obs.sector}: needs 0 <= s_start_m < s_end_m")
            elif obs.sector is not None:
                raise SpecError(f"{where}: sector: only for quantity sector_time_s (this one is {obs.quantity}); "
                                "remove it")
            _check_trace_fields(obs, where)
    without_prior = [p.name for p in spec.free if p.prior_sd is None]
    # A speed trace is many residuals (counted once its log is read, in resolve_calibration).
    if len(spec.observations) < len(without_prior) and not any(o.quantity == "speed_trace" for o in spec.observations):
        _too_few(path, len(spec.observations), without_prior)


def _too_few(path, n_observations: int, without_prior: list[str]) -> None:
    raise SpecError(f"{path}: observations: {n_observations} for {len(without_prior)} free parameters without a prior "
                    f"({', '.join(without_prior)}); give at least as many observations, or a prior_sd")


def _check_trace_fields(obs: ObservationSpec, where: str) -> None:
    """A speed trace has a log, points and no value; every other quantity a value and neither log nor points."""
    if obs.quantity == "speed_trace":
        if obs.log is None:
            raise SpecError(f"{where}: log: required for quantity speed_trace; give log = \"path/to/lap.csv\" (a "
                            "logged lap, relative to the calibration file)")
        if obs.points is None:
            raise SpecError(f"{where}: points: required for quantity speed_trace; allowed: {POINTS_ALLOWED}")
        if obs.value is not None:
            raise SpecError(f"{where}: value: not for quantity speed_trace (the log gives the speeds); remove it")
        return
    if obs.value is None:
        raise SpecError(f"{where}: value: required but missing; give the observed number, in the quantity's unit")
    for key in ("log", "points"):
        if getattr(obs, key) is not None:
            raise SpecError(f"{where}: {key}: only for quantity speed_trace (this one is {obs.quantity}); remove it")


# ---------------------------------------------------------------------------------------------------------
# Resolving: track, cars, mesh, the cases to solve


@dataclass(frozen=True)
class Parameter:
    """A free parameter, resolved: its start and prior are numbers."""

    name: str
    unit: str
    low: float
    high: float
    start: float
    prior: float | None
    prior_sd: float | None

    @property
    def range(self) -> float:
        return self.high - self.low


@dataclass(frozen=True)
class Observation:
    """One residual: a scalar observation of the file, or one point of a speed trace (id ``<trace id>@<s_m>``)."""

    id: str
    quantity: str
    value: float
    sd: float
    case_id: str                             # the case whose solve gives its model value
    held_out: bool = False
    source: str = ""
    sector: tuple[float, float] | None = None
    s_m: float | None = None                 # a speed trace's point: where on the centreline
    trace: str | None = None                 # a speed trace's point: the id of its observation in the file
    point_kind: str = ""                     # a speed trace's point: "corner minimum", "top speed" or ""
    point_label: str = ""                    # ... and which corner ("T4") or straight ("T3-T4")

    @property
    def unit(self) -> str:
        return QUANTITY_UNITS[self.quantity]

    @property
    def label(self) -> str:
        if self.s_m is not None:
            where = f" ({self.point_label} {self.point_kind})" if self.point_kind else ""
            return f"{self.quantity} at s = {self.s_m:.1f} m{where}"
        if self.sector is None:
            return self.quantity
        return f"{self.quantity} [{self.sector[0]:g}, {self.sector[1]:g}] m"


def point_id(trace_id: str, s_m: float) -> str:
    """The residual id of a speed trace's point: ``<trace id>@<s_m>`` (s to 0.1 m)."""
    return f"{trace_id}@{s_m:.1f}"


@dataclass(frozen=True)
class TraceObservation:
    """A speed-trace observation of the file: its log, on the centreline, and the points fitted (or held out)."""

    id: str
    case_id: str
    held_out: bool
    log_path: Path
    log: Any                                 # fe_strategy.data.logged_lap.LoggedLap
    points: str | float                      # as the file gives it: "corners" or a spacing in m
    sd_ms: float
    source: str
    point_ids: tuple[str, ...]

    @property
    def points_label(self) -> str:
        return "corner minima and top speeds" if self.points == "corners" else f"every {float(self.points):g} m"


@dataclass(frozen=True)
class CalCase:
    """One lap to solve: the observations of the same conditions (and car) share it."""

    case_id: str
    car_key: str                             # which car (and so which LapProblem)
    fields: dict[str, Any]                   # the given case fields, without the car and the free parameters
    applies: tuple[str, ...]                 # the free parameters that act on this case
    held_out: bool                           # only held-out observations use it

    def sensitivity_factor(self, name: str) -> float:
        """d(the NLP parameter)/d(free parameter ``name``) in this case: its resistance factor for the
        resistance scale (the NLP takes their product), else 1."""
        return float(self.fields.get("resistance_factor", 1.0)) if name == "resistance_scale" else 1.0

    def conditions(self, values: dict[str, float]) -> LapConditions:
        """The case's conditions with these values of the free parameters."""
        return LapConditions(**self.fields, **{n: float(values[n]) for n in self.applies})


@dataclass
class ResolvedCalibration:
    spec: CalibrationSpec
    path: Path | None
    track: Track
    track_ref: str
    car: Car                                 # the calibration's car: the one the fit writes
    car_ref: str
    cars: dict[str, Car]                     # car key -> car (the calibration's is key "")
    mesh: Mesh
    parameters: list[Parameter]
    observations: list[Observation]          # fitted (a speed trace: one per point)
    held_out: list[Observation]
    cases: list[CalCase]
    traces: list[TraceObservation] = field(default_factory=list)   # the speed traces, fitted and held out

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def fitted_cases(self) -> list[CalCase]:
        return [c for c in self.cases if not c.held_out]

    @property
    def held_out_cases(self) -> list[CalCase]:
        return [c for c in self.cases if c.held_out]

    @property
    def file_label(self) -> str:
        return self.path.name if self.path is not None else f"{self.name}.toml"


def _load(kind: str, ref: str, shown, loader):
    try:
        return loader(ref)
    except UserError as exc:
        raise SpecError(f"{shown}: {kind}: {exc}") from None


def _parameters(spec: CalibrationSpec, car: Car, track: Track, shown) -> list[Parameter]:
    car_values = base_values(car)
    out = []
    for i, p in enumerate(spec.free):
        where = f"{shown}: {_where('free', i, p.name)}"
        start = p.start
        if start is None:
            start = car_values.get(p.name, getattr(LapConditions(), p.name))  # width_offset_m: 0
            if not p.low <= start <= p.high:
                raise SpecError(f"{where}: start: not given, and the car's value {start:g} is outside the bounds "
                                f"[{p.low:g}, {p.high:g}]; give start")
        if p.name == "width_offset_m":
            _check_width_bound(p.low, car, track, f"{where}: low")
        prior = p.prior if p.prior is not None else (start if p.prior_sd is not None else None)
        out.append(Parameter(p.name, CONDITION_INFO[p.name].unit, float(p.low), float(p.high), float(start),
                             None if prior is None else float(prior), p.prior_sd))
    return out


def _check_width_bound(offset_m: float, car: Car, track: Track, where: str) -> None:
    s = np.linspace(0.0, float(track.length_m), WIDTH_CHECK_POINTS, endpoint=False)
    try:
        LapConditions(width_offset_m=offset_m).check_track(car, track.w_left(s), track.w_right(s))
    except ConditionsError as exc:
        raise SpecError(f"{where} = {offset_m:g}: leaves the track narrower than the car; allowed: {exc.allowed}"
                        ) from None


def _case_key(conditions: LapConditions, car_key: str) -> tuple:
    return (car_key, tuple(sorted(conditions.case_fields().items(), key=lambda kv: kv[0])))


def resolve_calibration(spec: CalibrationSpec, path: str | Path | None = None) -> ResolvedCalibration:
    """Load the track and the car(s), build the mesh, and group the observations into cases (one lap each)."""
    path = Path(path) if path is not None else None
    shown = path if path is not None else "<calibration>"
    base = path.parent if path is not None else None
    track_ref = resolve_ref(spec.track, base)
    track = _load("track", track_ref, shown, load_track)
    car_ref = resolve_ref(spec.car, base)
    car = _load("car", car_ref, shown, load_car)
    mesh = Mesh(**spec.mesh.model_dump(exclude_none=True))
    parameters = _parameters(spec, car, track, shown)
    free = [p.name for p in parameters]
    cars: dict[str, Car] = {"": car}
    refs: dict[str, str] = {car_ref: ""}
    defaults = spec.defaults.model_dump(exclude_unset=True)
    length = float(track.length_m)

    cases: dict[tuple, CalCase] = {}
    fitted_keys: dict[tuple, tuple[str, str]] = {}   # (case key, quantity, sector) -> observation where
    observations: dict[str, list[Observation]] = {"observations": [], "held_out": []}
    traces: list[TraceObservation] = []
    for table in ("observations", "held_out"):
        for i, obs in enumerate(getattr(spec, table)):
            where = f"{shown}: {_where(table, i, obs.id)}"
            own = obs.model_dump(exclude_unset=True)
            for key in ("id", "quantity", "value", "sd", "sector", "log", "points", "source"):
                own.pop(key, None)
            given = merge_case_fields(defaults, own)
            ref = resolve_ref(given.pop("car", None) or spec.car, base)
            if ref not in refs:
                refs[ref] = ref
                cars[ref] = _load("car", ref, f"{where}", load_car)
            car_key = refs[ref]
            applies = tuple(n for n in free if car_key == "" or n in TRACK_PARAMETERS)
            try:
                resolved = LapConditions(**given).resolve(cars[car_key])
            except ConditionsError as exc:
                raise SpecError(f"{where}: {exc}") from None
            if obs.sector is not None and obs.sector[1] > length + 1e-6:
                raise SpecError(f"{where}: sector = {obs.sector}: beyond the lap; allowed: s_end_m at most the lap "
                                f"length {length:.1f} m of {track.name}")
            key = _case_key(resolved, car_key)
            log_path = _log_path(obs.log, base) if obs.log is not None else None
            what = (key, obs.quantity, tuple(obs.sector) if obs.sector else None, log_path)
            if table == "held_out" and what in fitted_keys:
                raise SpecError(f"{where}: the same case fields and quantity as {fitted_keys[what]}, which is "
                                "fitted; a held-out observation must differ from every fitted one")
            if table == "observations":
                fitted_keys.setdefault(what, f"observations[{i}] (id {obs.id!r})")
            if key not in cases:  # the observations come first: a held-out one may share a fitted case's lap
                cases[key] = CalCase(obs.id, car_key, given, applies, held_out=(table == "held_out"))
            if obs.quantity == "speed_trace":
                trace, points = _speed_trace(obs, log_path, track, cases[key].case_id, table == "held_out", where)
                traces.append(trace)
                observations[table].extend(points)
                continue
            observations[table].append(Observation(
                obs.id, obs.quantity, float(obs.value), float(obs.sd), cases[key].case_id, table == "held_out",
                obs.source, tuple(obs.sector) if obs.sector else None))
    without_prior = [p.name for p in parameters if p.prior_sd is None]
    if len(observations["observations"]) < len(without_prior):
        _too_few(shown, len(observations["observations"]), without_prior)
    return ResolvedCalibration(spec, path, track, track_ref, car, car_ref, cars, mesh, parameters,
                               observations["observations"], observations["held_out"], list(cases.values()), traces)


def _log_path(log: str, base: Path | None) -> Path:
    """A speed trace's log, relative to the calibration file's folder."""
    p = Path(log).expanduser()
    if not p.is_absolute() and base is not None:
        p = base / p
    return p.resolve()


def _speed_trace(obs: ObservationSpec, log_path: Path, track: Track, case_id: str, held_out: bool, where: str
                 ) -> tuple[TraceObservation, list[Observation]]:
    """Read a speed trace's log onto the centreline and expand it into one observation per point."""
    from fe_strategy.data.logged_lap import read_logged_lap
    from fe_strategy.study.calibration.speed_trace import trace_points

    if obs.points != "corners" and float(obs.points) > float(track.length_m):
        raise SpecError(f"{where}: points = {obs.points!r}: a spacing longer than the lap ({float(track.length_m):.1f} "
                        f"m of {track.name}); allowed: {POINTS_ALLOWED}, at most the lap length")
    if not log_path.is_file():
        what = "is a folder, not a file" if log_path.is_dir() else "no such file"
        raise SpecError(f"{where}: log = {obs.log!r}: {what} ({log_path}); give a logged lap's CSV, relative to "
                        "the calibration file")
    try:
        log = read_logged_lap(log_path, track)
    except UserError as exc:
        raise SpecError(f"{where}: log = {obs.log!r}: {exc}") from None
    chosen = trace_points(log, track, obs.points)
    if not chosen:
        raise SpecError(f"{where}: points = {obs.points!r}: chooses no point of the log {log_path} (it covers s = "
                        f"{float(np.min(log.s_m)):.1f} to {float(np.max(log.s_m)):.1f} m of {track.name}'s "
                        f"{float(track.length_m):.1f} m); allowed: {POINTS_ALLOWED}, at most the lap length")
    s = np.array([p.s_m for p in chosen])
    observed = np.asarray(log.speed_at(s), dtype=float)
    points = [Observation(point_id(obs.id, p.s_m), "speed_trace", float(v), float(obs.sd), case_id, held_out,
                          obs.source, None, float(p.s_m), obs.id, p.kind, p.label)
              for p, v in zip(chosen, observed, strict=True)]
    trace = TraceObservation(obs.id, case_id, held_out, log_path, log, obs.points, float(obs.sd), obs.source,
                             tuple(p.id for p in points))
    return trace, points
