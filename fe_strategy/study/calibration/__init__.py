"""`fe-strategy calibrate`: fit uncertain model parameters to known laps and report how firmly they are pinned.

    result = run_calibration("studies/calibration/my_laps.toml", workers=2)
    result.parameter("mass_kg").value, result.parameter("mass_kg").se, result.parameter("mass_kg").verdict

``spec`` reads the calibration file, ``evaluate`` solves its cases (one LapProblem per car, warm from each
case's last iterate, in N processes with ``workers``), ``fit`` runs the weighted least squares and
``stats`` the standard errors, correlations and identifiability verdicts; ``record`` writes the HDF5 record
of every evaluation and ``outputs`` the fitted car file and track sidecar.  The method and its limits are
in docs/correlation.md; the file format in README.md ("Calibration").
"""

from fe_strategy.study.calibration.fit import CalibrationReporter, default_output, run_calibration
from fe_strategy.study.calibration.record import read_record
from fe_strategy.study.calibration.result import (
    CalibrationFailed,
    CalibrationResult,
    FittedParameter,
    IterationProgress,
    Residual,
)
from fe_strategy.study.calibration.spec import (
    FREE_PARAMETERS,
    QUANTITIES,
    ResolvedCalibration,
    load_calibration,
    parse_calibration,
    resolve_calibration,
)

__all__ = [
    "FREE_PARAMETERS", "QUANTITIES", "CalibrationFailed", "CalibrationReporter", "CalibrationResult",
    "FittedParameter", "IterationProgress", "Residual", "ResolvedCalibration", "default_output",
    "load_calibration", "parse_calibration", "read_record", "resolve_calibration", "run_calibration",
]
