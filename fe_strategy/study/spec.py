"""Study specifications: a TOML file naming a track, a car, a mesh, optional phases and the cases to solve.

    name = "reference"
    track = "marrakesh"          # shipped circuit name, or a path (relative to the study file)
    car = "gen2"                 # shipped car name, or a path
    [mesh]
    intervals = 400
    [defaults]                   # case fields shared by every case
    t_ambient_c = 25.0
    [[cases]]
    id = "ref1"
    power_mode = "race"
    [grid]                       # one more case per combination (on top of [defaults])
    energy_cap_kwh = [1.4, 1.6]

``load_study(path)`` validates the file (unknown keys and out-of-range values are one-line UserErrors
naming the file and the field); ``resolve_study(spec)`` loads the track and the car(s), expands the
grid and turns every case into ``LapConditions``.  The format is documented in docs/study-runner.md.
"""

from __future__ import annotations

import dataclasses
import itertools
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field, ValidationError, create_model, field_validator

from fe_strategy.data.cars import Car, load_car
from fe_strategy.data.toml_file import read_toml_file
from fe_strategy.data.track import Track, load_track
from fe_strategy.errors import ConditionsError, OptionError, SpecError, UserError
from fe_strategy.ocp.conditions import (
    CONDITION_FIELDS,
    CONDITION_INFO,
    POWER_MODES,
    ConditionInfo,
    LapConditions,
    Phase,
)
from fe_strategy.ocp.mesh import Mesh
from fe_strategy.study.reading import StrictModel, merge_case_fields, resolve_ref, validation_error

__all__ = [
    "CASE_FIELDS", "POWER_MODES", "CaseFields", "CaseSpec", "MeshSpec", "PhaseSpec", "ResolvedCase",
    "ResolvedStudy", "StudySpec", "expand_cases", "load_study", "parse_study", "resolve_study",
]

# Case ids become HDF5 group names and file-name parts: no slashes, no spaces.
CASE_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+\-]{0,63}$")
STUDY_NAME_RE = CASE_ID_RE
# Battery and air temperatures the model's data (OCV, resistance, entropic curves) are meant for, degC.
TEMPERATURE_RANGE_C = (-20.0, 80.0)
# Optional caps and scales may be switched off explicitly with this string (TOML has no null).
NONE_WORDS = ("none",)


def _f(doc: str, allowed: str, **kw) -> Any:
    """A case/spec field whose error message says what is allowed."""
    return Field(default=None, description=doc, json_schema_extra={"allowed": allowed}, **kw)


def _none_word(value: Any) -> Any:
    # "none" switches an optional cap off (a grid can then mix capped and uncapped cases).
    if isinstance(value, str) and value.strip().lower() in NONE_WORDS:
        return None
    return value


def _case_field(info: ConditionInfo, annotation: Any) -> tuple[Any, Any]:
    """The pydantic field of one condition, from its declaration in LapConditions."""
    limits: dict[str, float] = {}
    if info.low is not None:
        limits["gt" if info.low_open else "ge"] = info.low
    if info.high is not None:
        limits["le"] = info.high
    return (annotation | None, _f(info.doc, info.allowed, **limits))


_CASE_FIELD_DEFS: dict[str, Any] = {
    "power_mode": (Literal["race", "attack", "qualifying"] | None,
                   _f(CONDITION_INFO["power_mode"].doc, CONDITION_INFO["power_mode"].allowed)),
    **{name: _case_field(CONDITION_INFO[name], float) for name in CONDITION_FIELDS},
    "car": (str | None, _f("shipped car name or car file for this case (default: the study's car)",
                           "a shipped car name or a path to a car .toml file", min_length=1)),
}
_NONE_WORD_FIELDS = tuple(n for n, i in CONDITION_INFO.items() if i.none_word)


def _allow_none_word(cls, value: Any) -> Any:
    return _none_word(value)


#: The fields a case (or [defaults], or a [grid] entry) may set; None: not given here.  Derived from
#: LapConditions (the one declaration of the conditions) plus the case's car.
CaseFields = create_model(
    "CaseFields", __base__=StrictModel, __doc__="The fields a case (or [defaults], or a [grid] entry) may set.",
    __validators__={"allow_none_word": field_validator(*_NONE_WORD_FIELDS, mode="before")(_allow_none_word)},
    **_CASE_FIELD_DEFS)

CASE_FIELDS: tuple[str, ...] = tuple(CaseFields.model_fields)
# Defaults of the fields a case need not give, from LapConditions (t_batt0_c: the ambient; cooling_scale:
# the car's; power_mode: race unless power_limit_kw is given).
CASE_DEFAULTS: dict[str, Any] = {"power_mode": "race", **{f.name: f.default for f in dataclasses.fields(LapConditions)
                                                          if f.name not in ("power_mode", "power_limit_kw")}}
# Readable prefixes of generated (grid) case ids: e1.4, soc0.5_e1.6, qualifying_ta35.
GRID_ID_PREFIX = {**{n: i.grid_prefix for n, i in CONDITION_INFO.items()}, "car": ""}


class CaseSpec(CaseFields):
    id: str = Field(description="case id (HDF5 group name)", json_schema_extra={
        "allowed": "1-64 letters, digits, '_', '.', '+', '-', starting with a letter or digit"})

    @field_validator("id")
    @classmethod
    def _id_shape(cls, value: str) -> str:
        if not CASE_ID_RE.match(value):
            raise ValueError("not a valid case id")
        return value


class MeshSpec(StrictModel):
    intervals: int | None = _f("mesh intervals over the lap (default: Mesh() of fe_strategy.ocp.mesh)",
                               "a whole number in [8, 20000]", ge=8, le=20000)
    degree: int | None = _f("collocation degree per interval (default: Mesh())", "a whole number in [1, 9]",
                            ge=1, le=9)


class PhaseSpec(StrictModel):
    s_start_m: float = Field(description="phase start along the centreline, m", ge=0,
                             json_schema_extra={"allowed": "a distance >= 0 m, below s_end_m"})
    s_end_m: float = Field(description="phase end, m", gt=0,
                           json_schema_extra={"allowed": "a distance > s_start_m, at most the lap length"})
    power_limit_kw: float | None = _f("RESS power limit in the phase, kW", "a number in (0, 1000] kW", gt=0, le=1000)
    power_mode: Literal["race", "attack", "qualifying"] | None = _f("power mode in the phase",
                                                                    "race, attack or qualifying")
    n_min_m: float | None = _f("lowest lateral offset in the phase (n > 0 left), m", "a number in [-50, 50] m",
                               ge=-50, le=50)
    n_max_m: float | None = _f("highest lateral offset in the phase, m", "a number in [-50, 50] m", ge=-50, le=50)
    speed_cap_kmh: float | None = _f("speed limit in the phase, km/h", "a number in (0, 400] km/h", gt=0, le=400)
    name: str = Field(default="", description="label", json_schema_extra={"allowed": "text"})


class StudySpec(StrictModel):
    name: str = Field(description="study name (default output results/<name>.h5)", json_schema_extra={
        "allowed": "1-64 letters, digits, '_', '.', '+', '-'"})
    description: str = Field(default="", json_schema_extra={"allowed": "text"})
    track: str = Field(min_length=1, json_schema_extra={"allowed": "a shipped circuit name or a path to a track "
                                                                   "file"})
    car: str = Field(min_length=1, json_schema_extra={"allowed": "a shipped car name or a path to a car .toml"})
    mesh: MeshSpec = Field(default_factory=MeshSpec, json_schema_extra={"allowed": "a table [mesh]"})
    defaults: CaseFields = Field(default_factory=CaseFields, json_schema_extra={"allowed": "a table [defaults]"})
    cases: list[CaseSpec] = Field(default_factory=list, json_schema_extra={"allowed": "an array of tables "
                                                                                      "[[cases]]"})
    grid: dict[str, list[Any]] = Field(default_factory=dict, json_schema_extra={
        "allowed": "a table [grid] of case field = [values]"})
    phases: list[PhaseSpec] = Field(default_factory=list, json_schema_extra={"allowed": "an array of tables "
                                                                                        "[[phases]]"})
    car_overrides: dict[str, float] = Field(default_factory=dict, json_schema_extra={
        "allowed": "a table [car_overrides] of car parameter = number"})

    @field_validator("name")
    @classmethod
    def _name_shape(cls, value: str) -> str:
        if not STUDY_NAME_RE.match(value):
            raise ValueError("not a valid study name")
        return value


# ---------------------------------------------------------------------------------------------------------
# Reading and validating


def load_study(path: str | Path, require_cases: bool = True) -> StudySpec:
    """Read and validate a study TOML file (UserError, one line, on any problem).

    ``require_cases=False``: a study of [defaults] alone is fine (a sweep makes the cases)."""
    data = read_toml_file(path, "study", SpecError)
    path = Path(path)
    return parse_study(data, path, require_cases)


def parse_study(data: dict, path: str | Path = "<study>", require_cases: bool = True) -> StudySpec:
    """Validate a study given as a dict (the parsed TOML)."""
    data = dict(data)
    if "name" not in data and isinstance(path, Path):
        data["name"] = path.stem
    try:
        spec = StudySpec.model_validate(data)
    except ValidationError as exc:
        loc = exc.errors()[0]["loc"]
        if len(loc) >= 2 and loc[0] in ("cases", "phases") and isinstance(loc[1], int):
            where = f"{loc[0]}[{loc[1]}]"
            try:
                label = data[loc[0]][loc[1]]["id" if loc[0] == "cases" else "name"]
                where += f" ({'id' if loc[0] == 'cases' else 'name'} {label!r})" if len(loc) > 2 and \
                    loc[2] not in ("id", "name") else ""
            except (KeyError, IndexError, TypeError):
                pass
            raise validation_error(path, exc, StudySpec, where, loc_start=2) from None
        raise validation_error(path, exc, StudySpec) from None
    _check_grid(spec, path)
    for i, ph in enumerate(spec.phases):
        where = f"{path}: phases[{i}]" + (f" ({ph.name!r})" if ph.name else "")
        if ph.s_end_m <= ph.s_start_m:
            raise SpecError(f"{where}: s_end_m = {ph.s_end_m:g} is not after s_start_m = {ph.s_start_m:g}; a phase "
                            "needs s_start_m < s_end_m")
        if ph.power_limit_kw is not None and ph.power_mode is not None:
            raise SpecError(f"{where}: power_limit_kw and power_mode both given; give one of them")
        if ph.n_min_m is not None and ph.n_max_m is not None and ph.n_min_m >= ph.n_max_m:
            raise SpecError(f"{where}: n_min_m = {ph.n_min_m:g} is not below n_max_m = {ph.n_max_m:g}")
    for table, fields in (("defaults", spec.defaults), *((f"cases[{i}] (id {c.id!r})", c)
                                                          for i, c in enumerate(spec.cases))):
        if fields.power_mode is not None and fields.power_limit_kw is not None:
            raise SpecError(f"{path}: {table}: power_mode and power_limit_kw both given; give one of them "
                            "(power_limit_kw overrides the car's power modes)")
    if require_cases and not spec.cases and not spec.grid:
        raise SpecError(f"{path}: no cases; give [[cases]] tables and/or a [grid] table")
    expand_cases(spec, path)  # duplicate and invalid generated ids
    return spec


def _check_grid(spec: StudySpec, path) -> None:
    for key, values in spec.grid.items():
        if key not in CASE_FIELDS:
            raise SpecError(f"{path}: grid.{key}: unknown case field; allowed: {', '.join(CASE_FIELDS)}")
        if not values:
            raise SpecError(f"{path}: grid.{key}: empty list; give one or more values")
        for j, value in enumerate(values):
            try:
                CaseFields.model_validate({key: value})
            except ValidationError as exc:
                raise validation_error(path, exc, CaseFields, f"grid.{key}[{j}]", loc_start=1) from None
    if "power_mode" in spec.grid and "power_limit_kw" in spec.grid:
        raise SpecError(f"{path}: grid: power_mode and power_limit_kw both given; give one of them")


def grid_value_text(key: str, value: Any) -> str:
    """One value in a generated case id: ``none``, a number in short form, a car file's name; no characters
    a case id cannot hold."""
    if value is None or (isinstance(value, str) and value.strip().lower() in NONE_WORDS):
        return "none"
    if isinstance(value, float | int) and not isinstance(value, bool):
        return f"{float(value):.10g}"
    text = str(value)
    if key == "car":
        text = Path(text).stem  # a path to a car file: its name
    return re.sub(r"[^A-Za-z0-9_.+\-]", "-", text)


def grid_case_id(combination: dict[str, Any]) -> str:
    """A readable id for a grid case: field prefix + value, joined by '_' (e.g. ``e1.4``, ``soc0.5_e1.6``)."""
    return "_".join(GRID_ID_PREFIX.get(k, k) + grid_value_text(k, v) for k, v in combination.items())


def expand_cases(spec: StudySpec, path: str | Path = "<study>") -> list[tuple[str, dict[str, Any]]]:
    """(case id, the fields given for it: [defaults] merged with the case or grid combination), in order:
    the [[cases]] first, then the grid combinations (first grid key varies slowest)."""
    defaults = spec.defaults.model_dump(exclude_unset=True)
    out: list[tuple[str, dict[str, Any]]] = []
    for case in spec.cases:
        own = case.model_dump(exclude_unset=True)
        own.pop("id", None)
        out.append((case.id, merge_case_fields(defaults, own)))
    if spec.grid:
        keys = list(spec.grid)
        for values in itertools.product(*(spec.grid[k] for k in keys)):
            combo = dict(zip(keys, values, strict=True))
            case_id = grid_case_id(combo)
            if not CASE_ID_RE.match(case_id):
                raise SpecError(f"{path}: grid: generated case id {case_id!r} is not a valid id (1-64 letters, "
                                "digits, '_', '.', '+', '-'); use fewer grid fields or [[cases]] with ids")
            own = CaseFields.model_validate(combo).model_dump(exclude_unset=True)
            out.append((case_id, merge_case_fields(defaults, own)))
    seen: dict[str, int] = {}
    for i, (case_id, _) in enumerate(out):
        if case_id in seen:
            raise SpecError(f"{path}: case id {case_id!r} appears twice (cases {seen[case_id] + 1} and {i + 1}, "
                            "counting grid cases after [[cases]]); case ids must be unique")
        seen[case_id] = i
    return out


# ---------------------------------------------------------------------------------------------------------
# Resolving: track, car, mesh, phases and LapConditions


@dataclass(frozen=True)
class ResolvedCase:
    """One case ready to solve."""

    case_id: str
    index: int
    fields: dict[str, Any]          # every case field, resolved (power_limit_kw, t_batt0_c, cooling_scale, car)
    conditions: LapConditions       # resolved with the case's car
    car: Car                        # overrides applied
    car_ref: str                    # what the car was loaded from (name or resolved path)
    phases: tuple[Phase, ...] = ()  # power modes resolved with this car
    car_overrides: dict | None = None   # this case's car overrides when not the study's (sweeps of car.*)


@dataclass
class ResolvedStudy:
    spec: StudySpec
    path: Path | None
    track: Track
    track_ref: str                  # shipped name or resolved path
    mesh: Mesh
    cases: list[ResolvedCase] = field(default_factory=list)
    mesh_intervals_override: int | None = None   # --mesh-intervals, if given

    @property
    def name(self) -> str:
        return self.spec.name

    def case(self, case_id: str) -> ResolvedCase:
        for c in self.cases:
            if c.case_id == case_id:
                return c
        raise KeyError(case_id)


def _load_car(ref: str, overrides: dict[str, float], path, where: str):
    try:
        car = load_car(ref)
    except UserError as exc:
        raise SpecError(f"{path}: {where}: {exc}") from None
    if overrides:
        for name in overrides:
            try:
                car.value(name)
            except KeyError as exc:
                problem = exc.args[0] if exc.args and exc.args[0] != name else "unknown car parameter"
                raise SpecError(f"{path}: car_overrides.{name}: {problem}; allowed: a parameter name of `fe-strategy "
                                "car info` (e.g. mass_kg, or tyre_rear.mu_x_max1 where a name is in two tables)"
                                ) from None
        try:
            car = car.with_overrides(overrides, source=f"study {path} [car_overrides]")
        except UserError as exc:
            raise SpecError(f"{path}: car_overrides: {exc}") from None
    return car


def resolve_study(spec: StudySpec, path: str | Path | None = None, mesh_intervals: int | None = None) -> ResolvedStudy:
    """Load the track and car(s), build the mesh, expand the cases into LapConditions."""
    path = Path(path) if path is not None else None
    shown = path if path is not None else "<study>"
    base = path.parent if path is not None else None
    track_ref = resolve_ref(spec.track, base)
    try:
        track = load_track(track_ref)
    except UserError as exc:
        raise SpecError(f"{shown}: track: {exc}") from None

    mesh_kw = spec.mesh.model_dump(exclude_none=True)
    if mesh_intervals is not None:
        if isinstance(mesh_intervals, bool) or not isinstance(mesh_intervals, int) or not 8 <= mesh_intervals <= 20000:
            raise OptionError("mesh_intervals",
                              f"{{option}}: {mesh_intervals!r} is not allowed; give a whole number in [8, 20000]")
        mesh_kw["intervals"] = mesh_intervals
    mesh = Mesh(**mesh_kw)  # omitted fields: the OCP's own defaults

    length = float(track.length_m)
    for i, ph in enumerate(spec.phases):
        if ph.s_end_m > length + 1e-6:
            raise SpecError(f"{shown}: phases[{i}].s_end_m = {ph.s_end_m:g}: beyond the lap; allowed: at most the "
                            f"lap length {length:.1f} m of {track.name}")

    track_s = np.linspace(0.0, length, 2000, endpoint=False)
    track_w_left, track_w_right = track.w_left(track_s), track.w_right(track_s)
    cars: dict[str, tuple[Any, str]] = {}

    def car_for(ref_text: str, where: str):
        ref = resolve_ref(ref_text, base)
        if ref not in cars:
            cars[ref] = (_load_car(ref, dict(spec.car_overrides), shown, where), ref)
        return cars[ref]

    car_for(spec.car, "car")
    resolved: list[ResolvedCase] = []
    for index, (case_id, given) in enumerate(expand_cases(spec, shown)):
        where = f"case {case_id!r}"
        car, car_ref = car_for(given.get("car") or spec.car, f"{where}: car")
        conditions = LapConditions(**{k: v for k, v in given.items() if k != "car"}).resolve(car)
        try:
            conditions.check_track(car, track_w_left, track_w_right)
        except ConditionsError as exc:
            raise SpecError(f"{shown}: {where}: {exc}") from None
        ordered = {**conditions.case_fields(), "car": car.name}
        phases = []
        for i, ph in enumerate(spec.phases):
            limit = ph.power_limit_kw
            if ph.power_mode is not None:
                limit = car.power_limit_kw(ph.power_mode)
            phases.append(Phase(s_start_m=float(ph.s_start_m), s_end_m=float(ph.s_end_m), power_limit_kw=limit,
                                n_min_m=ph.n_min_m, n_max_m=ph.n_max_m, speed_cap_kmh=ph.speed_cap_kmh,
                                name=ph.name or f"phase{i + 1}"))
        resolved.append(ResolvedCase(case_id=case_id, index=index, fields=ordered, conditions=conditions, car=car,
                                     car_ref=car_ref, phases=tuple(phases)))
    return ResolvedStudy(spec=spec, path=path, track=track, track_ref=track_ref, mesh=mesh, cases=resolved,
                         mesh_intervals_override=mesh_intervals)


def case_field_names() -> tuple[str, ...]:
    """The resolved case fields stored with every case (spec_json top level and `show --json`)."""
    return ("power_mode", *CONDITION_FIELDS, "car")
