"""Race files: the race (rules, start state, events) and, in ``[surrogate]``, the lap-OCP grid behind it.

    name = "marrakesh_2020"
    track = "marrakesh"
    car = "gen2"
    [race]                       # 45 min + 1 lap, 52 kWh, 60 degC battery limit ...
    [attack]                     # activations, minutes each, power, time lost in the activation zone
    [fanboost]                   # optional
    [fast_charge]                # optional (Gen3)
    [[events]]                   # full-course yellow / safety car periods
    [surrogate]                  # energy caps, SOC / temperature grid, delta-T caps, mesh
    [dp]                         # discretisation of the race DP

``load_race(path)`` validates the file: unknown keys and out-of-range values are one-line UserErrors naming
the file and the field (exit 2).  Defaults follow the 2019-20 Gen2 sporting rules; the format is documented
in docs/race-strategy.md.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import Field, ValidationError, model_validator

from fe_strategy.data.toml_file import read_toml_file
from fe_strategy.errors import UserError
from fe_strategy.study.reading import StrictModel, validation_error
from fe_strategy.study.spec import STUDY_NAME_RE

__all__ = ["COARSE_EVERY", "COARSE_MESH_INTERVALS", "AttackSpec", "DPSpec", "EventSpec", "FanboostSpec",
           "FastChargeSpec", "RaceRules", "RaceSpec", "SurrogateSpec", "load_race", "parse_race"]


#: The coarse surrogate (``SurrogateSpec.coarse``; ``surrogate build --coarse``, tests/test_race_files.py): the lap
#: OCP on at most this many mesh intervals, and every COARSE_EVERY-th point of the energy caps (from the lowest),
#: of the SOC grid and of the temperature grid (from the first, the last kept: the same domain).
COARSE_MESH_INTERVALS = 40
COARSE_EVERY = 2


def _f(default: Any, doc: str, allowed: str, **kw) -> Any:
    return Field(default=default, description=doc, json_schema_extra={"allowed": allowed}, **kw)


class RaceRules(StrictModel):
    duration_min: float = _f(45.0, "race length before the final lap(s), min", "a number in (0, 300] min",
                             gt=0, le=300)
    extra_laps: int = _f(1, "laps after the first line crossing after the duration (1: '45 min + 1 lap')",
                         "a whole number in [0, 5]", ge=0, le=5)
    laps: int | None = _f(None, "a fixed lap count instead of duration_min + extra_laps", "a whole number in "
                          "[1, 200]", ge=1, le=200)
    usable_energy_kwh: float = _f(52.0, "RESS energy allowed for the race, kWh", "a number in (0, 200] kWh",
                                  gt=0, le=200)
    soc_start: float = _f(1.0, "state of charge on the grid", "a number in (0, 1]", gt=0, le=1)
    soc_floor: float = _f(0.0, "lowest state of charge allowed", "a number in [0, 1)", ge=0, lt=1)
    t_batt_start_c: float | None = _f(None, "battery temperature on the grid, degC (default: the ambient)",
                                      "a number in [-20, 80] degC", ge=-20, le=80)
    t_batt_limit_c: float | None = _f(60.0, "battery temperature hard limit (derating / shutdown), degC",
                                      "a number in [0, 100] degC", ge=0, le=100)
    t_ambient_c: float = _f(25.0, "ambient air temperature, degC", "a number in [-20, 60] degC", ge=-20, le=60)


class AttackSpec(StrictModel):
    activations: int = _f(2, "attack-mode activations", "a whole number in [0, 5]", ge=0, le=5)
    minutes: float = _f(4.0, "length of one activation, min", "a number in (0, 20] min", gt=0, le=20)
    power_kw: float | None = _f(None, "attack-mode RESS power, kW (default: the car's attack mode)",
                                "a number in (0, 1000] kW", gt=0, le=1000)
    zone_loss_s: float = _f(1.0, "time lost driving through the activation zone, s", "a number in [0, 30] s",
                            ge=0, le=30)
    mandatory: bool = _f(False, "every activation must be used", "true or false")


class FanboostSpec(StrictModel):
    energy_kj: float = _f(100.0, "extra energy usable on the boosted lap, kJ", "a number in (0, 1000] kJ", gt=0,
                          le=1000)
    power_gain_kw: float = _f(45.0, "power-limit increase while boosting, kW (40-50 in Gen2)",
                              "a number in (0, 200] kW", gt=0, le=200)


class FastChargeSpec(StrictModel):
    energy_kwh: float = _f(4.0, "energy added by the stop, kWh", "a number in (0, 50] kWh", gt=0, le=50)
    time_s: float = _f(30.0, "time the stop costs, s", "a number in (0, 600] s", gt=0, le=600)
    power_kw: float = _f(600.0, "charging power, kW (heat in the pack during the stop)", "a number in (0, 2000] kW",
                         gt=0, le=2000)


class EventSpec(StrictModel):
    kind: Literal["fcy", "safety_car"] = _f("fcy", "full-course yellow or safety car", "fcy or safety_car")
    start_lap: int = Field(description="first lap under the event", ge=1, le=200,
                           json_schema_extra={"allowed": "a whole number in [1, 200]"})
    minutes: float = Field(description="length of the event, min", gt=0, le=60,
                           json_schema_extra={"allowed": "a number in (0, 60] min"})
    energy_deduction_kwh_per_min: float = _f(1.0, "usable energy deducted per full minute, kWh",
                                             "a number in [0, 10] kWh", ge=0, le=10)
    speed_kmh: float | None = _f(None, "speed under the event, km/h (default 50 fcy, 80 safety car)",
                                 "a number in (0, 250] km/h", gt=0, le=250)


class SurrogateSpec(StrictModel):
    energy_caps_kwh: list[float] = _f([1.2, 1.35, 1.5, 1.65, 1.8, 1.95, 2.1], "energy caps per lap, kWh",
                                      "a list of numbers in (0, 100] kWh")
    modes: list[Literal["race", "attack"]] = _f(["race", "attack"], "power modes", "a list of race, attack")
    soc0: list[float] = _f([0.2, 0.5, 0.8, 1.0], "starting SOC grid", "a list of numbers in [0, 1]")
    t_batt0_c: list[float] = _f([25.0, 35.0, 45.0, 55.0, 60.0], "starting battery temperature grid, degC",
                                "a list of numbers in [-20, 80] degC")
    delta_t_caps_k: list[float] = _f([], "delta-T caps solved where the predicted rise exceeds them, K",
                                     "a list of numbers in (0, 100] K")
    max_capped_solves: int = _f(60, "at most this many delta-T-capped OCPs", "a whole number in [0, 10000]",
                                ge=0, le=10000)
    mesh_intervals: int | None = _f(None, "mesh intervals of the lap OCP (default: the OCP's)",
                                    "a whole number in [8, 20000]", ge=8, le=20000)
    degree_energy: int = _f(4, "polynomial degree in the energy per lap", "a whole number in [1, 6]", ge=1, le=6)
    output: str | None = _f(None, "surrogate file (default results/<name>_surrogate.h5)", "a path")

    @model_validator(mode="after")
    def _lists(self):
        checks = (("energy_caps_kwh", self.energy_caps_kwh, 0.0, 100.0, 2), ("soc0", self.soc0, 0.0, 1.0, 1),
                  ("t_batt0_c", self.t_batt0_c, -20.0, 80.0, 1), ("delta_t_caps_k", self.delta_t_caps_k, 0.0,
                                                                   100.0, 0))
        for name, values, lo, hi, least in checks:
            if len(values) < least:
                raise ValueError(f"{name}: give at least {least} values")
            if len(set(values)) != len(values):
                raise ValueError(f"{name}: a value is given twice")
            for v in values:
                if not lo <= v <= hi or (name in ("energy_caps_kwh", "delta_t_caps_k") and v <= 0):
                    raise ValueError(f"{name}: {v!r} is outside [{lo:g}, {hi:g}]")
        if not self.modes or len(set(self.modes)) != len(self.modes):
            raise ValueError("modes: give race and/or attack, each once")
        return self

    def coarse(self) -> SurrogateSpec:
        """The coarse grid of this one (COARSE_MESH_INTERVALS, COARSE_EVERY): fewer laps to solve, on a coarser
        mesh, over the same SOC and temperature domain and from the same lowest energy cap (the uncapped lap is
        the top of the domain either way)."""
        def thin(values: list[float], keep_last: bool) -> list[float]:
            ordered = sorted(values)
            kept = ordered[::COARSE_EVERY]
            return kept + [ordered[-1]] if keep_last and kept[-1] != ordered[-1] else kept

        mesh = min(self.mesh_intervals or COARSE_MESH_INTERVALS, COARSE_MESH_INTERVALS)
        return self.model_copy(update={"energy_caps_kwh": thin(self.energy_caps_kwh, False),
                                       "soc0": thin(self.soc0, True), "t_batt0_c": thin(self.t_batt0_c, True),
                                       "mesh_intervals": mesh})


class DPSpec(StrictModel):
    energy_step_kwh: float = _f(0.05, "energy grid of the DP (state and decision), kWh",
                                "a number in [0.001, 0.5] kWh", ge=0.001, le=0.5)
    temperature_step_k: float = _f(1.0, "battery temperature grid of the DP, K", "a number in [0.05, 5] K",
                                   ge=0.05, le=5)
    refine_check: bool = _f(True, "re-solve on grids twice as fine and report the race-time change",
                            "true or false")


class RaceSpec(StrictModel):
    name: str = Field(description="race name", json_schema_extra={"allowed": "1-64 letters, digits, '_.+-'"})
    description: str = _f("", "text", "text")
    track: str = Field(min_length=1, json_schema_extra={"allowed": "a shipped circuit name or a track file"})
    car: str = Field(min_length=1, json_schema_extra={"allowed": "a shipped car name or a car .toml"})
    race: RaceRules = Field(default_factory=RaceRules, json_schema_extra={"allowed": "a table [race]"})
    attack: AttackSpec | None = Field(default_factory=AttackSpec, json_schema_extra={"allowed": "a table [attack]"})
    fanboost: FanboostSpec | None = _f(None, "optional Fanboost", "a table [fanboost]")
    fast_charge: FastChargeSpec | None = _f(None, "optional fast-charge stop", "a table [fast_charge]")
    events: list[EventSpec] = Field(default_factory=list, json_schema_extra={"allowed": "an array [[events]]"})
    surrogate: SurrogateSpec = Field(default_factory=SurrogateSpec, json_schema_extra={"allowed": "a table "
                                                                                                  "[surrogate]"})
    dp: DPSpec = Field(default_factory=DPSpec, json_schema_extra={"allowed": "a table [dp]"})

    @property
    def t_batt_start_c(self) -> float:
        r = self.race
        return r.t_ambient_c if r.t_batt_start_c is None else r.t_batt_start_c


def load_race(path: str | Path) -> RaceSpec:
    """Read and validate a race TOML file (one-line UserError on any problem)."""
    data = read_toml_file(path, "race", UserError)
    path = Path(path)
    return parse_race(data, path)


def parse_race(data: dict, path: str | Path = "<race>") -> RaceSpec:
    """Validate a race given as a dict (the parsed TOML)."""
    data = dict(data)
    if "name" not in data and isinstance(path, Path):
        data["name"] = path.stem
    if data.get("attack") is False:
        data["attack"] = None
    try:
        spec = RaceSpec.model_validate(data)
    except ValidationError as exc:
        raise validation_error(path, exc, RaceSpec) from None
    if not STUDY_NAME_RE.match(spec.name):
        raise UserError(f"{path}: name = {spec.name!r}: not a valid name; allowed: 1-64 letters, digits, '_.+-'")
    r = spec.race
    if r.soc_floor >= r.soc_start:
        raise UserError(f"{path}: race.soc_floor = {r.soc_floor:g} is not below race.soc_start = {r.soc_start:g}")
    if r.t_batt_limit_c is not None and spec.t_batt_start_c >= r.t_batt_limit_c:
        raise UserError(f"{path}: race.t_batt_start_c = {spec.t_batt_start_c:g} degC is not below "
                        f"race.t_batt_limit_c = {r.t_batt_limit_c:g} degC")
    laps = r.laps
    for i, ev in enumerate(spec.events):
        if laps is not None and ev.start_lap > laps:
            raise UserError(f"{path}: events[{i}].start_lap = {ev.start_lap}: after the last lap ({laps})")
    return spec
