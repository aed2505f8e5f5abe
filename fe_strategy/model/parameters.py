"""The car's correlation parameters: values a solve may change without rebuilding the model.

Each is a number the model's expressions read from the car (mass, friction level, downforce, drag,
rolling resistance, driveline efficiency, regen share, brake bias, the entropic scale and the low-SOC
resistance factor; and the battery's resistance and cooling scales, which the model takes as
arguments).  ``apply`` writes values into a copy of the car, numbers or CasADi symbols alike, so the
same physics functions build the NLP with these values as parameters; ``fitted_car`` writes fitted
numbers into a car file's own fields with their source.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from fe_strategy.data.cars import Car

_MU_FIELDS = ("mu_x_max1", "mu_x_max2", "mu_y_max1", "mu_y_max2")


@dataclass(frozen=True)
class ModelParameter:
    """One correlation parameter: how to read it from a car and write it into one."""

    name: str
    unit: str
    doc: str
    base: Callable[[Car], float]            # the car's own value
    fields: Callable[[Car, object], dict]   # {"section.field": new value} for a value (number or symbol)


def _section_copy(section, updates: dict):
    # model_copy does not validate: a CasADi symbol may stand where a float is declared.
    return section.model_copy(update=updates)


def _mu_fields(car: Car, scale) -> dict:
    return {f"{axle}.{f}": scale * getattr(getattr(car, axle), f)
            for axle in ("tyre_front", "tyre_rear") for f in _MU_FIELDS}


MODEL_PARAMETERS: tuple[ModelParameter, ...] = (
    ModelParameter("mass_kg", "kg", "total vehicle mass incl. driver, M (eq. 8-9, 37)",
                   lambda car: car.body.mass_kg, lambda car, v: {"body.mass_kg": v}),
    ModelParameter("mu_scale", "-", "factor on every peak tyre friction coefficient (Table 2, eq. 21-22)",
                   lambda car: 1.0, _mu_fields),
    ModelParameter("lift_area_m2", "m^2", "downforce area C_l A (eq. 41)",
                   lambda car: car.aero.lift_coefficient * car.aero.frontal_area_m2,
                   lambda car, v: {"aero.lift_coefficient": v / car.aero.frontal_area_m2}),
    ModelParameter("drag_area_m2", "m^2", "drag area C_d A (eq. 42)",
                   lambda car: car.aero.drag_coefficient * car.aero.frontal_area_m2,
                   lambda car, v: {"aero.drag_coefficient": v / car.aero.frontal_area_m2}),
    ModelParameter("rolling_resistance", "-", "rolling resistance force / normal load",
                   lambda car: car.aero.rolling_resistance_coeff,
                   lambda car, v: {"aero.rolling_resistance_coeff": v}),
    ModelParameter("driveline_efficiency", "-", "motor shaft power / RESS power when driving",
                   lambda car: car.driveline.powertrain_efficiency,
                   lambda car, v: {"driveline.powertrain_efficiency": v}),
    ModelParameter("regen_share", "-", "k_r: regenerative share of the brake-pedal torque on a motor axle "
                   "(eq. 34-36)", lambda car: car.driveline.regen_share,
                   lambda car, v: {"driveline.regen_share": v}),
    ModelParameter("brake_bias_front", "-", "k_b: share of the brake-pedal torque on the front wheels (eq. 28-31)",
                   lambda car: car.driveline.brake_bias_front, lambda car, v: {"driveline.brake_bias_front": v}),
    ModelParameter("entropic_scale", "-", "factor on the entropic coefficient dU/dT(SOC) (eq. 46, fig. A2)",
                   lambda car: car.battery.entropic_scale, lambda car, v: {"battery.entropic_scale": v}),
    ModelParameter("low_soc_resistance_factor", "-", "f in R(SOC) (1 + (f - 1) w(SOC)): the resistance below mid "
                   "SOC (eq. 45-46, fig. A4; model.battery.low_soc_resistance_shape)",
                   lambda car: car.battery.low_soc_resistance_factor,
                   lambda car, v: {"battery.low_soc_resistance_factor": v}),
)
BY_NAME: dict[str, ModelParameter] = {p.name: p for p in MODEL_PARAMETERS}
NAMES: tuple[str, ...] = tuple(BY_NAME)

#: The battery's scales, which the model takes as arguments rather than from the car; their car fields.
BATTERY_SCALE_FIELDS = {"resistance_scale": "battery.resistance_scale", "cooling_scale": "cooling.cooling_scale"}
#: Car values that are bounds of the NLP's variables (set per solve, never in the model's expressions).
BOUND_FIELDS = {"paddle_torque_share": "driveline.paddle_torque_share"}
#: Every car value a case condition may replace besides the model parameters, and its car field.
CAR_VALUE_FIELDS = {**BATTERY_SCALE_FIELDS, **BOUND_FIELDS}


def base_values(car: Car) -> dict[str, float]:
    """The car's value of every correlation parameter (and of the two battery scales)."""
    out = {p.name: float(p.base(car)) for p in MODEL_PARAMETERS}
    return {**out, **{name: car.value(field) for name, field in CAR_VALUE_FIELDS.items()}}


def car_fields(car: Car, name: str) -> tuple[str, ...]:
    """The car fields ("section.field") that parameter ``name`` (a model parameter or a battery scale) writes."""
    if name in CAR_VALUE_FIELDS:
        return (CAR_VALUE_FIELDS[name],)
    return tuple(BY_NAME[name].fields(car, 1.0))


def _field_updates(car: Car, values: dict) -> dict[str, object]:
    updates: dict[str, object] = {}
    for name, value in values.items():
        if name in CAR_VALUE_FIELDS:
            updates[CAR_VALUE_FIELDS[name]] = value
        elif name in BY_NAME:
            updates.update(BY_NAME[name].fields(car, value))
        else:
            raise KeyError(f"{name!r} is not a model parameter; known: {', '.join((*NAMES, *CAR_VALUE_FIELDS))}")
    return updates


def apply(car: Car, values: dict) -> Car:
    """A copy of ``car`` with these parameter values (floats or CasADi symbols), unvalidated."""
    by_section: dict[str, dict] = {}
    for key, value in _field_updates(car, values).items():
        section, field = key.split(".")
        by_section.setdefault(section, {})[field] = value
    return car.model_copy(update={s: _section_copy(getattr(car, s), u) for s, u in by_section.items()})


def fitted_car(car: Car, values: dict[str, float], source: str) -> Car:
    """A validated car with fitted values written into its own fields, each with ``source``."""
    updates = {k: float(v) for k, v in _field_updates(car, values).items()}
    return car.with_overrides(updates, source=source)
