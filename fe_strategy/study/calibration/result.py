"""What a calibration returns: the fitted values with their standard errors and verdicts, the correlations,
every residual of the fitted and the held-out observations, and the solves and time it took."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["CalibrationFailed", "CalibrationResult", "FittedParameter", "IterationProgress", "Residual"]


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
                "source": self.source, "status": self.status, "message": self.message}


def _num(value: float) -> float | None:
    return float(value) if value is not None and math.isfinite(value) else None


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

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.parameters]

    @property
    def values(self) -> dict[str, float]:
        return {p.name: p.value for p in self.parameters}

    @property
    def failed_held_out(self) -> list[Residual]:
        return [r for r in self.held_out if not r.ok]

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
