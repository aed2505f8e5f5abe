"""Car definitions: TOML files shipped here, loaded into pydantic models with units in the names.

A car file groups its parameters in tables (``[body]``, ``[aero]``, ...).  Every parameter is an
inline table with its value and its source, for example::

    [body]
    mass_kg = { value = 900.0, source = "paper Table 1 (P)" }

The unit is part of the name and is also declared in the schema below (``car info`` prints it).
Sources follow ``../shared/params/PARAMETERS.md``: P = given by the paper, S = sourced, E =
estimated (with why), C = calibrated (against which published number).

A car is referred to by a shipped name (``gen2``, ``gen3-paper``, ``gen3``) or by a path to a TOML file.
Parameter names are unique across tables, so ``car.value("mass_kg")`` and overrides such as
``car.with_overrides({"mass_kg": 950})`` (or the qualified ``"body.mass_kg"``) work without the table.
"""

from __future__ import annotations

import csv
import hashlib
import json
import tomllib
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from fe_strategy.errors import UserError

CARS_DIR = Path(__file__).resolve().parent
# The source of a value the car file leaves to the schema's default.
DEFAULT_SOURCE = "default of the car schema (not in the car file)"


#: The reversible heat's sign (``Battery.reversible_heat_sign``): Q_2 = +I T_b dU/dT as the paper's results
#: were computed (Table 6, sec. 4.3.1), or -I T_b dU/dT as eq. 46 is printed (ERRATA.md row 46).
PAPER_RESULTS_SIGN = 1.0
AS_PRINTED_SIGN = -1.0
REVERSIBLE_HEAT_SIGNS = ("+1 (Q_2 = +I T_b dU/dT, the sign of the paper's results) or -1 (Q_2 = -I T_b dU/dT, "
                         "eq. 46 as printed)")


def _p(unit: str, doc: str, **kw) -> Any:
    """A numeric car parameter with its unit (shown by ``car info``) and description."""
    return Field(description=doc, json_schema_extra={"unit": unit}, **kw)


class _Section(BaseModel):
    """A table of parameters.  Input values are ``{value, source}``; stored as floats + ``sources``."""

    # allow_inf_nan=False: a nan or inf value is rejected at load time (unconstrained parameters
    # such as lift_coefficient would otherwise carry it silently into every result).
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
    sources: dict[str, str] = Field(default_factory=dict, exclude=True)

    @model_validator(mode="before")
    @classmethod
    def _split_sources(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        values: dict[str, Any] = {}
        sources: dict[str, str] = dict(data.get("sources", {}) or {})
        for key, item in data.items():
            if key == "sources":
                continue
            if isinstance(item, dict):
                unknown = set(item) - {"value", "source"}
                if unknown or "value" not in item or "source" not in item:
                    raise ValueError(
                        f"{key}: must be an inline table {{ value = ..., source = \"...\" }} "
                        f"(got keys {sorted(item)})"
                    )
                if not str(item["source"]).strip():
                    raise ValueError(f"{key}: source must not be empty")
                values[key] = item["value"]
                sources[key] = str(item["source"])
            else:
                raise ValueError(f"{key}: every parameter needs a value and a source, "
                                 f"e.g. {key} = {{ value = {item!r}, source = \"estimated: why\" }}")
        values["sources"] = sources
        return values

    def unit(self, name: str) -> str:
        extra = type(self).model_fields[name].json_schema_extra or {}
        return str(extra.get("unit", "-"))


class Body(_Section):
    mass_kg: float = _p("kg", "total vehicle mass incl. driver, M (eq. 8-9)", gt=0)
    yaw_inertia_kgm2: float = _p("kg m^2", "yaw moment of inertia I_z (eq. 10)", gt=0)
    cg_to_front_axle_m: float = _p("m", "a: CG to front axle (eq. 10, 17-18, 39)", gt=0)
    cg_to_rear_axle_m: float = _p("m", "b: CG to rear axle (eq. 10, 19-20, 39)", gt=0)
    cg_height_m: float = _p("m", "h: CG height (eq. 38-39)", gt=0)
    half_track_front_m: float = _p("m", "w: half of the front track width (eq. 10, 17-18, 38)", gt=0)
    half_track_rear_m: float = _p("m", "w: half of the rear track width (eq. 10, 19-20, 38)", gt=0)
    car_width_m: float = _p("m", "overall width; the track-edge constraint keeps half of it inside", gt=0)
    gravity_ms2: float = _p("m/s^2", "gravitational acceleration g (eq. 37)", gt=0)


class Aero(_Section):
    air_density_kgm3: float = _p("kg/m^3", "rho_a (eq. 41-42)", gt=0)
    drag_coefficient: float = _p("-", "C_d (eq. 42)", ge=0)
    lift_coefficient: float = _p("-", "C_l, downforce positive (eq. 41)")
    frontal_area_m2: float = _p("m^2", "A (eq. 41-42)", gt=0)
    aero_centre_from_front_axle_m: float = _p(
        "m", "a_A: front axle to aerodynamic centre of pressure (eq. 39, ERRATA)", ge=0)
    rolling_resistance_coeff: float = _p("-", "rolling resistance force / normal load", ge=0)


class LoadTransfer(_Section):
    lateral_transfer_front_share: float = _p("-", "D: front share of lateral load transfer (eq. 40)",
                                             ge=0, le=1)


class Tyre(_Section):
    fz_ref1_n: float = _p("N", "F_zR1, reference load 1 (Table 2)", gt=0)
    fz_ref2_n: float = _p("N", "F_zR2, reference load 2 (Table 2)", gt=0)
    mu_x_max1: float = _p("-", "peak longitudinal friction at load 1 (Table 2)", gt=0)
    mu_x_max2: float = _p("-", "peak longitudinal friction at load 2 (Table 2)", gt=0)
    kappa_max1: float = _p("-", "slip ratio of the friction peak at load 1 (Table 2)", gt=0)
    kappa_max2: float = _p("-", "slip ratio of the friction peak at load 2 (Table 2)", gt=0)
    mu_y_max1: float = _p("-", "peak lateral friction at load 1 (Table 2)", gt=0)
    mu_y_max2: float = _p("-", "peak lateral friction at load 2 (Table 2)", gt=0)
    alpha_max1_deg: float = _p("deg", "slip angle of the friction peak at load 1 (Table 2)", gt=0)
    alpha_max2_deg: float = _p("deg", "slip angle of the friction peak at load 2 (Table 2)", gt=0)
    shape_x: float = _p("-", "Q_x, longitudinal shape factor (Table 2, eq. 25)", gt=1)
    shape_y: float = _p("-", "Q_y, lateral shape factor (Table 2, eq. 26)", gt=1)

    @model_validator(mode="after")
    def _reference_loads_ordered(self) -> Tyre:
        # eq. 21-24 divide by F_zR2 - F_zR1: equal loads would fail later with a ZeroDivisionError.
        if not self.fz_ref2_n > self.fz_ref1_n:
            raise ValueError(f"fz_ref2_n ({self.fz_ref2_n}) must be greater than fz_ref1_n "
                             f"({self.fz_ref1_n}) (eq. 21-24 interpolate between the two reference loads)")
        return self


class Wheels(_Section):
    wheel_radius_m: float = _p("m", "R, tyre rolling radius (eq. 17-20, 28-31)", gt=0)
    wheel_inertia_front_kgm2: float = _p("kg m^2", "J_w of a front wheel (eq. 28-29)", gt=0)
    wheel_inertia_rear_kgm2: float = _p("kg m^2", "J_w of a rear wheel incl. reflected motor (eq. 30-31)",
                                        gt=0)
    tyre_slip_epsilon: float = _p("-", "epsilon inside the combined-slip roots (eq. 13-14, 25-26)", gt=0)


class Driveline(_Section):
    brake_bias_front: float = _p("-", "k_b: share of the brake-pedal torque on each front wheel (eq. 28-31)",
                                 gt=0, le=1)
    regen_share: float = _p("-", "k_r: regenerative share of the pedal brake torque on a motor axle "
                            "(eq. 34-36), up to the regen power limit; the rest is friction", ge=0, le=1)
    diff_damping_rear_nms: float = _p("N m s/rad", "k_d of the rear limited-slip differential (eq. 27)",
                                      ge=0)
    diff_damping_front_nms: float = _p("N m s/rad", "k_d of the front differential (Gen3; 0: no front "
                                       "diff, the front wheels turn freely)", ge=0)
    gear_ratio_rear: float = _p("-", "rear motor to wheel reduction", gt=0)
    motor_rear_max_torque_nm: float = _p("N m", "rear motor shaft torque limit", gt=0)
    motor_rear_max_speed_rpm: float = _p("rpm", "rear motor speed limit", gt=0)
    regen_rear_max_kw: float = _p("kW", "rear regenerative power limit", ge=0)
    paddle_torque_share: float = _p("-", "largest regen-paddle torque (T_regen_p, eq. 30-31) as a share of the rear "
                                    "motor's torque limit (1: the motor's limit)", gt=0, le=1, default=1.0)
    front_motor: float = _p("-", "1 if a front-axle MGU regenerates (Gen3), 0 if not (Gen2)", ge=0, le=1)
    gear_ratio_front: float = _p("-", "front motor to wheel reduction", gt=0)
    motor_front_max_torque_nm: float = _p("N m", "front motor shaft torque limit", ge=0)
    motor_front_max_speed_rpm: float = _p("rpm", "front motor speed limit", gt=0)
    regen_front_max_kw: float = _p("kW", "front regenerative power limit", ge=0)
    powertrain_efficiency: float = _p("-", "motor shaft power / RESS power when driving (and RESS / "
                                      "shaft when regenerating)", gt=0, le=1)


class PowerModes(_Section):
    race_kw: float = _p("kW", "RESS power limit in race mode", gt=0)
    attack_kw: float = _p("kW", "RESS power limit in attack mode", gt=0)
    qualifying_kw: float = _p("kW", "RESS power limit in qualifying", gt=0)


class Battery(_Section):
    cells_series: float = _p("-", "cells in series (Table A1)", gt=0)
    cells_parallel: float = _p("-", "cells in parallel", gt=0)
    cell_capacity_ah: float = _p("Ah", "cell capacity", gt=0)
    battery_mass_kg: float = _p("kg", "m_b, battery cell mass (eq. 43, Table A1)", gt=0)
    battery_cp_jkgk: float = _p("J/(kg K)", "C_b, battery specific heat (eq. 43, Table A1)", gt=0)
    coolant_mass_kg: float = _p("kg", "m_c, coolant mass added to the thermal mass (sec. 2.3, Table A1)",
                                ge=0)
    coolant_cp_jkgk: float = _p("J/(kg K)", "C_c, coolant specific heat (sec. 2.3, Table A1)", ge=0)
    usable_energy_kwh: float = _p("kWh", "race energy allowed out of the RESS", gt=0)
    resistance_scale: float = _p("-", "multiplier on the pack resistance R(SOC) of the battery curves "
                                 "(sec. 4.3.3)", gt=0, default=1.0)
    entropic_curve: float = _p("-", "which dU/dT column: 0 = cell_dUdT_V_per_K (paper sign pattern), "
                               "1 = cell_dUdT_LGM50_ORegan2022_V_per_K (measured LG M50)", ge=0, le=1)
    entropic_scale: float = _p("-", "factor on the dU/dT(SOC) curve of the reversible heat (eq. 46, fig. A2); 1: "
                               "the curve as given", ge=0, le=3, default=1.0)
    low_soc_resistance_factor: float = _p(
        "-", "f: R(SOC) times 1 + (f - 1) w(SOC), w 1 up to SOC 10 % and 0 from SOC 50 % (eq. 45-46, "
        "fig. A4; model.battery.low_soc_weight); 1: the curve as given", ge=0.5, le=3, default=1.0)
    reversible_heat_sign: float = _p(
        "-", f"s in the reversible heat Q_2 = s I T_b dU/dT (eq. 46, I > 0 discharging): {REVERSIBLE_HEAT_SIGNS}. "
        "The paper's results (Table 6, sec. 4.3.1) use +1 (ERRATA.md row 46)",
        default=PAPER_RESULTS_SIGN)

    @field_validator("reversible_heat_sign")
    @classmethod
    def _one_of_two_signs(cls, value: float) -> float:
        if value not in (PAPER_RESULTS_SIGN, AS_PRINTED_SIGN):
            raise ValueError(f"{value:g} is not allowed; allowed: {REVERSIBLE_HEAT_SIGNS}")
        return value


class Cooling(_Section):
    battery_area_m2: float = _p("m^2", "A_b, cooled battery surface (eq. 47, 50)", gt=0)
    h_natural_wm2k: float = _p("W/(m^2 K)", "natural convection coefficient", ge=0)
    h_radiation_wm2k: float = _p("W/(m^2 K)", "linearised radiation coefficient 4 sigma eps T^3 (eq. 49)",
                                 ge=0)
    forced_coeff: float = _p("W s^0.8/(m^2.8 K)", "forced-convection coefficient C in C (f V)^0.8", ge=0)
    air_fraction: float = _p("-", "f: share of the free-stream speed reaching the pack", ge=0)
    cooling_scale: float = _p("-", "multiplier on h_comb(V) A_b (eq. 50)", gt=0)


class Car(BaseModel):
    """A complete car.  Values are SI-with-unit-in-the-name floats; ``sources`` per table."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str
    description: str = ""
    body: Body
    aero: Aero
    load_transfer: LoadTransfer
    tyre_front: Tyre
    tyre_rear: Tyre
    wheels: Wheels
    driveline: Driveline
    power: PowerModes
    battery: Battery
    cooling: Cooling
    path: str = Field(default="", exclude=True)

    SECTIONS: ClassVar[tuple[str, ...]] = ("body", "aero", "load_transfer", "tyre_front", "tyre_rear",
                                           "wheels", "driveline", "power", "battery", "cooling")

    # ---- parameter access ------------------------------------------------------------------
    def _locate(self, name: str) -> tuple[str, str]:
        if "." in name:
            section, field = name.split(".", 1)
            if section in self.SECTIONS and field in type(getattr(self, section)).model_fields:
                return section, field
            raise KeyError(name)
        hits = [s for s in self.SECTIONS if name in type(getattr(self, s)).model_fields and name != "sources"]
        if len(hits) == 1:
            return hits[0], name
        if not hits:
            raise KeyError(name)
        raise KeyError(f"{name} is ambiguous ({', '.join(h + '.' + name for h in hits)})")

    def value(self, name: str) -> float:
        section, field = self._locate(name)
        return float(getattr(getattr(self, section), field))

    def parameter_names(self) -> list[str]:
        names = []
        for s in self.SECTIONS:
            for f in type(getattr(self, s)).model_fields:
                if f != "sources":
                    names.append(f"{s}.{f}")
        return names

    def parameters(self) -> dict[str, dict[str, Any]]:
        """name -> {value, unit, source} for every parameter (``car info --json``)."""
        out = {}
        for s in self.SECTIONS:
            sec = getattr(self, s)
            for f in type(sec).model_fields:
                if f == "sources":
                    continue
                out[f"{s}.{f}"] = {"value": float(getattr(sec, f)), "unit": sec.unit(f),
                                   "source": sec.sources.get(f) or DEFAULT_SOURCE}
        return out

    def with_overrides(self, overrides: dict[str, float], source: str = "override") -> Car:
        """A copy with some parameters replaced (sweeps of car parameters, sensitivity studies)."""
        data = self.model_dump()
        data["path"] = self.path
        for s in self.SECTIONS:
            sec = getattr(self, s)
            data[s] = {f: {"value": getattr(sec, f), "source": sec.sources.get(f) or DEFAULT_SOURCE}
                       for f in type(sec).model_fields if f != "sources"}
        for name, val in overrides.items():
            try:
                section, field = self._locate(name)
            except KeyError as exc:
                raise UserError(f"car parameter {name!r}: unknown ({exc.args[0]}); known: "
                                f"{', '.join(f.split('.', 1)[1] for f in self.parameter_names())}") from None
            data[section][field] = {"value": float(val), "source": source}
        try:
            return Car.model_validate(data)
        except ValidationError as exc:
            raise UserError(f"car {self.name}: override {overrides}: {_first_error(exc)}") from None

    # ---- derived quantities -------------------------------------------------------------------
    @property
    def wheelbase_m(self) -> float:
        return self.body.cg_to_front_axle_m + self.body.cg_to_rear_axle_m

    @property
    def has_front_motor(self) -> bool:
        return self.driveline.front_motor >= 0.5

    def power_limit_kw(self, mode: str) -> float:
        try:
            return float(getattr(self.power, f"{mode}_kw"))
        except AttributeError:
            raise UserError(f"power_mode {mode!r}: unknown; allowed: race, attack, qualifying") from None

    @property
    def battery_table(self) -> dict[str, np.ndarray]:
        """Pack curves against SOC: ocv_v, r_ohm, dudt_v_per_k (pack = series x cell)."""
        return battery_table(self)

    def content_hash(self) -> str:
        """Hash of every parameter value and the battery curves (part of a case's spec hash)."""
        payload = json.dumps({k: v["value"] for k, v in self.parameters().items()}, sort_keys=True)
        payload += json.dumps({k: v.tolist() for k, v in self.battery_table.items()})
        return hashlib.sha256(payload.encode()).hexdigest()[:16]

    def summary(self) -> dict[str, Any]:
        """The resolved car as stored with each case (``spec_json``)."""
        return {"name": self.name, "mass_kg": self.body.mass_kg, "hash": self.content_hash(),
                **{k.split(".", 1)[1] if k.startswith("body.") else k: v["value"]
                   for k, v in self.parameters().items()}}


def _first_error(exc: ValidationError) -> str:
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err["loc"])
    return f"{loc}: {err['msg']}"


def shipped_cars() -> list[str]:
    return sorted(p.stem for p in CARS_DIR.glob("*.toml"))


def load_car(name_or_path: str | Path) -> Car:
    """Load a shipped car by name or a car TOML file by path; UserError on any bad input."""
    text = str(name_or_path)
    path = Path(text)
    if not (path.suffix == ".toml" or path.exists()):
        path = CARS_DIR / f"{text}.toml"
        if not path.exists():
            raise UserError(f"car {text!r}: unknown; shipped cars: {', '.join(shipped_cars())} "
                            "(or give a path to a car .toml file)")
    if not path.exists():
        raise UserError(f"{path}: car file not found")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{path}: not valid TOML ({exc})") from None
    except OSError as exc:
        raise UserError(f"{path}: cannot read ({exc.strerror})") from None
    data.setdefault("name", path.stem)
    data["path"] = str(path)
    try:
        return Car.model_validate(data)
    except ValidationError as exc:
        raise UserError(f"{path}: {_first_error(exc)}") from None


def battery_table(car: Car) -> dict[str, np.ndarray]:
    """Pack OCV, resistance and entropic coefficient against SOC from ``battery_curves.csv``.

    Pack relations (PARAMETERS.md sec. 1): U_pack = n_s U_cell, R_pack = n_s R_cell / n_p,
    dU_pack/dT = n_s dU_cell/dT.
    """
    rows = []
    with open(CARS_DIR / "battery_curves.csv") as fh:
        reader = csv.DictReader(line for line in fh if not line.startswith("#"))
        for row in reader:
            rows.append(row)
    ns, npar = car.battery.cells_series, car.battery.cells_parallel
    dudt_col = ("cell_dUdT_V_per_K" if car.battery.entropic_curve < 0.5
                else "cell_dUdT_LGM50_ORegan2022_V_per_K")
    soc = np.array([float(r["soc"]) for r in rows])
    table = {
        "soc": soc,
        "ocv_v": ns * np.array([float(r["cell_ocv_V"]) for r in rows]),
        "r_ohm": ns / npar * np.array([float(r["cell_R_ohm"]) for r in rows]),
        "dudt_v_per_k": ns * np.array([float(r[dudt_col]) for r in rows]),
    }
    return _extend_above_full(table)


# A lap started at 100 % SOC regenerates before it has discharged: SOC briefly exceeds 1 by a few
# hundredths of a percent.  The curves continue linearly to this SOC so that the interpolants stay
# smooth and tame there (decisions.md, "SOC headroom").
SOC_HEADROOM = 0.05


def _extend_above_full(table: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    soc = table["soc"]
    extra = np.array([soc[-1] + 0.5 * SOC_HEADROOM, soc[-1] + SOC_HEADROOM])
    out = {"soc": np.concatenate([soc, extra])}
    for key, vals in table.items():
        if key == "soc":
            continue
        slope = (vals[-1] - vals[-2]) / (soc[-1] - soc[-2])
        out[key] = np.concatenate([vals, vals[-1] + slope * (extra - soc[-1])])
    return out
