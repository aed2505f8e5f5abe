"""The conditions of one lap solve, declared once.

``LapConditions`` is the one declaration of every case condition: its unit, its default, the values it
may take, whether "none" switches it off, its weight in the warm-start distance, the prefix of a grid
case id, and (for a cap) when it counts as binding.  Study-file validation (``study.spec``), the
runner's condition list and its warm-start distance (``study.warm_start``), the stored case fields and
the energy-curve fit are all derived from it.

A condition is a value the NLP re-solves for without a rebuild (an NLP parameter or a bound).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from fe_strategy.errors import ConditionsError
from fe_strategy.model import parameters as model_parameters

POWER_MODES = ("race", "attack", "qualifying")
KWH_J = 3.6e6
# A cap binds unless the lap used clearly less than it: more than max(the cap's absolute tolerance,
# this fraction of the cap) below it.
BINDING_TOL_REL = 0.005


@dataclass(frozen=True)
class ConditionInfo:
    """What is declared about one condition besides its name and default."""

    unit: str
    doc: str
    allowed: str                          # the one-line text an error message gives
    low: float | None = None
    low_open: bool = False                # (low, ...] rather than [low, ...]
    high: float | None = None
    none_word: bool = False               # "none" in a study file switches it off
    distance_scale: float | None = None   # a difference of this size counts 1 in the warm-start distance
    grid_prefix: str = ""                 # grid case ids: prefix + value (e1.4, soc0.5)
    binding_tol: float | None = None      # caps: absolute tolerance of "the cap binds", in the unit
    reached_by: str | None = None         # caps: the lap figure that reaches it (energy_kwh, delta_t_k)
    choices: tuple[str, ...] = ()
    limit: bool = False                   # a limit: "none" is its loosest value and a lower value is tighter
    model_parameter: bool = False         # a car value, the car's unless set (fe_strategy.model.parameters)

    def in_range(self, value: float) -> bool:
        """Whether a number lies within [low, high] (or (low, high]); NaN never does."""
        below = self.low is not None and (value <= self.low if self.low_open else value < self.low)
        above = self.high is not None and value > self.high
        return not (below or above or value != value)


def _condition(default: Any, **info) -> Any:
    return field(default=default, metadata={"condition": ConditionInfo(**info)})


_TEMPERATURE = {"low": -20.0, "high": 80.0, "allowed": "a number in [-20, 80] degC"}


@dataclass(frozen=True)
class LapConditions:
    """The values a solve may change without rebuilding the NLP (None: not set, see ``resolve``).

    ``power_limit_kw``, when given, is the limit; ``power_mode`` then only names it."""

    power_mode: Literal["race", "attack", "qualifying"] | None = _condition(
        None, unit="-", doc="RESS power limit from the car's power modes (default race)",
        allowed="race, attack or qualifying", choices=POWER_MODES)
    power_limit_kw: float | None = _condition(
        None, unit="kW", doc="RESS power limit, kW (instead of power_mode)", allowed="a number in (0, 1000] kW",
        low=0.0, low_open=True, high=1000.0, grid_prefix="p")
    energy_cap_kwh: float | None = _condition(
        None, unit="kWh", doc="net RESS energy allowed over the lap, kWh",
        allowed="a number in (0, 100] kWh or \"none\"", low=0.0, low_open=True, high=100.0, none_word=True,
        distance_scale=0.5, grid_prefix="e", binding_tol=0.005, reached_by="energy_kwh", limit=True)
    delta_t_cap_k: float | None = _condition(
        None, unit="K", doc="battery temperature rise allowed over the lap, K",
        allowed="a number in (0, 100] K or \"none\"", low=0.0, low_open=True, high=100.0, none_word=True,
        distance_scale=1.0, grid_prefix="dt", binding_tol=0.01, reached_by="delta_t_k", limit=True)
    soc0: float = _condition(
        1.0, unit="-", doc="state of charge at the start of the lap", allowed="a number in [0, 1]",
        low=0.0, high=1.0, distance_scale=0.5, grid_prefix="soc")
    t_batt0_c: float | None = _condition(
        None, unit="degC", doc="battery temperature at the start of the lap, degC (default: t_ambient_c)",
        distance_scale=10.0, grid_prefix="tb", **_TEMPERATURE)
    t_ambient_c: float = _condition(
        25.0, unit="degC", doc="ambient air temperature, degC", distance_scale=10.0, grid_prefix="ta",
        **_TEMPERATURE)
    resistance_scale: float | None = _condition(
        None, unit="-", doc="multiplier on the battery resistance R(SOC) (sec. 4.3.3; default: the car's)",
        allowed="a number in (0, 5] or \"none\" (the car's)", low=0.0, low_open=True, high=5.0, none_word=True,
        distance_scale=0.5, grid_prefix="r", model_parameter=True)
    resistance_factor: float = _condition(
        1.0, unit="-", doc="factor on the resistance scale in use (the car's or resistance_scale): sec. 4.3.3's "
        "R(SOC) + 20 % is 1.2 whatever the car's fitted scale", allowed="a number in (0, 5]", low=0.0,
        low_open=True, high=5.0, distance_scale=0.5, grid_prefix="rf")
    cooling_scale: float | None = _condition(
        None, unit="-", doc="multiplier on the battery cooling h A (default: the car's)",
        allowed="a number in (0, 100] or \"none\" (the car's)", low=0.0, low_open=True, high=100.0,
        none_word=True, distance_scale=1.0, grid_prefix="cool", model_parameter=True)
    # The car's correlation parameters (fe_strategy.model.parameters): NLP parameters, None = the car's.
    mass_kg: float | None = _condition(
        None, unit="kg", doc="total vehicle mass incl. driver (default: the car's)",
        allowed="a number in (0, 5000] kg or \"none\" (the car's)", low=0.0, low_open=True, high=5000.0,
        none_word=True, distance_scale=50.0, grid_prefix="m", model_parameter=True)
    mu_scale: float = _condition(
        1.0, unit="-", doc="factor on every peak tyre friction coefficient", allowed="a number in (0, 3]",
        low=0.0, low_open=True, high=3.0, distance_scale=0.05, grid_prefix="mu", model_parameter=True)
    lift_area_m2: float | None = _condition(
        None, unit="m^2", doc="downforce area C_l A (default: the car's)",
        allowed="a number in [-10, 20] m^2 or \"none\" (the car's)", low=-10.0, high=20.0, none_word=True,
        distance_scale=0.5, grid_prefix="cla", model_parameter=True)
    drag_area_m2: float | None = _condition(
        None, unit="m^2", doc="drag area C_d A (default: the car's)",
        allowed="a number in [0, 10] m^2 or \"none\" (the car's)", low=0.0, high=10.0, none_word=True,
        distance_scale=0.2, grid_prefix="cda", model_parameter=True)
    width_offset_m: float = _condition(
        0.0, unit="m", doc="metres added to both usable half-widths of the track (negative narrows)",
        allowed="a number in [-10, 10] m that leaves the track wider than the car", low=-10.0, high=10.0,
        distance_scale=1.0, grid_prefix="w")
    rolling_resistance: float | None = _condition(
        None, unit="-", doc="rolling resistance force / normal load (default: the car's)",
        allowed="a number in [0, 0.1] or \"none\" (the car's)", low=0.0, high=0.1, none_word=True,
        distance_scale=0.005, grid_prefix="crr", model_parameter=True)
    driveline_efficiency: float | None = _condition(
        None, unit="-", doc="motor shaft power / RESS power when driving (default: the car's)",
        allowed="a number in (0, 1] or \"none\" (the car's)", low=0.0, low_open=True, high=1.0, none_word=True,
        distance_scale=0.05, grid_prefix="eta", model_parameter=True)
    regen_share: float | None = _condition(
        None, unit="-", doc="k_r: regenerative share of the brake-pedal torque on a motor axle, up to the motor's "
        "regen limits (eq. 34-36; default: the car's)", allowed="a number in [0, 1] or \"none\" (the car's)",
        low=0.0, high=1.0, none_word=True, distance_scale=0.2, grid_prefix="kr", model_parameter=True)
    brake_bias_front: float | None = _condition(
        None, unit="-", doc="k_b: share of the brake-pedal torque on the front wheels (eq. 28-31; default: the car's)",
        allowed="a number in (0, 1] or \"none\" (the car's)", low=0.0, low_open=True, high=1.0, none_word=True,
        distance_scale=0.1, grid_prefix="kb", model_parameter=True)
    entropic_scale: float | None = _condition(
        None, unit="-", doc="factor on the entropic coefficient dU/dT(SOC) of the reversible heat (eq. 46; default: "
        "the car's)", allowed="a number in [0, 3] or \"none\" (the car's)", low=0.0, high=3.0, none_word=True,
        distance_scale=0.5, grid_prefix="dudt", model_parameter=True)
    low_soc_resistance_factor: float | None = _condition(
        None, unit="-", doc="f: R(SOC) times 1 + (f - 1) w(SOC), w 1 up to SOC 10 % and 0 from SOC 50 % (eq. 45-46; "
        "default: the car's)", allowed="a number in [0.5, 3] or \"none\" (the car's)", low=0.5, high=3.0,
        none_word=True, distance_scale=0.5, grid_prefix="rlow", model_parameter=True)
    paddle_torque_share: float | None = _condition(
        None, unit="-", doc="largest regen-paddle torque (T_regen_p, eq. 30-31) as a share of the rear motor's torque "
        "limit: a bound of the paddle torque, set per solve (default: the car's, 1)", allowed="a number in (0, 1] or "
        "\"none\" (the car's)", low=0.0, low_open=True, high=1.0, none_word=True, distance_scale=0.2,
        grid_prefix="tp", model_parameter=True)
    lap_time_max_s: float | None = _condition(
        None, unit="s", doc="lap time the solution must not exceed, s", allowed="a number in (0, 3600] s or "
        "\"none\"", low=0.0, low_open=True, high=3600.0, none_word=True, distance_scale=5.0, grid_prefix="tmax",
        limit=True)

    def __post_init__(self):
        if self.power_mode is not None and self.power_mode not in POWER_MODES:
            raise ConditionsError("power_mode", self.power_mode, "race, attack or qualifying")
        for f in dataclasses.fields(self):
            info: ConditionInfo = f.metadata["condition"]
            value = getattr(self, f.name)
            if value is None or info.choices:
                continue
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConditionsError(f.name, value, info.allowed)
            if not info.in_range(value):
                raise ConditionsError(f.name, value, info.allowed)

    @property
    def resolved(self) -> bool:
        """True when nothing is left to the car (power limit, battery start and the model parameters set)."""
        return None not in (self.power_limit_kw, self.t_batt0_c, *(getattr(self, n) for n in MODEL_CONDITIONS))

    def resolve(self, car) -> LapConditions:
        """These conditions with the car's values filled in: the power limit of ``power_mode`` (race by
        default) unless ``power_limit_kw`` is given, the battery starting at the ambient unless told,
        and the car's cooling scale unless set."""
        changes: dict[str, Any] = {}
        if self.power_limit_kw is None:
            changes["power_limit_kw"] = float(car.power_limit_kw(self.power_mode or "race"))
            changes["power_mode"] = self.power_mode or "race"
        if self.t_batt0_c is None:
            changes["t_batt0_c"] = float(self.t_ambient_c)
        car_values = model_parameters.base_values(car)
        for name in MODEL_CONDITIONS:
            if getattr(self, name) is None:
                changes[name] = car_values[name]
        return dataclasses.replace(self, **changes) if changes else self

    def params(self, car):
        """The NLP parameter vector of these conditions (order: ``PARAMETERS``)."""
        c = self.resolve(car)
        battery = [c.t_ambient_c + 273.15, c.resistance_scale * c.resistance_factor, c.cooling_scale,
                   c.t_batt0_c + 273.15, c.soc0]
        return np.array([*battery, *(getattr(c, n) for n in model_parameters.NAMES)], dtype=float)

    def car(self, car):
        """``car`` with these conditions' model-parameter values (numbers): what the NLP's parameters make
        of it, for guesses and checks outside the NLP."""
        c = self.resolve(car)
        values = {n: getattr(c, n) for n in MODEL_CONDITIONS}
        values["resistance_scale"] *= c.resistance_factor
        return model_parameters.apply(car, values)

    def check_track(self, car, w_left_m, w_right_m) -> None:
        """A width offset that leaves the track narrower than the car anywhere is an error."""
        narrowest = float(np.min(np.asarray(w_left_m) + np.asarray(w_right_m))) + 2.0 * self.width_offset_m
        if narrowest < car.body.car_width_m:
            lowest = 0.5 * (car.body.car_width_m - narrowest) + self.width_offset_m
            raise ConditionsError("width_offset_m", self.width_offset_m,
                                  f"at least {lowest:.3f} m here: the track's narrowest point with the offset must "
                                  f"stay wider than the car ({car.body.car_width_m:g} m)")

    def case_fields(self) -> dict[str, Any]:
        """The resolved case fields as stored with a case: power_mode (None when power_limit_kw was given
        directly), then every condition as a float (or None)."""
        out: dict[str, Any] = {"power_mode": self.power_mode}
        for name in CONDITION_FIELDS:
            value = getattr(self, name)
            out[name] = float(value) if isinstance(value, int | float) and not isinstance(value, bool) else value
        return out


CONDITION_INFO: dict[str, ConditionInfo] = {f.name: f.metadata["condition"] for f in dataclasses.fields(LapConditions)}
#: The conditions that are the car's values unless set (the battery scales and the model parameters).
MODEL_CONDITIONS: tuple[str, ...] = tuple(n for n, i in CONDITION_INFO.items() if i.model_parameter)
#: NLP parameters of the conditions, in the order of ``LapConditions.params``: the battery's, then the car's.
BATTERY_PARAMETERS = ("t_ambient_k", "resistance_scale", "cooling_scale", "t_batt0_k", "soc0")
PARAMETERS = (*BATTERY_PARAMETERS, *model_parameters.NAMES)
#: The numeric conditions in the order stored and printed (power_mode resolves into power_limit_kw).
CONDITION_FIELDS: tuple[str, ...] = tuple(n for n, i in CONDITION_INFO.items() if not i.choices)
#: The limits ("none" is the loosest value, a lower one tighter).
LIMITS: tuple[str, ...] = tuple(n for n, i in CONDITION_INFO.items() if i.limit)
#: The caps, and what a solved lap reaches of each.
CAPS: dict[str, str] = {n: i.reached_by for n, i in CONDITION_INFO.items() if i.reached_by}
#: Warm-start distance scales (the power limit is compared separately: another limit is always far).
DISTANCE_SCALES: dict[str, float] = {n: i.distance_scale for n, i in CONDITION_INFO.items()
                                     if i.distance_scale is not None}


def cap_tolerance(name: str, cap):
    """How far below ``cap`` a lap may stop and still count as meeting it (the cap binds)."""
    return np.maximum(CONDITION_INFO[name].binding_tol, BINDING_TOL_REL * np.abs(cap))


def cap_binds(name: str, cap, reached) -> bool:
    """Whether a cap (``energy_cap_kwh`` or ``delta_t_cap_k``) binds: the lap reached it to within
    ``cap_tolerance``.  No cap never binds."""
    if cap is None:
        return False
    return bool(reached >= cap - cap_tolerance(name, cap))


@dataclass(frozen=True)
class Phase:
    """A section of the lap [s_start_m, s_end_m) with its own limits (multi-phase problem)."""

    s_start_m: float
    s_end_m: float
    power_limit_kw: float | None = None       # None: the case's power limit
    n_min_m: float | None = None              # lateral window (n > 0 left), e.g. an attack-mode zone
    n_max_m: float | None = None
    speed_cap_kmh: float | None = None        # e.g. a yellow-flag section
    name: str = ""
