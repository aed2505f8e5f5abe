"""What a calibration returns: the fitted values with their standard errors and verdicts, the correlations,
every residual of the fitted and the held-out observations, and the solves and time it took.

A speed trace is one ``Residual`` per point (id ``<trace id>@<s_m>``, ``trace`` its observation's id) and one
``SpeedTrace`` (the log and the lap at the fit, for the figure); ``grouped`` folds a list of residuals into
one ``TraceSummary`` per trace for the tables."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["CalibrationFailed", "CalibrationResult", "FittedParameter", "IterationProgress", "Residual", "SpeedTrace",
           "TraceSummary", "grouped"]


@dataclass(frozen=True)
class FittedParameter:
    name: str
    unit: str
    value: float
    start: float
    low: float
    high: float
    se: float                      # standard error of the fit (observations and prior), inf: not bounded
    se_data: float                 # from the observations alone (inf: they do not pin it down)
    prior: float | None
    prior_sd: float | None
    bound: str | None              # "low" or "high" when the fit ended on that bound
    identifiable: bool
    verdict: str                   # plain words


@dataclass(frozen=True)
class Residual:
    id: str
    quantity: str                  # with the sector for a sector time
    unit: str
    model: float                   # NaN when the case's solve failed
    observed: float
    sd: float
    case_id: str
    held_out: bool = False
    source: str = ""
    status: str = "optimal"
    message: str = ""
    s_m: float | None = None       # a speed trace's point: where on the centreline, m
    trace: str | None = None       # ... the id of its speed-trace observation
    point_kind: str = ""           # ... "corner minimum", "top speed" or "" (a regular spacing)
    point_label: str = ""          # ... "T4", "T3-T4" or ""

    @property
    def ok(self) -> bool:
        return math.isfinite(self.model)

    @property
    def residual_sd(self) -> float:
        """(model - observed) / sd."""
        return (self.model - self.observed) / self.sd

    @property
    def residual_pct(self) -> float:
        """(model - observed) / observed, %."""
        return 100.0 * (self.model - self.observed) / self.observed if self.observed else float("nan")

    def to_dict(self) -> dict:
        return {"id": self.id, "quantity": self.quantity, "unit": self.unit, "model": _num(self.model),
                "observed": self.observed, "sd": self.sd, "residual_sd": _num(self.residual_sd),
                "residual_pct": _num(self.residual_pct), "case_id": self.case_id, "held_out": self.held_out,
                "source": self.source, "status": self.status, "message": self.message,
                **({"s_m": self.s_m, "trace": self.trace, "point_kind": self.point_kind,
                    "point_label": self.point_label} if self.trace is not None else {})}


def _num(value: float) -> float | None:
    return float(value) if value is not None and math.isfinite(value) else None


def _rms(values) -> float:
    return float(np.sqrt(np.mean(np.square(values)))) if len(values) else float("nan")


@dataclass(frozen=True)
class TraceSummary:
    """A speed trace's residuals folded into one row: how many points, and their RMS and mean."""

    id: str
    case_id: str
    unit: str
    sd: float
    source: str
    points: tuple[Residual, ...]

    @property
    def ok(self) -> bool:
        return all(r.ok for r in self.points)

    @property
    def status(self) -> str:
        return next((r.status for r in self.points if not r.ok), "optimal")

    @property
    def message(self) -> str:
        return next((r.message for r in self.points if not r.ok), "")

    def rms(self, kind: str | None = None) -> float:
        """RMS of model - observed over the points (of one kind), in the unit."""
        return _rms([r.model - r.observed for r in self.points if kind is None or r.point_kind == kind])

    def rms_sd(self) -> float:
        return _rms([r.residual_sd for r in self.points])

    def mean(self, kind: str | None = None) -> float:
        values = [r.model - r.observed for r in self.points if kind is None or r.point_kind == kind]
        return float(np.mean(values)) if values else float("nan")

    @property
    def kinds(self) -> list[str]:
        return list(dict.fromkeys(r.point_kind for r in self.points if r.point_kind))


def grouped(residuals) -> list[Residual | TraceSummary]:
    """The residuals with each speed trace's points folded into one TraceSummary, in first-appearance order."""
    out: list[Residual | TraceSummary] = []
    traces: dict[str, list[Residual]] = {}
    for r in residuals:
        if r.trace is None:
            out.append(r)
        elif r.trace not in traces:
            traces[r.trace] = [r]
            out.append(r.trace)               # placeholder, filled below
        else:
            traces[r.trace].append(r)
    return [TraceSummary(x, traces[x][0].case_id, traces[x][0].unit, traces[x][0].sd, traces[x][0].source,
                         tuple(traces[x])) if isinstance(x, str) else x for x in out]


@dataclass(frozen=True)
class SpeedTrace:
    """A speed-trace observation at the fit: its log on the centreline and the model's lap (m, m/s)."""

    id: str
    case_id: str
    held_out: bool
    log_path: Path
    points_label: str                  # "corner minima and top speeds" or "every 50 m"
    sd_ms: float
    source: str
    log_s_m: np.ndarray
    log_speed_ms: np.ndarray
    model_s_m: np.ndarray              # the lap at the fitted values (empty: its solve failed)
    model_speed_ms: np.ndarray
    points: tuple[Residual, ...]       # its residuals, by increasing s

    @property
    def summary(self) -> TraceSummary:
        return TraceSummary(self.id, self.case_id, "m/s", self.sd_ms, self.source, self.points)

    def to_dict(self) -> dict:
        summary = self.summary
        return {"id": self.id, "case_id": self.case_id, "held_out": self.held_out, "log": str(self.log_path),
                "points": self.points_label, "n_points": len(self.points), "sd": self.sd_ms,
                "rms_ms": _num(summary.rms()), "rms_sd": _num(summary.rms_sd()), "mean_ms": _num(summary.mean())}


@dataclass(frozen=True)
class IterationProgress:
    """One line of progress: after each iteration of the least-squares fit."""

    iteration: int
    cost: float                    # 0.5 * sum of squared residuals (in sd), scipy's convention
    values: dict[str, float]
    solves: int
    elapsed_s: float


@dataclass
class CalibrationResult:
    name: str
    file_label: str                # the calibration file's name
    description: str
    track: str
    car: str
    mesh: tuple[int, int]          # intervals, degree
    parameters: list[FittedParameter]
    correlation: np.ndarray        # of the fit's covariance (observations and priors)
    fitted: list[Residual]
    held_out: list[Residual]
    cost: float
    solves: int
    evaluations: int               # residual evaluations (each solves every fitted case)
    iterations: int
    wall_s: float
    optimizer_message: str
    workers: int = 1
    record_path: Path | None = None
    car_path: Path | None = None
    track_path: Path | None = None
    report_path: Path | None = None
    notes: list[str] = field(default_factory=list)
    traces: list[SpeedTrace] = field(default_factory=list)   # the speed-trace observations, fitted and held out

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.parameters]

    @property
    def values(self) -> dict[str, float]:
        return {p.name: p.value for p in self.parameters}

    @property
    def failed_held_out(self) -> list[Residual]:
        return [r for r in self.held_out if not r.ok]

    def trace(self, trace_id: str) -> SpeedTrace:
        for tr in self.traces:
            if tr.id == trace_id:
                return tr
        raise KeyError(trace_id)

    def parameter(self, name: str) -> FittedParameter:
        for p in self.parameters:
            if p.name == name:
                return p
        raise KeyError(name)

    def to_dict(self) -> dict:
        return {
            "name": self.name, "file": self.file_label, "track": self.track, "car": self.car,
            "mesh": {"intervals": self.mesh[0], "degree": self.mesh[1]},
            "parameters": [{"name": p.name, "unit": p.unit, "value": p.value, "se": _num(p.se),
                            "se_data": _num(p.se_data), "start": p.start, "low": p.low, "high": p.high,
                            "prior": p.prior, "prior_sd": p.prior_sd, "bound": p.bound,
                            "identifiable": p.identifiable, "verdict": p.verdict} for p in self.parameters],
            "correlation": [[_num(v) for v in row] for row in np.asarray(self.correlation)],
            "fitted": [r.to_dict() for r in self.fitted], "held_out": [r.to_dict() for r in self.held_out],
            "cost": self.cost, "solves": self.solves, "evaluations": self.evaluations,
            "iterations": self.iterations, "wall_s": self.wall_s, "workers": self.workers,
            "optimizer_message": self.optimizer_message, "notes": list(self.notes),
            "record": str(self.record_path) if self.record_path else None,
            "fitted_car": str(self.car_path) if self.car_path else None,
            "fitted_track": str(self.track_path) if self.track_path else None,
            "speed_traces": [tr.to_dict() for tr in self.traces],
        }


class CalibrationFailed(Exception):
    """Solves failed during the fit: the calibration stops (exit code 1), the record so far is kept.

    ``failures``: (case id, status, message) of every case that failed in the last batch of solves."""

    exit_code = 1

    def __init__(self, failures: list[tuple[str, str, str]], record_path: Path | None, solves: int):
        self.failures, self.record_path, self.solves = list(failures), record_path, solves
        self.case_id, self.status, self.message = self.failures[0]
        cases = "; ".join(f"case {cid} {status}: {message}" for cid, status, message in self.failures)
        super().__init__(f"{cases}; the calibration stopped after {solves} solves (record of every evaluation so "
                         f"far: {record_path})")
