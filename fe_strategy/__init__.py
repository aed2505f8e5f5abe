"""fe-strategy: Formula E race-strategy study runner.

Minimum-lap-time optimal control of a 7-DOF Formula E car with RESS power, energy-per-lap and
battery-temperature limits (the paper in ``../shared/paper/fe-energy-thermal-ocp.md``), and race
planning on top of it.  The curated API (README, "Python API")::

    import fe_strategy as fe
    lap = fe.Lap(fe.load_track("marrakesh"), fe.load_car("gen2"))
    sol = lap.solve(fe.Conditions(power_mode="race", energy_cap_kwh=1.6))

Names load on first use, so ``import fe_strategy`` stays light and the console entry point can set
the process's thread variables before a numerical library loads.  An unknown name is an
AttributeError as usual.
"""

from __future__ import annotations

import importlib

from fe_strategy.version import __version__

# Public name -> module that defines it (or (module, name there)).
_API: dict[str, str | tuple[str, str]] = {
    "Lap": "fe_strategy.api",
    "SweepResult": "fe_strategy.api",
    "Conditions": ("fe_strategy.ocp.conditions", "LapConditions"),
    "LapConditions": "fe_strategy.ocp.conditions",
    "Phase": "fe_strategy.ocp.conditions",
    "Mesh": "fe_strategy.ocp.mesh",
    "SolverOptions": "fe_strategy.ocp.ipopt",
    "LapProblem": "fe_strategy.ocp.problem",
    "LapSolution": "fe_strategy.ocp.solution",
    "load_track": "fe_strategy.data.track",
    "shipped_tracks": "fe_strategy.data.track",
    "Track": "fe_strategy.data.track",
    "load_car": "fe_strategy.data.cars",
    "shipped_cars": "fe_strategy.data.cars",
    "Car": "fe_strategy.data.cars",
    "load_study": "fe_strategy.study.spec",
    "run_study": "fe_strategy.study.runner",
    "load_calibration": "fe_strategy.study.calibration",
    "run_calibration": "fe_strategy.study.calibration",
    "CalibrationResult": "fe_strategy.study.calibration",
    "SENSITIVITIES": "fe_strategy.ocp.sensitivity",
    "load_solution": "fe_strategy.study.store",
    "read_summaries": "fe_strategy.study.store",
    "EnergyCurve": "fe_strategy.strategy.energy_curve",
    "fit_energy_curve": "fe_strategy.strategy.energy_curve",
    "plan_race": "fe_strategy.strategy.stint_plan",
    "plan_race_with_stop": "fe_strategy.strategy.stint_plan",
    "UserError": "fe_strategy.errors",
    "SpecError": "fe_strategy.errors",
    "ConditionsError": "fe_strategy.errors",
    "OptionError": "fe_strategy.errors",
}

__all__ = ["__version__", *_API]


def __getattr__(name: str):
    if name not in _API:
        raise AttributeError(f"module 'fe_strategy' has no attribute {name!r}")
    module, attribute = _API[name] if isinstance(_API[name], tuple) else (_API[name], name)
    value = getattr(importlib.import_module(module), attribute)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
