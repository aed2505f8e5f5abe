"""The lap OCP's variables, declared once (as dymos' ``add_state``).

Each ``Variable`` row says everything about one NLP variable: its kind (state, control or algebraic),
unit, scale (the nominal magnitude the optimiser divides by), bounds as a function of the car, the
conditions and the track at the nodes, the output channel it becomes, whether the lap is periodic in
it, and in which model variants it exists.  The transcription's variable order, its scaling and
bounds, the solution's channels and units, and the warm start from a stored solution are all derived
from this table.

The paper (Table 4) non-dimensionalises base units; here every variable gets its own nominal value, so
each is of order one: u of 50 m/s is 1.0, a lap's 1.6 kWh is 1.15, a temperature rise of 1 K is 1.0.
Temperature and SOC enter as changes from their starting values, so that a lap's small changes are not
lost against 300 K or 1.0.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from fe_strategy.data.cars import SOC_HEADROOM, Car
from fe_strategy.model.powertrain import motor_wheel_torque_limit_nm
from fe_strategy.ocp.conditions import KWH_J, LapConditions

VARIANTS = ("full", "quasi_static")
INF = np.inf
# Bounds that keep every iterate where the model is defined; estimated, none binds on a racing lap:
MIN_SPEED_MS = 5.0            # S_f = 1/u finite; slower than any corner of a street circuit
MIN_LOAD_N = 50.0             # a wheel may nearly lift, never pull the car down (eq. 37-40)
MAX_LOAD_G = 6.0              # a wheel's load below six times the car's weight
MAX_STEER_RAD = 0.5           # road-wheel angle: beyond a hairpin's ~0.2 rad
MAX_BRAKE_PEDAL_NM = 6000.0   # per front/rear split, above the tyres' grip at the highest downforce
MAX_XI_RAD = 0.7              # heading to the centreline: 40 deg
MAX_LATERAL_SPEED_MS = 6.0    # sideslip of about 7 deg at 50 m/s
MAX_YAW_RATE_RADS = 3.0       # about 2.5 times the yaw rate of the tightest corner at its speed
MAX_TEMPERATURE_RISE_K = 30.0  # far above any lap's; keeps the battery curves in range
SOC_MARGIN = 1e-3             # the SOC stays this far inside the battery curves' range
# Input rates per metre: steering 0.05 rad/m (a fast driver's 0.5 rad/s of road-wheel angle at 10 m/s),
# each torque its full range within 1 m.  Generous actuator limits that keep Newton steps sane.
STEER_RATE_MAX_RADM = 0.05
TORQUE_RATE_MAX_PER_M = 1.0
# A full torque swing over about this distance sets the rate scales.
RATE_SCALE_LENGTH_M = 10.0


@dataclass(frozen=True)
class BoundContext:
    """What the bounds of a variable may depend on: the car, the (resolved) conditions and, at the N
    nodes, the usable track edges and the phases' lateral windows and speed caps."""

    car: Car
    conditions: LapConditions
    n_min_m: np.ndarray           # lowest lateral offset at each node (edge, car width, phase window)
    n_max_m: np.ndarray
    speed_max_ms: np.ndarray      # phase speed caps (inf elsewhere)

    @property
    def motor_torque_nm(self) -> float:
        return motor_torque_scale_nm(self.car)


def motor_torque_scale_nm(car: Car) -> float:
    """The rear motor's peak torque at one wheel: the scale (and range) of every torque input."""
    dl = car.driveline
    return motor_wheel_torque_limit_nm(dl.gear_ratio_rear, dl.motor_rear_max_torque_nm)


def _weight_per_wheel_n(car: Car) -> float:
    return car.body.mass_kg * car.body.gravity_ms2 / 4.0


def _wheel_speed_scale(car: Car) -> float:
    return 50.0 / car.wheels.wheel_radius_m     # the wheel speed at 50 m/s


def _const(value: float) -> Callable[[Car], float]:
    return lambda car: value


def _sym(limit: float):
    return lambda ctx: (-limit, limit)


@dataclass(frozen=True)
class Variable:
    """One NLP variable (per node for a state, per collocation point for a control or algebraic)."""

    name: str
    kind: str                                   # "state", "control" or "algebraic"
    unit: str
    scale: Callable[[Car], float]               # nominal magnitude, in the unit
    bounds: Callable[[BoundContext], tuple]     # (lower, upper): scalars or arrays over the nodes
    doc: str
    channel: str = ""                           # output channel (default: the name)
    column: int | None = None                   # the channel's column (wheel 1..4 of an N x 4 channel)
    offset: str | None = None                   # the channel is this condition + the variable (dT, dSOC)
    periodic: bool = False                      # equal at the lap's start and end (a flying lap)
    starts_at_zero: bool = False                # zero at s = 0 (a change over the lap)
    variants: tuple[str, ...] = VARIANTS
    cap: str | None = None                      # the condition that bounds its value at the lap's end
    cap_factor: float = 1.0                     # the cap's unit to the variable's
    channel_unit: str = ""                      # the channel's unit where it differs from the variable's

    @property
    def channel_name(self) -> str:
        return self.channel or self.name


def _torque_rate(name: str, doc: str) -> Variable:
    return Variable(name, "control", "N m/m", lambda car: motor_torque_scale_nm(car) / RATE_SCALE_LENGTH_M,
                    lambda ctx: _sym(TORQUE_RATE_MAX_PER_M * ctx.motor_torque_nm)(ctx), doc)


def _wheel(i: int) -> Variable:
    return Variable(f"omega{i}", "state", "rad/s", _wheel_speed_scale, lambda ctx: (0.0, INF),
                    f"spin of wheel {i} (eq. 28-31)", channel="wheel_speed", column=i - 1, periodic=True,
                    variants=("full",))


def _load(i: int) -> Variable:
    return Variable(f"fz{i}", "algebraic", "N", _weight_per_wheel_n,
                    lambda ctx: (MIN_LOAD_N, MAX_LOAD_G * ctx.car.body.mass_kg * ctx.car.body.gravity_ms2),
                    f"normal load of wheel {i} (eq. 37-40)", channel="normal_load", column=i - 1)


def _slip(i: int) -> Variable:
    def bounds(ctx):
        tyre = ctx.car.tyre_front if i <= 2 else ctx.car.tyre_rear
        return -tyre.kappa_max1, tyre.kappa_max1
    return Variable(f"kappa{i}", "algebraic", "-", _const(0.05), bounds,
                    f"slip ratio of wheel {i}, algebraic in the quasi-static guess stage", channel="kappa",
                    column=i - 1, variants=("quasi_static",))


def _soc_bounds(ctx: BoundContext):
    soc0 = ctx.conditions.soc0
    return -soc0 + SOC_MARGIN, 1.0 + SOC_HEADROOM - soc0 - SOC_MARGIN


VARIABLES: tuple[Variable, ...] = (
    # States, in NLP order.
    Variable("n", "state", "m", _const(5.0), lambda ctx: (ctx.n_min_m, ctx.n_max_m),
             "lateral offset from the centreline, left positive (eq. 6)", periodic=True),
    Variable("xi", "state", "rad", _const(0.2), _sym(MAX_XI_RAD), "heading to the centreline (eq. 7)",
             periodic=True),
    Variable("u", "state", "m/s", _const(50.0), lambda ctx: (MIN_SPEED_MS, ctx.speed_max_ms),
             "longitudinal speed (eq. 8)", periodic=True),
    Variable("v", "state", "m/s", _const(2.0), _sym(MAX_LATERAL_SPEED_MS), "lateral speed (eq. 9)", periodic=True),
    Variable("yaw_rate", "state", "rad/s", _const(1.0), _sym(MAX_YAW_RATE_RADS), "yaw rate (eq. 10)",
             periodic=True),
    *(_wheel(i) for i in range(1, 5)),
    Variable("dt_batt", "state", "K", _const(1.0), _sym(MAX_TEMPERATURE_RISE_K),
             "battery temperature rise since the lap start (eq. 43, 50)", channel="t_batt_c", offset="t_batt0_c",
             starts_at_zero=True, cap="delta_t_cap_k", channel_unit="degC"),
    Variable("dsoc", "state", "-", _const(0.05), _soc_bounds, "SOC change since the lap start", channel="soc",
             offset="soc0", starts_at_zero=True),
    Variable("energy", "state", "J", _const(5.0e6), lambda ctx: (-INF, INF), "net RESS energy used since the lap "
             "start", channel="energy_j", starts_at_zero=True, cap="energy_cap_kwh", cap_factor=KWH_J),
    Variable("steer", "state", "rad", _const(0.1), _sym(MAX_STEER_RAD), "road-wheel steer angle", periodic=True),
    Variable("torque_drive", "state", "N m", motor_torque_scale_nm, lambda ctx: (0.0, ctx.motor_torque_nm),
             "drive torque per rear wheel, >= 0 (eq. 32)", periodic=True),
    Variable("torque_regen", "state", "N m", motor_torque_scale_nm,
             lambda ctx: (-ctx.conditions.paddle_torque_share * ctx.motor_torque_nm, 0.0),
             "regen-paddle torque per rear wheel, <= 0 (eq. 33), down to the paddle's share of the motor's limit",
             periodic=True),
    Variable("torque_brake", "state", "N m", motor_torque_scale_nm, lambda ctx: (-MAX_BRAKE_PEDAL_NM, 0.0),
             "brake-pedal torque, <= 0 (eq. 33)", periodic=True),
    # Controls: rates of the driver inputs with respect to distance, one value per collocation point.
    Variable("steer_rate", "control", "rad/m", lambda car: 0.1 / RATE_SCALE_LENGTH_M, _sym(STEER_RATE_MAX_RADM),
             "steer rate with distance (regularised, eq. 53)"),
    _torque_rate("torque_drive_rate", "drive-torque rate with distance"),
    _torque_rate("torque_regen_rate", "regen-paddle torque rate with distance"),
    _torque_rate("torque_brake_rate", "brake-pedal torque rate with distance"),
    # Algebraic variables, per collocation point: the normal loads; the slips in the guess stage only.
    *(_load(i) for i in range(1, 5)),
    *(_slip(i) for i in range(1, 5)),
)

BY_NAME: dict[str, Variable] = {v.name: v for v in VARIABLES}


def names(kind: str, variant: str = "full") -> tuple[str, ...]:
    """The names of one kind of variable in a model variant, in NLP order."""
    if variant not in VARIANTS:
        raise ValueError(f"model variant {variant!r}; allowed: {', '.join(VARIANTS)}")
    return tuple(v.name for v in VARIABLES if v.kind == kind and variant in v.variants)


STATES = names("state", "full")
QS_STATES = names("state", "quasi_static")
CONTROLS = names("control")
ALGEBRAIC = names("algebraic", "full")
QS_ALGEBRAIC = names("algebraic", "quasi_static")
PERIODIC = tuple(v.name for v in VARIABLES if v.periodic)
INPUT_STATES = ("steer", "torque_drive", "torque_regen", "torque_brake")


def scale_vector(car: Car, variable_names: tuple[str, ...]) -> np.ndarray:
    """The nominal magnitudes of ``variable_names`` (what the NLP divides them by)."""
    return np.array([BY_NAME[n].scale(car) for n in variable_names], dtype=float)


def node_bounds(variable_names: tuple[str, ...], ctx: BoundContext, n_points: int,
                at_nodes: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) of each variable at ``n_points`` points, unscaled: the table's bounds, zero at the
    lap start for a change over the lap, and the condition's cap on the last node."""
    lower = np.empty((len(variable_names), n_points))
    upper = np.empty((len(variable_names), n_points))
    for row, name in enumerate(variable_names):
        var = BY_NAME[name]
        lo, hi = var.bounds(ctx)
        lower[row], upper[row] = lo, hi
        if at_nodes and var.starts_at_zero:
            lower[row, 0] = upper[row, 0] = 0.0
        cap = getattr(ctx.conditions, var.cap) if at_nodes and var.cap else None
        if cap is not None:
            upper[row, -1] = cap * var.cap_factor
    return lower, upper


def channel_units() -> dict[str, str]:
    """Units of the channels the variables become."""
    out: dict[str, str] = {}
    for v in VARIABLES:
        out.setdefault(v.channel_name, v.channel_unit or v.unit)
    return out


def to_channels(values: dict[str, np.ndarray], conditions: LapConditions,
                variable_names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Channels on the node grid from unscaled variable values on it (columns stacked, offsets added)."""
    out: dict[str, np.ndarray] = {}
    columns: dict[str, dict[int, np.ndarray]] = {}
    for name in variable_names:
        var = BY_NAME[name]
        value = np.asarray(values[name])
        if var.column is not None:
            columns.setdefault(var.channel_name, {})[var.column] = value
        elif var.offset is not None:
            out[var.channel_name] = getattr(conditions, var.offset) + value
        else:
            out[var.channel_name] = value
    for channel, cols in columns.items():
        out[channel] = np.stack([cols[i] for i in sorted(cols)], axis=1)
    return out


def from_channels(channels: dict[str, np.ndarray], variable_names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Variable values from a solution's channels (the inverse of ``to_channels``; a change over the lap
    is taken from the channel's own start)."""
    out = {}
    for name in variable_names:
        var = BY_NAME[name]
        value = np.asarray(channels[var.channel_name])
        if var.column is not None:
            value = value[:, var.column]
        elif var.offset is not None:
            value = value - value[0]
        out[name] = value
    return out
