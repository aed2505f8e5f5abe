"""The result of one lap solve: statistics and every trajectory on the node grid, SI units, named."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from enum import StrEnum

import numpy as np

from fe_strategy.ocp.ipopt import OK_STATUSES, USER_STOP
from fe_strategy.ocp.lap_metrics import J_PER_KWH, TORQUE_TOL_NM, LapMetrics
from fe_strategy.ocp.variables import channel_units

# Channels computed from the model's outputs at the nodes (the variables' own channels and units are
# declared with them in ``fe_strategy.ocp.variables``).  Every channel is stored with its unit.
DERIVED_CHANNELS: dict[str, str] = {
    "s": "m", "t": "s", "x": "m", "y": "m",
    "power_ress": "W", "power_drive": "W", "power_regen": "W", "current": "A",
    "q_irr": "W", "q_rev": "W", "q_cool": "W", "track_w_left": "m", "track_w_right": "m",
    "curvature": "1/m", "alpha": "rad", "fx": "N", "fy": "N",
    "regen_rear": "N m", "regen_front": "N m", "friction_rear": "N m", "friction_front": "N m",
    "power_motor_rear": "W", "power_motor_front": "W", "ax": "m/s^2", "ay": "m/s^2",
    "power_friction_brake": "W", "power_ress_max": "W", "ocv": "V", "resistance": "ohm",
    "pedal_overlap": "N^2 m^2", "sf": "s/m", "power_drive_ress": "W", "power_regen_ress": "W",
    "combined_slip": "-",
}
#: Every channel of a LapSolution with its unit.
CHANNELS: dict[str, str] = {**channel_units(), **DERIVED_CHANNELS}
#: Channels renamed since results files were first written: old name -> name.
RENAMED_CHANNELS = {"torque_paddle_rate": "torque_regen_rate"}

STATUSES = ("optimal", "acceptable", "infeasible", "failed")


class Stage(StrEnum):
    """The stages a solve may run (stored by value)."""

    QUASI_STATIC = "quasi_static"               # cold homotopy, quasi-static wheels, from the guess
    FULL = "full"                               # cold homotopy, the 7-DOF car
    WARM = "full-warm"                          # primal-dual warm start at the warm overlap weight
    WARM_PENALTY = "full-warm-penalty"          # the same from its own lap at the full weight
    PRIMAL = "full-primal"                      # a primal start from a solution of another mesh
    OVERLAP_PENALTY = "full-overlap-penalty"    # a converged lap that overlapped, at ten times the weight
    REFINE_GUESS = "quasi_static-refine"        # quasi-static wheels on the mesh, from the coarse mesh's lap
    REFINE = "full-refine"                      # the 7-DOF car on the mesh, from that


@dataclass
class SolveStage:
    """One IPOPT run of a solve."""

    stage: str                       # a Stage value (other text for stages of a test double)
    ipopt_status: str = ""
    iterations: int = 0
    wall_s: float = 0.0
    functions_s: float = 0.0         # IPOPT's time in NLP function evaluations
    solver_s: float = 0.0            # the rest (linear algebra, MUMPS)
    warm: bool = False
    n_intervals: int = 0
    rejected: str | None = None      # why a converged stage was not taken (e.g. pedal overlap)
    start: str = ""                  # the cold start's line (SolverOptions.cold_starts)

    @classmethod
    def from_dict(cls, data: dict) -> SolveStage:
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in known})

    def to_dict(self) -> dict:
        out = asdict(self)
        out["stage"] = str(self.stage)
        if out["rejected"] is None:
            del out["rejected"]
        if not out["start"]:
            del out["start"]
        return out


def start_spread_s(starts: list[dict], key: str = "lap_time_s") -> float | None:
    """The slowest minus the fastest converged cold start's lap, s (None with fewer than two); ``key``
    "guess_lap_time_s" gives the spread of the starts' guess-stage laps (the ranked multi-start's)."""
    laps = [st[key] for st in starts if st.get(key) is not None]
    return max(laps) - min(laps) if len(laps) >= 2 else None


@dataclass
class SolveStats:
    status: str                      # optimal / acceptable / infeasible / failed
    ipopt_status: str                # IPOPT's return status, verbatim
    message: str                     # a plain explanation
    iterations: int
    solve_time_s: float              # wall time of the solve(s) of this call
    time_in_functions_s: float       # IPOPT's time in NLP function evaluations
    time_in_solver_s: float          # the rest (linear algebra, MUMPS)
    n_variables: int
    n_constraints: int
    stages: list[SolveStage] = field(default_factory=list)
    # Each cold start's outcome (line, status, lap_time_s or None), when the cold homotopy ran.
    starts: list[dict] = field(default_factory=list)

    def __post_init__(self):
        self.stages = [st if isinstance(st, SolveStage) else SolveStage.from_dict(st) for st in self.stages]

    @property
    def ok(self) -> bool:
        return self.status in OK_STATUSES

    @property
    def start_spread_s(self) -> float | None:
        return start_spread_s(self.starts)

    @property
    def guess_spread_s(self) -> float | None:
        return start_spread_s(self.starts, "guess_lap_time_s")

    @property
    def warm_started(self) -> bool:
        """False when the result came from the cold homotopy (a warm start may be declined or abandoned:
        the stages then include the quasi-static stage)."""
        return not any(st.stage == Stage.QUASI_STATIC for st in self.stages)

    @property
    def user_stopped(self) -> bool:
        """Ctrl-C (or SIGTERM) interrupted one of the stages."""
        return self.ipopt_status == USER_STOP or any(st.ipopt_status == USER_STOP for st in self.stages)


@dataclass
class LapSolution(LapMetrics):
    stats: SolveStats
    channels: dict[str, np.ndarray]
    conditions: dict
    quadrature_weights_m: np.ndarray          # integration weights of nodes 1..N-1 over s
    primal: np.ndarray | None = None          # scaled NLP solution (warm starts on the same mesh)
    duals: tuple[np.ndarray, np.ndarray] | None = None
    # d(lap time)/d(parameter), s per unit, from the multipliers (``ocp.sensitivity``); empty unless solved.
    sensitivity: dict[str, float] = field(default_factory=dict)

    def __getitem__(self, channel: str) -> np.ndarray:
        """A channel by name (``sol["u"]``); an unknown name is a KeyError naming the known ones."""
        try:
            return self.channels[channel]
        except KeyError:
            raise KeyError(f"no channel {channel!r}; channels: {', '.join(sorted(self.channels))}") from None

    def unit(self, channel: str) -> str:
        """The unit of a channel."""
        self[channel]
        return CHANNELS.get(channel, "")

    # ---- lap figures ------------------------------------------------------------------------
    def integrate_s(self, values: np.ndarray) -> float:
        """Integral over the lap in s of a node quantity (Radau quadrature)."""
        return float(np.dot(self.quadrature_weights_m, np.asarray(values)[1:]))

    def integrate_t(self, values: np.ndarray) -> float:
        """Integral over the lap in time: integral of values * S_f ds."""
        return self.integrate_s(np.asarray(values) * self.channels["sf"])

    @property
    def lap_time_s(self) -> float:
        return float(self.channels["t"][-1])

    @property
    def energy_kwh(self) -> float:
        """Net RESS energy over the lap."""
        return float(self.channels["energy_j"][-1]) / J_PER_KWH

    @property
    def regen_kwh(self) -> float:
        """RESS energy regenerated over the lap."""
        return self.integrate_t(self.channels["power_regen_ress"]) / J_PER_KWH

    @property
    def propel_kwh(self) -> float:
        """RESS energy spent driving over the lap."""
        return self.integrate_t(self.channels["power_drive_ress"]) / J_PER_KWH

    @property
    def regen_ress_by_axle_w(self) -> tuple[np.ndarray, np.ndarray]:
        """(front, rear) RESS power regenerated through each axle's MGU at every node, W: ``power_regen_ress``
        split in the ratio of the two motors' regenerating shaft powers (RESS = shaft power x efficiency on
        either axle), so the two add up to it node by node; the front is zero without a front MGU."""
        ch = self.channels
        total = np.asarray(ch["power_regen_ress"], float)
        rear = np.maximum(-np.asarray(ch["power_motor_rear"], float), 0.0)
        front = np.maximum(-np.asarray(ch.get("power_motor_front", 0.0 * rear), float), 0.0)
        shaft = front + rear
        # 0 / 0 where neither motor regenerates: power_regen_ress is zero there too.
        front_share = np.divide(front, shaft, out=np.zeros_like(shaft), where=shaft > 0.0)
        return total * front_share, total * (1.0 - front_share)

    @property
    def regen_front_kwh(self) -> float:
        """RESS energy regenerated through the front MGU over the lap (the brake pedal's regenerative
        share on the front axle), kWh: the time integral of the front part of ``power_regen_ress``; 0
        without a front MGU.  With ``regen_rear_kwh`` it adds up to ``regen_kwh``."""
        return self.integrate_t(self.regen_ress_by_axle_w[0]) / J_PER_KWH

    @property
    def regen_rear_kwh(self) -> float:
        """RESS energy regenerated through the rear MGU over the lap (brake pedal and regen paddle), kWh:
        the time integral of the rear part of ``power_regen_ress``."""
        return self.integrate_t(self.regen_ress_by_axle_w[1]) / J_PER_KWH

    @property
    def friction_brake_kwh(self) -> float:
        """Energy dissipated in the friction brakes over the lap, kWh, at the wheels (not RESS energy): the
        time integral of ``power_friction_brake``, minus each wheel's friction torque times its speed,
        summed over the four wheels (``fe_strategy.model.vehicle``)."""
        return self.integrate_t(self.channels["power_friction_brake"]) / J_PER_KWH

    @property
    def delta_t_k(self) -> float:
        return float(self.channels["t_batt_c"][-1] - self.channels["t_batt_c"][0])

    @property
    def peak_heat_kw(self) -> float:
        """Peak battery heat generation (irreversible + reversible) while propelling (Table 6)."""
        heat = self.channels["q_irr"] + self.channels["q_rev"]
        mask = self.channels["power_ress"] > 1.0
        return float(heat[mask].max()) / 1e3 if mask.any() else 0.0

    @property
    def heat_propel_kj(self) -> float:
        """Heat generated while propelling (Table 7), kJ."""
        heat = self.channels["q_irr"] + self.channels["q_rev"]
        return self.integrate_t(np.where(self.channels["power_ress"] > 0, heat, 0.0)) / 1e3

    @property
    def heat_regen_kj(self) -> float:
        """Heat generated while regenerating (Table 7), kJ."""
        heat = self.channels["q_irr"] + self.channels["q_rev"]
        return self.integrate_t(np.where(self.channels["power_ress"] < 0, heat, 0.0)) / 1e3

    def lift_and_coast_m(self, torque_tol_nm: float = TORQUE_TOL_NM) -> float:
        """Distance with zero drive torque and zero brake-pedal torque (regen paddle allowed)."""
        c = self.channels
        coast = (c["torque_drive"] <= torque_tol_nm) & (c["torque_brake"] >= -torque_tol_nm)
        return self.integrate_s(coast.astype(float))

    def summary(self) -> dict:
        return {
            "status": self.stats.status, "lap_time_s": self.lap_time_s, "energy_kwh": self.energy_kwh,
            "regen_kwh": self.regen_kwh, "propel_kwh": self.propel_kwh, "delta_t_k": self.delta_t_k,
            "peak_heat_kw": self.peak_heat_kw, "iterations": self.stats.iterations,
            "solve_time_s": self.stats.solve_time_s, "n_variables": self.stats.n_variables,
        }
