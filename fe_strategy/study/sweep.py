"""Sweeps: one lap solve per value of one case field or car parameter, solved by the study runner.

    sweep = build_sweep("studies/energy_sweep.toml", "energy", values=[1.2, 1.3, 1.4])
    run = run_sweep(sweep)                  # results/energy_sweep.h5 (fit_sweep adds /fits/energy)

* ``energy`` sweeps ``energy_cap_kwh``, ``thermal`` sweeps ``delta_t_cap_k``, ``param`` any case field
  (``soc0``, ``t_ambient_c``, ``t_batt0_c``, ``resistance_scale``, ...) or car parameter by dotted name
  (``car.mass_kg``, ``car.cooling_scale``, ``car.tyre_rear.mu_x_max1``).
* Every other case field comes from the study: its ``[defaults]`` merged with its one case (or the case
  named with ``case=``).  A ``[grid]`` entry for the swept field gives the default values.
* The sweep is a study of one case per value (ids as a grid's: ``e1.2``, ``dt1.5``, ``soc0.5``; car
  parameters ``mass_kg_900``), so the results file has the layout of ``solve``: ``show``, ``plot`` and a
  resumed run work on it.  Caps are solved from the least constrained down (highest cap first, an
  uncapped point before any cap), each warm-started from its solved neighbour.
* An energy sweep ends with the quartic fit of eq. 54a, stored atomically under ``/fits/energy``
  (fe_strategy.strategy.curve_store).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from fe_strategy.errors import OptionError, UserError
from fe_strategy.model.parameters import car_fields
from fe_strategy.ocp.conditions import CONDITION_INFO, LIMITS, MODEL_CONDITIONS, LapConditions
from fe_strategy.study.parallel import DaskBackend
from fe_strategy.study.reading import merge_case_fields, validation_error
from fe_strategy.study.runner import StudyRun, run_study
from fe_strategy.study.spec import (
    CASE_FIELDS,
    CaseFields,
    ResolvedStudy,
    expand_cases,
    grid_case_id,
    grid_value_text,
    load_study,
    parse_study,
    resolve_study,
)

__all__ = ["KINDS", "MAX_POINTS", "Sweep", "SweepPoint", "SweepRun", "build_sweep", "default_sweep_output",
           "parse_values", "run_sweep", "value_range"]

#: The field each kind of sweep varies (``param`` names its own).
KINDS = {"energy": "energy_cap_kwh", "thermal": "delta_t_cap_k", "param": None}
#: The option that gives the values, per kind (for messages).
VALUES_OPTION = {"energy": "--caps", "thermal": "--caps", "param": "--values"}
MAX_POINTS = 1000
CAR_PREFIX = "car."
# Fields that are caps: "none" (no cap) is the least constrained value, then the highest.
CAP_FIELDS = LIMITS
# Units of the swept conditions, shown in column heads (none for a dimensionless one).
UNITS = {name: info.unit for name, info in CONDITION_INFO.items() if info.unit != "-"}


# ---------------------------------------------------------------------------------------------------
# Values


def _number_or_word(text: str) -> Any:
    text = text.strip()
    try:
        value = float(text)
    except ValueError:
        return text
    return value


def parse_values(text: str, option: str) -> list[Any]:
    """Comma-separated values: numbers where they parse, words (``none``, ``race``) otherwise."""
    parts = [p.strip() for p in str(text).split(",")]
    if not text or not str(text).strip() or any(not p for p in parts):
        raise UserError(f"{option} {text!r}: give comma-separated values, e.g. 1.2,1.4,1.6 (an empty entry is "
                        "not allowed)")
    values = [_number_or_word(p) for p in parts]
    bad = [v for v in values if isinstance(v, float) and not math.isfinite(v)]
    if bad:
        raise UserError(f"{option} {text!r}: {bad[0]} is not a finite number")
    return values


def _float_option(text, option: str) -> float:
    try:
        value = float(str(text).strip())
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise UserError(f"{option} {text!r}: not a number; give a finite number")
    return value


def value_range(lo, hi, step) -> list[float]:
    """``lo, lo + step, ..., hi`` (``hi`` included when the steps land on it), rounded to 10 digits so that
    1.2 + 0.1 is 1.3 and the case ids read ``e1.3``."""
    lo, hi, step = _float_option(lo, "--from"), _float_option(hi, "--to"), _float_option(step, "--step")
    if step <= 0:
        raise UserError(f"--step {step:g}: must be > 0")
    if hi < lo:
        raise UserError(f"--from {lo:g} --to {hi:g}: --to is below --from; give --from LO --to HI with LO <= HI")
    count = int(math.floor((hi - lo) / step + 1e-9)) + 1
    if count > MAX_POINTS:
        raise UserError(f"--from {lo:g} --to {hi:g} --step {step:g}: {count} points; at most {MAX_POINTS}")
    return [float(f"{lo + i * step:.10g}") for i in range(count)]


def sweep_values(values: str | None, lo, hi, step, option: str) -> list[Any] | None:
    """The values of a sweep from ``--caps/--values`` or ``--from --to --step`` (None: neither given)."""
    ranged = [name for name, v in (("--from", lo), ("--to", hi), ("--step", step)) if v is not None]
    if values is not None and ranged:
        raise UserError(f"{option} and {ranged[0]} both given; give {option} V1,V2,... or --from LO --to HI "
                        "--step S")
    if ranged:
        missing = [n for n in ("--from", "--to", "--step") if n not in ranged]
        if missing:
            raise UserError(f"{', '.join(ranged)} without {', '.join(missing)}: a range needs --from LO --to HI "
                            "--step S")
        return value_range(lo, hi, step)
    if values is not None:
        return parse_values(values, option)
    return None


# ---------------------------------------------------------------------------------------------------
# Building a sweep


@dataclass(frozen=True)
class SweepPoint:
    case_id: str
    value: Any                      # the swept value (None: no cap)


@dataclass
class Sweep:
    kind: str                       # energy, thermal or param
    parameter: str                  # the case field, or car.<parameter>
    points: list[SweepPoint]        # in the order the values were given
    study: ResolvedStudy            # one case per point, indexed in solve order
    base_case: str | None           # the study case the sweep varies (None: the study's [defaults])

    @property
    def case_ids(self) -> list[str]:
        return [p.case_id for p in self.points]

    @property
    def is_car_parameter(self) -> bool:
        return self.parameter.startswith(CAR_PREFIX)

    @property
    def label(self) -> str:
        unit = UNITS.get(self.parameter)
        if self.is_car_parameter and self.points:
            try:
                unit = self.study.cases[0].car.parameters()[self._car_key()]["unit"]
            except KeyError:
                unit = None
        return f"{self.parameter} [{unit}]" if unit and unit != "-" else self.parameter

    def _car_key(self) -> str:
        car = self.study.cases[0].car
        section, name = car._locate(self.parameter[len(CAR_PREFIX):])
        return f"{section}.{name}"


def default_sweep_output(study: ResolvedStudy, kind: str, parameter: str, mesh_intervals: int | None = None) -> Path:
    """results/<study>.h5 for an energy sweep (the file `race-plan --curve` reads), results/<study>_thermal.h5
    and results/<study>_<parameter>.h5 for the others; _k<K> with --mesh-intervals K."""
    suffix = "" if kind == "energy" else "_thermal" if kind == "thermal" else f"_{parameter}"
    if mesh_intervals is not None:
        suffix += f"_k{mesh_intervals}"
    return Path("results") / f"{study.name}{suffix}.h5"


def _check_parameter(kind: str, parameter: str | None) -> str:
    if kind not in KINDS:
        raise ValueError(f"unknown sweep kind {kind!r}")
    if kind != "param":
        return KINDS[kind]
    name = (parameter or "").strip()
    if name.startswith(CAR_PREFIX) and len(name) > len(CAR_PREFIX):
        return name
    if name not in CASE_FIELDS:
        raise UserError(f"sweep param: {name!r} is not a case field or a car parameter; allowed: "
                        f"{', '.join(CASE_FIELDS)}, or car.<parameter> (e.g. car.mass_kg, car.cooling_scale; names "
                        "of `fe-strategy car info`)")
    return name


def _base_case(spec, path, parameter: str, case: str | None) -> tuple[str | None, dict[str, Any]]:
    """(id, fields) of the case the sweep varies: [defaults] merged with the study's one case (or ``case``)."""
    grid = {k: v for k, v in spec.grid.items() if k != parameter}
    bases = expand_cases(spec.model_copy(update={"grid": grid}), path)
    ids = [cid for cid, _ in bases]
    if case is not None:
        for cid, fields_ in bases:
            if cid == case:
                return cid, fields_
        raise OptionError("case", f"{{option}} {case!r}: not a case of {path}; its cases: {', '.join(ids) or '(none)'}")
    if len(bases) > 1:
        shown = ", ".join(ids[:8]) + (", ..." if len(ids) > 8 else "")
        raise UserError(f"{path}: {len(bases)} cases ({shown}); a sweep varies one case: choose it with --case ID")
    if bases:
        return bases[0]
    return None, spec.defaults.model_dump(exclude_unset=True)


def _validated_case_value(parameter: str, value: Any, j: int, option: str) -> Any:
    try:
        checked = CaseFields.model_validate({parameter: value})
    except ValidationError as exc:
        raise validation_error(option, exc, CaseFields, f"{parameter}[{j}]", loc_start=1) from None
    return getattr(checked, parameter)


def _case_id(parameter: str, value: Any) -> str:
    if parameter.startswith(CAR_PREFIX):
        return f"{parameter[len(CAR_PREFIX):]}_{grid_value_text(parameter, value)}"
    return grid_case_id({parameter: value})


def _solve_order(parameter: str, values: list[Any]) -> list[int]:
    """Positions of ``values`` in the order to solve them: caps from the least constrained (none, then the
    highest) down; anything else as given."""
    if parameter not in CAP_FIELDS:
        return list(range(len(values)))
    return sorted(range(len(values)), key=lambda i: (values[i] is not None, -(values[i] or 0.0), i))


def build_sweep(study_path: str | Path, kind: str, parameter: str | None = None, values: list[Any] | None = None,
                *, case: str | None = None, mesh_intervals: int | None = None, uncapped: bool = False) -> Sweep:
    """The sweep as a resolved study of one case per value (UserError, one line, on bad input)."""
    path = Path(study_path)
    parameter = _check_parameter(kind, parameter)
    option = VALUES_OPTION[kind]
    spec = load_study(path, require_cases=False)
    base_id, base = _base_case(spec, path, parameter, case)
    if values is None:
        if parameter not in spec.grid:
            raise UserError(f"{path}: no values to sweep: give {option} V1,V2,... or --from LO --to HI --step S "
                            f"(or a [grid] {parameter} = [...] in the study)")
        values = list(spec.grid[parameter])
    values = list(values)
    if kind == "energy" and uncapped:
        values = [v for v in values if not (isinstance(v, str) and v.strip().lower() == "none")] + ["none"]
    if not values:
        raise UserError(f"{option}: no values; give one or more")
    if len(values) > MAX_POINTS:
        raise UserError(f"{option}: {len(values)} values; at most {MAX_POINTS}")
    if parameter.startswith(CAR_PREFIX):
        checked = _car_values(parameter, values, option)
    else:
        checked = [_validated_case_value(parameter, v, j, option) for j, v in enumerate(values)]
    ids = [_case_id(parameter, v) for v in checked]
    seen: dict[str, int] = {}
    for j, cid in enumerate(ids):
        if cid in seen:
            raise UserError(f"{option}: {values[j]!r} is given twice (as values {seen[cid] + 1} and {j + 1}); give "
                            "each value once")
        seen[cid] = j
    if parameter.startswith(CAR_PREFIX):
        study = _car_sweep(spec, path, parameter, checked, base_id, base, mesh_intervals, option)
    else:
        study = _field_sweep(spec, path, parameter, checked, base, mesh_intervals)
    points = [SweepPoint(cid, v) for cid, v in zip(ids, checked, strict=True)]
    return Sweep(kind, parameter, points, study, base_id)


def _field_sweep(spec, path, parameter, values, base, mesh_intervals) -> ResolvedStudy:
    cases = []
    for pos in _solve_order(parameter, values):
        own = {parameter: values[pos]}
        cases.append({"id": _case_id(parameter, values[pos]), **merge_case_fields(base, own)})
    data = spec.model_dump(exclude_unset=True)
    data.update(cases=cases, grid={}, defaults={})
    return resolve_study(parse_study(data, path), path, mesh_intervals)


def _car_values(parameter, values, option) -> list[float]:
    for j, v in enumerate(values):
        if not isinstance(v, float):
            raise UserError(f"{option}: {parameter}[{j}] = {v!r}: not a number; car parameters are numbers")
    return list(values)


def _car_sweep(spec, path, parameter, numbers, base_id, base, mesh_intervals, option) -> ResolvedStudy:
    name = parameter[len(CAR_PREFIX):]
    one = {"id": base_id or "base", **base}
    data = spec.model_dump(exclude_unset=True)
    data.update(cases=[one], grid={}, defaults={})
    base_study = resolve_study(parse_study(data, path), path, mesh_intervals)
    car = base_study.cases[0].car
    try:
        section, field_ = car._locate(name)
    except KeyError as exc:
        problem = exc.args[0] if exc.args and exc.args[0] != name else "unknown car parameter"
        raise UserError(f"sweep param {parameter}: {problem}; allowed: car.<name> with a name of `fe-strategy car "
                        "info` (e.g. car.mass_kg, car.cooling_scale, car.tyre_rear.mu_x_max1)") from None
    for condition in MODEL_CONDITIONS:   # a case field that replaces this car value would hide the sweep
        replaces = getattr(LapConditions(), condition) is None   # mu_scale multiplies the car's values instead
        if replaces and base.get(condition) is not None and f"{section}.{field_}" in car_fields(car, condition):
            raise UserError(f"sweep param {parameter}: the study sets the case field {condition} = "
                            f"{base[condition]:g}, which replaces the car's; sweep {condition} instead, or drop "
                            "it from the study")
    cases = []
    for index, pos in enumerate(_solve_order(parameter, numbers)):
        overrides = {**spec.car_overrides, name: numbers[pos]}
        data_v = {**data, "car_overrides": overrides,
                  "cases": [{"id": _case_id(parameter, numbers[pos]), **base}]}
        try:
            resolved = resolve_study(parse_study(data_v, path), path, mesh_intervals)
        except UserError as exc:
            raise UserError(f"{option}: {parameter} = {numbers[pos]:g}: {exc}") from None
        cases.append(dataclasses.replace(resolved.cases[0], index=index, car_overrides=overrides))
    return dataclasses.replace(base_study, cases=cases)


# ---------------------------------------------------------------------------------------------------
# Running


@dataclass
class SweepRun:
    sweep: Sweep
    run: StudyRun
    summaries: dict[str, Any] = field(default_factory=dict)   # case id -> CaseSummary
    fit: Any = None                             # set by strategy.curve_store.fit_sweep (energy sweeps)
    fit_error: str | None = None                # why there is no fit

    @property
    def path(self) -> Path:
        return self.run.path

    @property
    def failed(self):
        return self.run.failed


def run_sweep(sweep: Sweep, out: str | Path | None = None, *, force: bool = False, workers: int | None = None,
              scheduler: str | None = None, reporter=None, problem_factory: Callable[..., Any] | None = None,
              backend=None) -> SweepRun:
    """Solve the sweep's points that ``out`` does not hold yet (the energy curve is fitted on top of it:
    ``fe_strategy.strategy.curve_store.fit_sweep``).

    ``workers``: chains run at once (default 1; with ``scheduler``, the cluster's worker threads).
    """

    study = sweep.study
    out = Path(out) if out is not None else default_sweep_output(study, sweep.kind, sweep.parameter,
                                                                 study.mesh_intervals_override)
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise OptionError("workers", f"{{option}}: {workers!r} is not allowed; give a whole number >= 1")
    owned = None
    if scheduler is not None and backend is None:
        from fe_strategy.study import store as results

        results.check_results_file(out, must_exist=False)  # a foreign file: stop before connecting
        backend = owned = DaskBackend(scheduler)
        backend.connect()
        workers = workers or backend.workers
    try:
        run = run_study(study, out, force=force, workers=workers or 1, reporter=reporter,
                        problem_factory=problem_factory, backend=backend)
    finally:
        if owned is not None:
            owned.close()
    return SweepRun(sweep, run, {s.case_id: s for s in run.summaries})

