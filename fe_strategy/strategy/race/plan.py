"""The race plan's types: the measured state to plan from, one planned lap, the whole plan."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from fe_strategy.errors import UserError

__all__ = ["LapPlan", "NoPlanError", "PlanState", "PlannedLaps", "RacePlan"]


class NoPlanError(UserError):
    """No lap sequence inside the surrogate's domain finishes the race within the limits; ``verdict``: which limit
    makes it infeasible, with numbers (``verdict.no_plan_verdict``), once the planner has added it."""

    def __init__(self, message: str, verdict=None):
        super().__init__(message)
        self.verdict = verdict


@dataclass(frozen=True)
class PlanState:
    """A measured state to plan from: before lap ``lap`` (1-based), after ``time_s`` of racing."""

    lap: int = 1
    soc: float | None = None
    t_batt_c: float | None = None
    time_s: float = 0.0
    energy_left_kwh: float | None = None      # default: from the SOC
    attack_left: int | None = None            # activations not started (default: all, or none used yet)
    fanboost_left: bool = True
    fast_charge_left: bool = True


@dataclass
class LapPlan:
    """One lap of the plan: its mode and energy, and the state at its end."""

    lap: int
    mode: str                     # race, attack, fcy, safety_car
    energy_kwh: float             # net RESS energy of the lap, kWh
    lap_time_s: float
    soc_end: float
    t_batt_end_c: float
    energy_target_kwh: float | None = None
    attack_start: bool = False
    fanboost: bool = False
    fast_charge: bool = False
    crossing_s: float = 0.0       # race time at the line at the end of this lap, s

    def to_dict(self) -> dict:
        return {"lap": self.lap, "mode": self.mode, "energy_kwh": self.energy_kwh, "lap_time_s": self.lap_time_s,
                "soc_end": self.soc_end, "t_batt_end_c": self.t_batt_end_c, "attack_start": self.attack_start,
                "fanboost": self.fanboost, "fast_charge": self.fast_charge}


@dataclass
class RacePlan:
    """The plan of ``plan_race_dp``: the laps from ``from_lap`` on, the race time and what limited it."""

    laps_completed: int
    race_time_s: float
    usable_energy_kwh: float
    t_batt_limit_c: float | None
    plan: list[LapPlan]
    from_lap: int = 1
    start_time_s: float = 0.0
    notes: list[str] = field(default_factory=list)
    refinement: dict | None = None
    grid: dict = field(default_factory=dict)
    solve_time_s: float = 0.0
    soc_floor: float | None = None
    limit: object | None = None   # what limits the plan (``verdict.LimitVerdict``)

    @property
    def peak_t_batt_c(self) -> float:
        """The highest battery temperature at the end of a lap, degC."""
        return max(lap.t_batt_end_c for lap in self.plan) if self.plan else math.nan

    @property
    def attack_laps(self) -> list[int]:
        """The laps run in attack mode."""
        return [lap.lap for lap in self.plan if lap.mode == "attack"]

    def to_dict(self) -> dict:
        return {"laps_completed": self.laps_completed, "race_time_s": self.race_time_s,
                "usable_energy_kwh": self.usable_energy_kwh, "t_batt_limit_c": self.t_batt_limit_c,
                "plan": [lap.to_dict() for lap in self.plan], "from_lap": self.from_lap,
                "energy_used_kwh": float(sum(lap.energy_kwh for lap in self.plan)),
                "peak_t_batt_c": self.peak_t_batt_c, "refinement": self.refinement, "grid": self.grid,
                "notes": self.notes, "solve_time_s": self.solve_time_s, "soc_floor": self.soc_floor,
                "limit": self.limit.to_dict() if self.limit is not None else None}


class PlannedLaps(list):
    """A plan's laps (``LapPlan``), with the DP margins (K below the temperature limit, SOC above the floor) and
    the set-up (``RaceSetup``, its SOC map) they were planned with."""

    def __init__(self, laps, margins=(0.0, 0.0), setup=None):
        super().__init__(laps)
        self.margins = margins
        self.setup = setup
