"""The fit: weighted least squares of the observations over the free parameters, within their bounds.

Residuals are (model - observed) / sd for every fitted observation, then (p - prior) / prior_sd for every
parameter with a prior; ``scipy.optimize.least_squares`` (trust-region reflective, within the bounds)
minimises half their sum of squares.  A speed trace is one residual per point of its log (``speed_trace.py``),
each a row of the Jacobian like any scalar observation's.  The Jacobian of a lap time is the solve's own
sensitivity (``LapSolution.sensitivity``, the envelope theorem: no extra solve); every other quantity (energy,
temperature rise, sector times, the speeds of a trace), and a lap time whose sensitivity a solve does not
give, is a forward finite difference of warm re-solves, one per free parameter acting on the case.  Each new
point's laps start from those of the best point so far (lowest cost), each finite difference from its own
point's: the lap NLP has more than one local optimum, and a rejected trial step must not become the start of
every later solve (``evaluate.py``).
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from fe_strategy.errors import OptionError
from fe_strategy.study.calibration import stats
from fe_strategy.study.calibration.evaluate import PoolSolver, SerialSolver, SolveOutcome, SolveTask
from fe_strategy.study.calibration.evaluate import problem_factory as resolve_factory
from fe_strategy.study.calibration.held_out import solve_held_out
from fe_strategy.study.calibration.outputs import fitted_source, write_fitted_car, write_fitted_track
from fe_strategy.study.calibration.record import EvaluationRow, check_record_file, write_record
from fe_strategy.study.calibration.result import (
    CalibrationFailed,
    CalibrationResult,
    FittedParameter,
    IterationProgress,
    Residual,
    SpeedTrace,
)
from fe_strategy.study.calibration.spec import (
    TRACK_PARAMETERS,
    ResolvedCalibration,
    load_calibration,
    resolve_calibration,
)

__all__ = ["CalibrationReporter", "default_output", "run_calibration"]

#: Forward finite-difference step, as a fraction of the parameter's bound range.
FD_STEP_REL = 1e-3
#: x_scale of a parameter without a prior, as a fraction of its bound range.
X_SCALE_REL = 0.1
#: ftol, xtol and gtol of least_squares: the fit stops when the cost, the step or the gradient is this small.
FIT_TOL = 1e-8
# A fitted value this close to a bound (fraction of the range) is on it.
ON_BOUND_REL = 1e-6


class CalibrationReporter:
    """Progress callbacks of run_calibration (no-ops here; the CLI prints with rich)."""

    def begin(self, cal: ResolvedCalibration, out: Path, workers: int) -> None:
        pass

    def iteration(self, progress: IterationProgress) -> None:
        pass

    def held_out_started(self, n_cases: int) -> None:
        pass

    def end(self) -> None:
        pass


def default_output(cal: ResolvedCalibration) -> Path:
    return Path("results") / "calibration" / f"{cal.name}.h5"


class _Objective:
    """Residuals and their Jacobian at a point of the free parameters, each point solved once."""

    def __init__(self, cal: ResolvedCalibration, solver, worker_of: dict[str, int], record: Callable[[], None],
                 reporter: CalibrationReporter, t0: float):
        self.cal, self.solver, self.worker_of, self.record, self.reporter, self.t0 = (
            cal, solver, worker_of, record, reporter, t0)
        self.params = cal.parameters
        self.names = [p.name for p in self.params]
        self.cases = {c.case_id: c for c in cal.cases}
        self.priors = [(j, p) for j, p in enumerate(self.params) if p.prior_sd is not None]
        # Each case's sectors, in the order of its observations' sector index.
        self.sectors: dict[str, list[tuple[float, float]]] = {c.case_id: [] for c in cal.cases}
        # Each case's speed-trace points (m), likewise: a point's index among its case's points.
        self.speed_points: dict[str, list[float]] = {c.case_id: [] for c in cal.cases}
        self.index: dict[str, int] = {}
        for obs in [*cal.observations, *cal.held_out]:
            if obs.sector is not None:
                self.index[obs.id] = len(self.sectors[obs.case_id])
                self.sectors[obs.case_id].append(obs.sector)
            elif obs.s_m is not None:
                self.index[obs.id] = len(self.speed_points[obs.case_id])
                self.speed_points[obs.case_id].append(obs.s_m)
        self.points: dict[bytes, dict[str, SolveOutcome]] = {}
        self.tags: dict[bytes, int] = {}               # each point's tag: its lap is kept under it
        self.best: tuple[float, int] | None = None      # (cost, tag) of the best point so far
        self.jacobians: dict[bytes, np.ndarray] = {}
        self.rows: list[EvaluationRow] = []
        self.solves = 0
        self.iterations = 0

    # ---- solving ----------------------------------------------------------------------------
    def values(self, x: np.ndarray) -> dict[str, float]:
        return {n: float(v) for n, v in zip(self.names, x, strict=True)}

    def task(self, case_id: str, values: dict[str, float], keep: bool, tag: int | None = None,
             start_tag: int | None = None) -> SolveTask:
        case = self.cases[case_id]
        return SolveTask(case_id, case.car_key, case.conditions(values), tuple(self.sectors[case_id]), keep,
                         tuple(self.speed_points[case_id]), tag, start_tag)

    def run(self, batches: list[tuple[str, dict[str, float], list[SolveTask]]],
            stop_on_failure: bool = True) -> list[dict[str, SolveOutcome]]:
        """Solve batches (kind, parameter values, tasks) at once; record each as one evaluation (its cost, NaN
        here, is set by ``point``)."""
        tasks = [t for _, _, ts in batches for t in ts]
        outcomes = self.solver.run(tasks, self.worker_of)
        self.solves += len(tasks)
        out, i = [], 0
        for kind, values, ts in batches:
            got = {o.case_id: o for o in outcomes[i: i + len(ts)]}
            i += len(ts)
            out.append(got)
            self.rows.append(EvaluationRow(kind, values, got, float("nan"), time.perf_counter() - self.t0,
                                           self.observation_values(got)))
        self.record()
        failed = [(o.case_id, o.status, o.message) for o in outcomes if not o.ok]
        if failed and stop_on_failure:
            raise CalibrationFailed(list(dict.fromkeys(failed)), None, self.solves)
        return out

    def point(self, x: np.ndarray) -> dict[str, SolveOutcome]:
        key = np.asarray(x, dtype=float).tobytes()
        if key not in self.points:
            values = self.values(x)
            # Tagged by its index; started from the best point so far, so that a rejected trial step (a lap in
            # another local optimum of the NLP) does not become every later point's start.
            tag, start = len(self.tags), (self.best[1] if self.best is not None else None)
            tasks = [self.task(c.case_id, values, keep=True, tag=tag, start_tag=start) for c in self.cal.fitted_cases]
            self.points[key] = self.run([("point", values, tasks)])[0]
            self.tags[key] = tag
            cost = self.cost(x)
            if self.best is None or cost < self.best[0]:
                self.best = (cost, tag)
            self.rows[-1] = dataclasses.replace(self.rows[-1], cost=cost)
            self.record()
        return self.points[key]

    # ---- residuals ----------------------------------------------------------------------------
    def model_value(self, obs, outcomes: dict[str, SolveOutcome]) -> float:
        return outcomes[obs.case_id].quantity(obs.quantity, self.index.get(obs.id))

    def observation_values(self, outcomes: dict[str, SolveOutcome]) -> tuple[float, ...]:
        """Every observation's (fitted, then held-out) model value in these outcomes (NaN: not solved)."""
        return tuple(self.model_value(o, outcomes) if o.case_id in outcomes and outcomes[o.case_id].ok
                     else float("nan") for o in [*self.cal.observations, *self.cal.held_out])

    def residuals(self, x: np.ndarray) -> np.ndarray:
        outcomes = self.point(x)
        r = [(self.model_value(o, outcomes) - o.value) / o.sd for o in self.cal.observations]
        r += [(x[j] - p.prior) / p.prior_sd for j, p in self.priors]
        return np.array(r, dtype=float)

    def cost(self, x: np.ndarray) -> float:
        return 0.5 * float(np.sum(self.residuals(x) ** 2))

    # ---- Jacobian -----------------------------------------------------------------------------
    def _fd_step(self, j: int, x: np.ndarray) -> float:
        p = self.params[j]
        h = FD_STEP_REL * p.range
        return h if x[j] + h <= p.high else -h  # backwards at the upper bound

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        key = np.asarray(x, dtype=float).tobytes()
        if key in self.jacobians:
            return self.jacobians[key]
        outcomes = self.point(x)
        n_obs = len(self.cal.observations)
        jac = np.zeros((n_obs + len(self.priors), len(self.params)))
        fd_needed: dict[int, set[str]] = {}
        for k, obs in enumerate(self.cal.observations):
            sens = outcomes[obs.case_id].sensitivity
            for j, name in enumerate(self.names):
                if name not in self.cases[obs.case_id].applies:
                    continue  # another car's case: this parameter does not act on it
                if obs.quantity == "lap_time_s" and name in sens:
                    jac[k, j] = sens[name] * self.cases[obs.case_id].sensitivity_factor(name) / obs.sd
                else:
                    fd_needed.setdefault(j, set()).add(obs.case_id)
        if fd_needed:
            base = self.values(x)
            batches, steps = [], []
            for j, case_ids in sorted(fd_needed.items()):
                h = self._fd_step(j, x)
                values = {**base, self.names[j]: base[self.names[j]] + h}
                batches.append((f"fd:{self.names[j]}", values, [self.task(c, values, keep=False,
                                                                           start_tag=self.tags[key])
                                                                 for c in sorted(case_ids)]))
                steps.append((j, h))
            for (j, h), got in zip(steps, self.run(batches), strict=True):
                for k, obs in enumerate(self.cal.observations):
                    if obs.case_id in got:
                        moved = self.model_value(obs, got) - self.model_value(obs, outcomes)
                        jac[k, j] = moved / (h * obs.sd)
        for row, (j, p) in enumerate(self.priors):
            jac[n_obs + row, j] = 1.0 / p.prior_sd
        self.jacobians[key] = jac
        self.iterations += 1
        self.reporter.iteration(IterationProgress(self.iterations, self.cost(x), self.values(x), self.solves,
                                                  time.perf_counter() - self.t0))
        return jac


def _x_scale(cal: ResolvedCalibration) -> np.ndarray:
    return np.array([p.prior_sd if p.prior_sd is not None else X_SCALE_REL * p.range for p in cal.parameters])


def _worker_of(cal: ResolvedCalibration, workers: int) -> dict[str, int]:
    """A process per fitted case, round robin (the held-out cases are solved as a study, ``held_out``)."""
    return {c.case_id: i % workers for i, c in enumerate(cal.fitted_cases)}


def _residuals(cal: ResolvedCalibration, objective: _Objective, observations, outcomes) -> list[Residual]:
    out = []
    for obs in observations:
        o = outcomes[obs.case_id]
        model = objective.model_value(obs, outcomes) if o.ok else float("nan")
        out.append(Residual(obs.id, obs.label, obs.unit, model, obs.value, obs.sd, obs.case_id, obs.held_out,
                            obs.source, o.status, "" if o.ok else o.message, obs.s_m, obs.trace, obs.point_kind,
                            obs.point_label))
    return out


def _speed_traces(cal: ResolvedCalibration, residuals: list[Residual], outcomes: dict[str, SolveOutcome]
                  ) -> list[SpeedTrace]:
    """Each speed trace with its log and the lap at the fit (or the held-out lap), for the report's figure."""
    out = []
    for trace in cal.traces:
        o = outcomes[trace.case_id]
        points = tuple(r for r in residuals if r.trace == trace.id)
        out.append(SpeedTrace(
            trace.id, trace.case_id, trace.held_out, trace.log_path, trace.points_label, trace.sd_ms, trace.source,
            np.asarray(trace.log.s_m, dtype=float), np.asarray(trace.log.speed_ms, dtype=float),
            np.asarray(o.trace_s_m if o.ok else (), dtype=float),
            np.asarray(o.trace_speed_ms if o.ok else (), dtype=float), points))
    return out


def _bound_of(p, value: float, active: int) -> str | None:
    tol = ON_BOUND_REL * p.range
    if active < 0 or value <= p.low + tol:
        return "low"
    if active > 0 or value >= p.high - tol:
        return "high"
    return None


def _fitted_parameters(cal: ResolvedCalibration, x: np.ndarray, jac: np.ndarray, active: np.ndarray
                       ) -> tuple[list[FittedParameter], np.ndarray]:
    cov, unbounded = stats.covariance(jac)
    se = stats.standard_errors(cov, unbounded)
    corr = stats.correlation(cov)
    data_cov, data_unbounded = stats.covariance(jac[: len(cal.observations)])
    se_data = stats.standard_errors(data_cov, data_unbounded)
    names = [p.name for p in cal.parameters]
    units = [p.unit for p in cal.parameters]
    out = []
    for j, p in enumerate(cal.parameters):
        bound = _bound_of(p, float(x[j]), int(active[j]))
        ok, words = stats.verdict(j, names, units, corr, float(se_data[j]), p.prior_sd, bound,
                                  p.low if bound == "low" else p.high)
        out.append(FittedParameter(p.name, p.unit, float(x[j]), p.start, p.low, p.high, float(se[j]),
                                   float(se_data[j]), p.prior, p.prior_sd, bound, ok, words))
    return out, corr


def _solve_held_out(cal: ResolvedCalibration, objective: _Objective, x: np.ndarray,
                    fitted_outcomes: dict[str, SolveOutcome], reporter: CalibrationReporter, record_path: Path,
                    workers: int, factory: Callable[..., Any]) -> dict[str, SolveOutcome]:
    """The held-out cases at the fit, solved as a study (``held_out``), recorded as one evaluation."""
    outcomes = dict(fitted_outcomes)
    if cal.held_out_cases:
        reporter.held_out_started(len(cal.held_out_cases))
        values = objective.values(x)
        got = solve_held_out(cal, values, record_path, workers=workers, factory=factory, sectors=objective.sectors,
                             speed_points=objective.speed_points)
        outcomes.update(got)
        objective.rows.append(EvaluationRow("held_out", values, got, float("nan"), time.perf_counter() - objective.t0,
                                            objective.observation_values(outcomes)))
        objective.record()
    return outcomes


def _check_workers(workers: Any) -> int:
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise OptionError("workers", f"{{option}}: {workers!r} is not allowed; give a whole number >= 1")
    return workers


def _output_path(cal: ResolvedCalibration, given: str | None, out: Path, suffix: str) -> Path:
    if given is None:
        return out.parent / f"{cal.name}-{suffix}.toml"
    path = Path(given).expanduser()
    if not path.is_absolute() and cal.path is not None:
        path = cal.path.parent / path
    return path


def run_calibration(cal: ResolvedCalibration | str | Path, out: str | Path | None = None, *, workers: int = 1,
                    problem_factory: Callable[..., Any] | None = None, reporter: CalibrationReporter | None = None,
                    write_files: bool = True) -> CalibrationResult:
    """Fit the free parameters of a calibration to its observations; report the held-out ones at the fit.

    Writes the HDF5 record of every evaluation to ``out`` (default results/calibration/<name>.h5) as it
    goes, and at the end (``write_files``) the fitted car file and, when the width offset is free, the
    calibrated track sidecar.  A failed solve during the fit raises ``CalibrationFailed`` (the record so far
    is kept); a failed held-out solve is reported in the result's held-out residuals."""
    if not isinstance(cal, ResolvedCalibration):
        path = Path(cal)
        cal = resolve_calibration(load_calibration(path), path)
    workers = _check_workers(workers)
    out = Path(out) if out is not None else default_output(cal)
    check_record_file(out)
    reporter = reporter or CalibrationReporter()
    factory = resolve_factory(problem_factory)
    n_workers = min(workers, max(len(cal.fitted_cases), 1))
    solver = (SerialSolver(cal.track, cal.cars, cal.mesh, factory) if n_workers == 1
              else PoolSolver(n_workers, cal.track, cal.cars, cal.mesh, factory))
    t0 = time.perf_counter()
    spec_json = json.dumps(cal.spec.model_dump(), default=str)
    case_ids = [c.case_id for c in cal.cases]

    def record(result: dict | None = None) -> None:
        write_record(out, name=cal.name, spec_json=spec_json, names=[p.name for p in cal.parameters],
                     case_ids=case_ids, observation_ids=[o.id for o in [*cal.observations, *cal.held_out]],
                     rows=objective.rows, result=result)

    objective = _Objective(cal, solver, _worker_of(cal, n_workers), record, reporter, t0)
    reporter.begin(cal, out, n_workers)
    try:
        x0 = np.array([p.start for p in cal.parameters])
        bounds = (np.array([p.low for p in cal.parameters]), np.array([p.high for p in cal.parameters]))
        try:
            fit = least_squares(objective.residuals, x0, jac=lambda x: objective.jacobian(x), bounds=bounds,
                                method="trf", x_scale=_x_scale(cal), ftol=FIT_TOL, xtol=FIT_TOL, gtol=FIT_TOL,
                                max_nfev=cal.spec.max_evaluations)
        except CalibrationFailed as exc:
            raise CalibrationFailed(exc.failures, out, objective.solves) from None
        x = np.asarray(fit.x, dtype=float)
        jac = objective.jacobian(x)
        fitted_outcomes = objective.point(x)
        solver.close()  # the held-out study runs its own processes
        outcomes = _solve_held_out(cal, objective, x, fitted_outcomes, reporter, out, workers, factory)
    finally:
        solver.close()
        reporter.end()
    parameters, corr = _fitted_parameters(cal, x, jac, np.asarray(fit.active_mask))
    fitted = _residuals(cal, objective, cal.observations, outcomes)
    held_out = _residuals(cal, objective, cal.held_out, outcomes)
    result = CalibrationResult(
        name=cal.name, file_label=cal.file_label, description=cal.spec.description, track=cal.track.name,
        car=cal.car.name, mesh=(cal.mesh.intervals, cal.mesh.degree), parameters=parameters, correlation=corr,
        fitted=fitted, held_out=held_out, traces=_speed_traces(cal, [*fitted, *held_out], outcomes),
        cost=objective.cost(x),
        solves=objective.solves, evaluations=sum(r.kind == "point" for r in objective.rows),
        iterations=objective.iterations, wall_s=time.perf_counter() - t0, optimizer_message=str(fit.message),
        workers=n_workers, record_path=out, report_path=out.with_suffix(".md"))
    if fit.status == 0:
        result.notes.append(f"the fit stopped after max_evaluations = {cal.spec.max_evaluations} evaluations before "
                            "converging: the values are the last iterate, not an optimum")
    if write_files:
        _write_fitted(cal, result, out)
    record(result.to_dict())
    return result


def _write_fitted(cal: ResolvedCalibration, result: CalibrationResult, out: Path) -> None:
    source = fitted_source(cal.file_label, [o.id for o in cal.observations])
    car_values = {n: v for n, v in result.values.items() if n not in TRACK_PARAMETERS}
    if car_values:
        result.car_path = write_fitted_car(cal.car, car_values, source,
                                           _output_path(cal, cal.spec.fitted_car, out, "car"))
    if "width_offset_m" in result.values:
        path = _output_path(cal, cal.spec.fitted_track, out, "track")
        result.track_path = write_fitted_track(cal.track_ref, result.values["width_offset_m"], source, path)
        if result.track_path is None:
            result.notes.append(f"{cal.track_ref} has no sidecar TOML to copy: the fitted width offset "
                                f"{result.values['width_offset_m']:+.4g} m is in this report only")
