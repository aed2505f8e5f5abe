"""Race planning on the lap-time curve: eq. 54b (no stop) and eq. 55 (a fast-charge stop).

The race lasts ``T`` (45 min) and ends at the first line crossing after ``T``, plus ``extra_laps``
more laps (0: the paper's window; 1: the series' "45 minutes plus one lap").  A plan chooses the
number of laps and, per stint, a uniform energy per lap; the lap time follows from the curve
(eq. 54a).  It maximises laps, then minimises the race time.

Choices where the paper's formulation is loose (see docs/raceplan.md):

* The energy bound is ``<=`` (the paper prints ``<``, which has no maximum); the time bound
  ``T < race`` is strict and realised as ``race >= T + STRICT_MARGIN_S`` (timing resolution), the
  crossing before the last counted one must be at or before ``T``.
* Energy per lap is a decision: a plan may leave energy unused to fit the lap count to the window.
* With a stop, laps before it use only the race energy (the charge is not on board yet), the stop's
  time is counted in lap ``n1`` (so eq. 55's upper bound ``total - t_lap2 < T`` holds for every
  ``n2 >= 1``), and of equally fast plans the one with the latest stop is reported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from fe_strategy.errors import UserError
from fe_strategy.strategy.energy_curve import EDGE_TOL_KWH, EnergyCurve

DEFAULT_DURATION_MIN = 45.0
DEFAULT_PIT_ENERGY_KWH = 4.0
DEFAULT_PIT_TIME_S = 30.0

#: "T < race time" is strict; the race must end at least this long after T (FE timing resolution, 1 ms).
STRICT_MARGIN_S = 1e-3

#: Race times closer than this are a tie (then: the later stop).
TIE_S = 1e-6

#: Grid over the energy split between the two stints before golden-section polishing.
SPLIT_GRID_POINTS = 257


@dataclass(frozen=True)
class Stint:
    """Laps run at one energy per lap (and so one lap time)."""

    laps: int
    energy_per_lap_kwh: float
    lap_time_s: float

    def to_dict(self) -> dict:
        return {
            "laps": self.laps,
            "energy_per_lap_kwh": self.energy_per_lap_kwh,
            "lap_time_s": self.lap_time_s,
        }


@dataclass(frozen=True)
class StintPlan:
    """A race plan.  With a stop, energy per lap and lap time are race averages (pit time excluded)."""

    laps: int
    energy_per_lap_kwh: float
    lap_time_s: float
    race_time_s: float
    energy_used_kwh: float
    energy_kwh: float
    duration_min: float
    extra_laps: int
    stints: tuple[Stint, ...] = ()
    pit_time_s: float | None = None
    pit_energy_kwh: float | None = None
    delta_vs_no_stop_s: float | None = None
    laps_vs_no_stop: int | None = None      # laps with the stop minus laps without it
    no_stop: StintPlan | None = None
    notes: tuple[str, ...] = field(default=())

    @property
    def has_stop(self) -> bool:
        return bool(self.stints)

    @property
    def note(self) -> str | None:
        return " ".join(self.notes) if self.notes else None

    def to_dict(self) -> dict:
        out = {
            "laps": self.laps,
            "energy_per_lap_kwh": self.energy_per_lap_kwh,
            "lap_time_s": self.lap_time_s,
            "race_time_s": self.race_time_s,
            "energy_used_kwh": self.energy_used_kwh,
            "energy_kwh": self.energy_kwh,
            "duration_min": self.duration_min,
            "extra_laps": self.extra_laps,
        }
        if self.has_stop:
            out["stints"] = [s.to_dict() for s in self.stints]
            out["pit_time_s"] = self.pit_time_s
            out["pit_energy_kwh"] = self.pit_energy_kwh
            out["delta_vs_no_stop_s"] = self.delta_vs_no_stop_s
            out["laps_vs_no_stop"] = self.laps_vs_no_stop
            out["no_stop"] = self.no_stop.to_dict() if self.no_stop is not None else None
        out["note"] = self.note
        return out


# -- the paper's equations ------------------------------------------------------------------------------


def race_energy_ok(stints: list[Stint], available_kwh: float) -> bool:
    """Energy bound of eq. 54b / 55: ``sum n_i E_p,i <= E_race (+ E_pit)`` (``<=``, see module doc)."""
    return sum(s.laps * s.energy_per_lap_kwh for s in stints) <= available_kwh + EDGE_TOL_KWH


def race_window_ok(crossings_s: list[float], duration_s: float, extra_laps: int) -> bool:
    """Time window of eq. 54b / 55 on the line crossings ``c_1 .. c_n`` of a race.

    The race is ``n`` laps when the first crossing after T is lap ``m = n - extra_laps``:
    ``c_(m-1) <= T < c_m`` (``T + STRICT_MARGIN_S <= c_m``); for ``extra_laps = 0`` this is
    ``T < n t_lap < T + t_lap``.
    """
    m = len(crossings_s) - extra_laps
    if m < 1:
        return False
    before = crossings_s[m - 2] if m >= 2 else 0.0
    return before <= duration_s and crossings_s[m - 1] >= duration_s + STRICT_MARGIN_S - 1e-9


def crossing_time_s(lap: int, n1: int, lap1_s: float, lap2_s: float, pit_time_s: float) -> float:
    """Time at which lap ``lap`` ends (eq. 55's left-hand side at ``lap = n1 + n2``).

    Laps 1..n1 take ``t_lap1``; the stop's time is counted in lap n1; later laps take ``t_lap2``.
    Without a stop: ``n1`` = total laps and ``pit_time_s`` = 0 (eq. 54b: ``n t_lap``).
    """
    if lap < n1:
        return lap * lap1_s
    return n1 * lap1_s + pit_time_s + (lap - n1) * lap2_s


def lap_time_window_s(laps: int, duration_s: float, extra_laps: int) -> tuple[float, float]:
    """Eq. 54b's time window ``T < n t_lap < T + t_lap`` as a band on a uniform lap time.

    The first crossing after T is lap ``m = n - extra_laps``: ``(m - 1) t <= T < m t``.
    """
    m = laps - extra_laps
    return (duration_s + STRICT_MARGIN_S) / m, (duration_s / (m - 1) if m > 1 else math.inf)


def pitstop_race_time_s(n1: int, lap1_s: float, n2: int, lap2_s: float, pit_time_s: float) -> float:
    """Race time with a stop, eq. 55: ``n1 t_lap1 + n2 t_lap2 + t_pit``."""
    return n1 * lap1_s + n2 * lap2_s + pit_time_s


# -- one stint: exact -------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Lap:
    lap_time_s: float
    energy_kwh: float


def _fastest_lap(
    curve: EnergyCurve, budget_kwh: float, band_lo_s: float, band_hi_s: float, with_energy: bool = True
) -> _Lap | None:
    """Fastest lap using at most ``budget_kwh`` whose time lies in [band_lo, band_hi]; None if none does.

    Exact: on [lo, min(hi, budget)] the polynomial takes every value between its extrema (which are at
    the ends or at stationary points), so the fastest admissible time is ``max(t_min, band_lo)`` if
    that is within ``band_hi`` and ``t_max``.  The unconstrained lap is a further, separate option.
    Of the energies giving that time the least is taken (skipped when ``with_energy`` is False).
    """
    lo, hi = curve.domain_kwh
    best: _Lap | None = None
    top = min(hi, budget_kwh)
    if top >= lo - EDGE_TOL_KWH:
        top = max(top, lo)
        t_min, e_min, t_max, _ = curve.extrema_s(lo, top)
        t = max(t_min, band_lo_s)
        if t <= band_hi_s and t <= t_max:
            if t == t_min:
                best = _Lap(t, e_min)
            elif with_energy:
                energy = curve.first_energy_in_band(t, t, lo, top)
                best = _Lap(curve.polynomial_s(energy), energy)
            else:
                best = _Lap(t, math.nan)
    point = curve.unconstrained_point()
    if point is not None:
        t_u, e_u = point
        if e_u <= budget_kwh + EDGE_TOL_KWH and band_lo_s <= t_u <= band_hi_s:
            if best is None or t_u < best.lap_time_s:
                best = _Lap(t_u, e_u)
    return best


def _held_at_top_note(curve: EnergyCurve, stint: Stint, unused_kwh: float, where: str) -> str | None:
    """A note when a stint sits at the top of the fitted domain while energy is left over.

    More energy per lap would then need the curve outside its domain, which is never evaluated.
    """
    hi = curve.domain_kwh[1]
    unconstrained = curve.unconstrained_lap_s is not None and stint.lap_time_s == curve.unconstrained_lap_s
    if unconstrained or stint.energy_per_lap_kwh < hi - EDGE_TOL_KWH or unused_kwh <= 1e-6:
        return None
    beyond = (
        "no unconstrained lap time is known"
        if curve.unconstrained_lap_s is None
        else "the curve is not known between it and the unconstrained energy"
    )
    return (
        f"Energy per lap{where} is held at the top of the fitted domain ({hi:g} kWh) with "
        f"{unused_kwh:.3g} kWh left unused: {beyond}, so a faster plan may exist outside the domain."
    )


def _crossings_s(plan: StintPlan) -> list[float]:
    if not plan.has_stop:
        return [crossing_time_s(j, plan.laps, plan.lap_time_s, 0.0, 0.0) for j in range(1, plan.laps + 1)]
    first, second = plan.stints
    return [
        crossing_time_s(j, first.laps, first.lap_time_s, second.lap_time_s, plan.pit_time_s)
        for j in range(1, plan.laps + 1)
    ]


def _verify(plan: StintPlan, duration_s: float, energy_kwh: float) -> None:
    # The search builds plans from these constraints; checking the result against the equations
    # themselves guards the bookkeeping (bands, budgets) behind it.
    stints = list(plan.stints) or [Stint(plan.laps, plan.energy_per_lap_kwh, plan.lap_time_s)]
    available = energy_kwh + (plan.pit_energy_kwh or 0.0)
    # Laps before a stop run on the race energy alone.
    ok = race_energy_ok(stints, available) and race_energy_ok(stints[:1], energy_kwh)
    if not (ok and race_window_ok(_crossings_s(plan), duration_s, plan.extra_laps)):
        raise RuntimeError(f"race planner produced a plan outside eq. 54b/55: {plan}")


# -- validation -------------------------------------------------------------------------------------


def check_positive(value, option: str, unit: str, allow_zero: bool = False) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise UserError(f"{option} {value!r}: must be a number of {unit}") from None
    ok = math.isfinite(value) and (value >= 0 if allow_zero else value > 0)
    if not ok:
        raise UserError(
            f"{option} {value:g}: must be a finite number {'>= 0' if allow_zero else '> 0'} {unit}"
        )
    return value


def _check_extra_laps(extra_laps) -> int:
    try:
        value = float(extra_laps)
    except (TypeError, ValueError):
        value = math.nan
    if not (math.isfinite(value) and value == int(value) and value >= 0):
        raise UserError(
            f"--extra-laps {extra_laps}: must be a whole number >= 0 (1 = '45 minutes plus one lap')"
        )
    return int(value)


def _fastest_possible_lap_s(curve: EnergyCurve) -> float:
    t_min = curve.extrema_s(*curve.domain_kwh)[0]
    point = curve.unconstrained_point()
    return min(t_min, point[0]) if point is not None else t_min


def _check_duration(duration_min: float, curves: list[EnergyCurve]) -> float:
    duration_min = check_positive(duration_min, "--duration-min", "minutes")
    fastest = min(_fastest_possible_lap_s(c) for c in curves)
    if duration_min * 60.0 < fastest:
        raise UserError(
            f"--duration-min {duration_min:g}: {duration_min * 60:.4g} s is shorter than the fastest lap the "
            f"curve allows ({fastest:.4g} s), so no lap count fills it; give the race length in minutes"
        )
    return duration_min


def _max_laps(curves: list[EnergyCurve], duration_s: float, extra_laps: int) -> int:
    # The crossing before the counted one is at or before T, and no lap beats the fastest one.
    return int(math.floor(duration_s / min(_fastest_possible_lap_s(c) for c in curves))) + 1 + extra_laps


def _least_energy_to_fill(curve: EnergyCurve, duration_s: float, extra_laps: int) -> tuple[float, int, float]:
    best = (math.inf, 0, math.nan)
    point = curve.unconstrained_point()
    for laps in range(extra_laps + 1, _max_laps([curve], duration_s, extra_laps) + 1):
        band_lo, band_hi = lap_time_window_s(laps, duration_s, extra_laps)
        options = [curve.first_energy_in_band(band_lo, band_hi)]
        if point is not None and band_lo <= point[0] <= band_hi:
            options.append(point[1])
        for energy in options:
            if energy is not None and laps * energy < best[0]:
                best = (laps * energy, laps, energy)
    return best


def _too_little_energy(
    curve: EnergyCurve, energy_kwh: float, duration_min: float, extra_laps: int, pit_energy_kwh: float = 0.0
) -> UserError:
    need, laps, per_lap = _least_energy_to_fill(curve, duration_min * 60.0, extra_laps)
    lo, hi = curve.domain_kwh
    stop = f" plus {pit_energy_kwh:g} kWh from the stop" if pit_energy_kwh else ""
    return UserError(
        f"--energy-kwh {energy_kwh:g}{stop}: too little to race {duration_min:g} min inside the curve's "
        f"domain {lo:g}-{hi:g} kWh per lap; the least a no-stop plan needs is {need:.4g} kWh "
        f"({laps} laps at {per_lap:.4g} kWh)"
    )


# -- eq. 54b: no stop -------------------------------------------------------------------------------


def _plan_no_stop(
    curve: EnergyCurve, energy_kwh: float, duration_min: float, extra_laps: int
) -> StintPlan | None:
    duration_s = duration_min * 60.0
    # Laps first: the first lap count from the top that admits a lap time is the most laps.
    for laps in range(_max_laps([curve], duration_s, extra_laps), extra_laps, -1):
        band_lo, band_hi = lap_time_window_s(laps, duration_s, extra_laps)
        lap = _fastest_lap(curve, energy_kwh / laps, band_lo, band_hi)
        if lap is None:
            continue
        stint = Stint(laps, lap.energy_kwh, lap.lap_time_s)
        note = _held_at_top_note(curve, stint, energy_kwh - laps * lap.energy_kwh, "")
        plan = StintPlan(
            laps=laps,
            energy_per_lap_kwh=lap.energy_kwh,
            lap_time_s=lap.lap_time_s,
            race_time_s=laps * lap.lap_time_s,
            energy_used_kwh=laps * lap.energy_kwh,
            energy_kwh=energy_kwh,
            duration_min=duration_min,
            extra_laps=extra_laps,
            notes=(note,) if note else (),
        )
        _verify(plan, duration_s, energy_kwh)
        return plan
    return None


def plan_race(
    curve: EnergyCurve, energy_kwh: float, duration_min: float = DEFAULT_DURATION_MIN, extra_laps: int = 0
) -> StintPlan:
    """Most laps, then shortest race, without a stop (eq. 54b).

    Maximise ``n`` subject to ``n E_p <= E_race`` and ``T < n t_lap(E_p) <= T + t_lap`` (window
    shifted by ``extra_laps``); ``E_p`` is chosen inside the curve's domain (or the unconstrained lap).
    """
    energy_kwh = check_positive(energy_kwh, "--energy-kwh", "kWh")
    extra_laps = _check_extra_laps(extra_laps)
    duration_min = _check_duration(duration_min, [curve])
    plan = _plan_no_stop(curve, energy_kwh, duration_min, extra_laps)
    if plan is None:
        raise _too_little_energy(curve, energy_kwh, duration_min, extra_laps)
    return plan


# -- eq. 55: one fast-charge stop -------------------------------------------------------------------


@dataclass(frozen=True)
class _Split:
    race_time_s: float
    n1: int
    n2: int
    lap1: _Lap
    lap2: _Lap

    @property
    def energy_used_kwh(self) -> float:
        return self.n1 * self.lap1.energy_kwh + self.n2 * self.lap2.energy_kwh


class _StopProblem:
    """Eq. 55 for fixed laps: the energy split between the stints, searched in the first stint's energy."""

    def __init__(self, before, after, energy_kwh, pit_energy_kwh, pit_time_s, duration_s, extra_laps):
        self.before, self.after = before, after
        self.energy_kwh = energy_kwh
        self.total_kwh = energy_kwh + pit_energy_kwh
        self.pit_time_s = pit_time_s
        self.duration_s = duration_s
        self.extra_laps = extra_laps

    def _stint2_band(self, n1: int, n2: int, lap1_s: float) -> tuple[float, float] | None:
        # The window of eq. 55 on crossings m - 1 and m (m = first crossing after T), as a band on t_lap2.
        m = n1 + n2 - self.extra_laps
        band_lo, band_hi = -math.inf, math.inf
        for lap, bound in ((m, self.duration_s + STRICT_MARGIN_S), (m - 1, self.duration_s)):
            if lap <= 0:
                continue
            fixed = crossing_time_s(lap, n1, lap1_s, 0.0, self.pit_time_s)
            per_lap2 = max(0, lap - n1)
            is_lower = lap == m
            if per_lap2 == 0:
                if (fixed < bound) if is_lower else (fixed > bound):
                    return None
            elif is_lower:
                band_lo = max(band_lo, (bound - fixed) / per_lap2)
            else:
                band_hi = min(band_hi, (bound - fixed) / per_lap2)
        return (band_lo, band_hi) if band_lo <= band_hi else None

    def _evaluate(self, n1: int, n2: int, lap1: _Lap, with_energy: bool) -> _Split | None:
        if n1 * lap1.energy_kwh > self.energy_kwh + EDGE_TOL_KWH:
            return None
        band = self._stint2_band(n1, n2, lap1.lap_time_s)
        if band is None:
            return None
        budget2 = (self.total_kwh - n1 * lap1.energy_kwh) / n2
        lap2 = _fastest_lap(self.after, budget2, band[0], band[1], with_energy)
        if lap2 is None:
            return None
        race = pitstop_race_time_s(n1, lap1.lap_time_s, n2, lap2.lap_time_s, self.pit_time_s)
        return _Split(race, n1, n2, lap1, lap2)

    def _lap1(self, e1: float) -> _Lap:
        return _Lap(self.before.polynomial_s(e1), e1)

    def _race_time(self, n1: int, n2: int, e1: float) -> float:
        split = self._evaluate(n1, n2, self._lap1(e1), with_energy=False)
        return math.inf if split is None else split.race_time_s

    def _golden(self, n1: int, n2: int, a: float, b: float) -> tuple[float, float]:
        # Golden-section polish of the race time in the first stint's energy; infeasible = +inf.
        inv_phi = (math.sqrt(5.0) - 1.0) / 2.0
        c, d = b - inv_phi * (b - a), a + inv_phi * (b - a)
        fc, fd = self._race_time(n1, n2, c), self._race_time(n1, n2, d)
        while b - a > 1e-12:
            if fc <= fd:
                b, d, fd = d, c, fc
                c = b - inv_phi * (b - a)
                fc = self._race_time(n1, n2, c)
            else:
                a, c, fc = c, d, fd
                d = a + inv_phi * (b - a)
                fd = self._race_time(n1, n2, d)
        return (c, fc) if fc <= fd else (d, fd)

    def best_split(self, n1: int, n2: int) -> _Split | None:
        """Fastest feasible plan with ``n1`` laps before the stop and ``n2`` after."""
        lo1, hi1 = self.before.domain_kwh
        lo2, hi2 = self.after.domain_kwh
        point1 = self.before.unconstrained_point()
        point2 = self.after.unconstrained_point()
        least2 = min(lo2, point2[1]) if point2 is not None else lo2
        # Stint 1 spends only the race energy, and leaves stint 2 at least its least energy per lap.
        cap1 = min(self.energy_kwh / n1, (self.total_kwh - n2 * least2) / n1)
        candidates: list[_Split] = []
        if point1 is not None and point1[1] <= cap1 + EDGE_TOL_KWH:
            split = self._evaluate(n1, n2, _Lap(*point1), with_energy=True)
            if split is not None:
                candidates.append(split)
        top1 = min(hi1, cap1)
        if top1 >= lo1 - EDGE_TOL_KWH:
            top1 = max(top1, lo1)
            # Grid plus the points where a piece of the race-time function can start: stationary points
            # of either curve and the split where stint 2's budget reaches them or its domain ends.
            stint2_marks = [lo2, hi2, *self.after.critical_points_kwh] + ([point2[1]] if point2 else [])
            marks = [*self.before.critical_points_kwh, self.total_kwh / (n1 + n2)]
            marks += [(self.total_kwh - n2 * e) / n1 for e in stint2_marks]
            # The uniform lap that just fills the window: the least-energy plan of a flat optimum.
            m = n1 + n2 - self.extra_laps
            pit_before = self.pit_time_s if m >= n1 else 0.0
            fill_s = (self.duration_s + STRICT_MARGIN_S - pit_before) / m
            window_e1 = self.before.first_energy_in_band(fill_s, fill_s)
            if window_e1 is not None:
                marks.append(window_e1)
            grid = np.union1d(np.linspace(lo1, top1, SPLIT_GRID_POINTS), [x for x in marks if lo1 < x < top1])
            times = np.array([self._race_time(n1, n2, float(e)) for e in grid])
            if np.isfinite(times).any():
                i = int(np.argmin(times))
                tied = np.flatnonzero(times <= times[i] + TIE_S)
                if tied.size > 1:
                    # A flat optimum (the time window binds): polishing cannot gain, so report the
                    # equally fast split that uses the least energy.
                    splits = [self._evaluate(n1, n2, self._lap1(float(grid[j])), True) for j in tied]
                    candidates.append(
                        min((s for s in splits if s is not None), key=lambda s: s.energy_used_kwh)
                    )
                else:
                    best_e, best_t = float(grid[i]), float(times[i])
                    for a, b in ((i - 1, i), (i, i + 1)):
                        if 0 <= a and b < grid.size:
                            e, t = self._golden(n1, n2, float(grid[a]), float(grid[b]))
                            # Only a real gain: near the optimum the polish just trades round-off.
                            if t < best_t - TIE_S:
                                best_e, best_t = e, t
                    split = self._evaluate(n1, n2, self._lap1(best_e), with_energy=True)
                    if split is not None:
                        candidates.append(split)
        return min(candidates, key=lambda s: s.race_time_s) if candidates else None


def plan_race_with_stop(
    curve: EnergyCurve,
    energy_kwh: float,
    *,
    duration_min: float = DEFAULT_DURATION_MIN,
    extra_laps: int = 0,
    pit_energy_kwh: float = DEFAULT_PIT_ENERGY_KWH,
    pit_time_s: float = DEFAULT_PIT_TIME_S,
    curve_after: EnergyCurve | None = None,
) -> StintPlan:
    """Most laps, then shortest race, with one fast-charge stop (eq. 55), compared with no stop (eq. 54b).

    Maximise ``n1 + n2`` (both >= 1) subject to ``n1 E_p1 + n2 E_p2 <= E_race + E_pit``,
    ``n1 E_p1 <= E_race`` and ``T < n1 t_lap1 + n2 t_lap2 + t_pit <= T + t_lap2`` (window shifted by
    ``extra_laps``).  Stint 2 uses ``curve_after`` when given.
    """
    energy_kwh = check_positive(energy_kwh, "--energy-kwh", "kWh")
    pit_energy_kwh = check_positive(pit_energy_kwh, "--pit-energy-kwh", "kWh", allow_zero=True)
    pit_time_s = check_positive(pit_time_s, "--pit-time-s", "seconds", allow_zero=True)
    extra_laps = _check_extra_laps(extra_laps)
    after = curve if curve_after is None else curve_after
    duration_min = _check_duration(duration_min, [curve, after])
    duration_s = duration_min * 60.0
    no_stop = _plan_no_stop(curve, energy_kwh, duration_min, extra_laps)
    problem = _StopProblem(curve, after, energy_kwh, pit_energy_kwh, pit_time_s, duration_s, extra_laps)
    best: _Split | None = None
    for laps in range(_max_laps([curve, after], duration_s, extra_laps), max(1, extra_laps), -1):
        splits = [s for n1 in range(1, laps) if (s := problem.best_split(n1, laps - n1)) is not None]
        if splits:
            fastest = min(s.race_time_s for s in splits)
            # Equally fast: the latest stop, which keeps the charge from arriving in a fuller battery.
            best = max((s for s in splits if s.race_time_s <= fastest + TIE_S), key=lambda s: s.n1)
            break
    if best is None:
        raise _too_little_energy(curve, energy_kwh, duration_min, extra_laps, pit_energy_kwh)
    n1, n2 = best.n1, best.n2
    stints = (
        Stint(n1, best.lap1.energy_kwh, best.lap1.lap_time_s),
        Stint(n2, best.lap2.energy_kwh, best.lap2.lap_time_s),
    )
    total_laps = n1 + n2
    used = best.energy_used_kwh
    unused = energy_kwh + pit_energy_kwh - used
    notes = [
        note
        for c, stint, where in ((curve, stints[0], " before the stop"), (after, stints[1], " after the stop"))
        if (note := _held_at_top_note(c, stint, unused, where))
    ]
    if no_stop is None:
        notes.append("No plan without a stop fills the race on this energy.")
    elif total_laps != no_stop.laps:
        # Laps decide a race before time does: a shorter race with fewer laps is not a gain.
        fewer = total_laps < no_stop.laps
        notes.append(f"The stop {'costs' if fewer else 'gains'} {abs(total_laps - no_stop.laps)} lap"
                     f"{'s' if abs(total_laps - no_stop.laps) > 1 else ''}: {total_laps} laps with it against "
                     f"{no_stop.laps} without, so {'do not stop' if fewer else 'stop'} (the race-time difference "
                     "compares races of different lengths).")
    plan = StintPlan(
        laps=total_laps,
        energy_per_lap_kwh=used / total_laps,
        lap_time_s=(n1 * best.lap1.lap_time_s + n2 * best.lap2.lap_time_s) / total_laps,
        race_time_s=best.race_time_s,
        energy_used_kwh=used,
        energy_kwh=energy_kwh,
        duration_min=duration_min,
        extra_laps=extra_laps,
        stints=stints,
        pit_time_s=pit_time_s,
        pit_energy_kwh=pit_energy_kwh,
        delta_vs_no_stop_s=None if no_stop is None else best.race_time_s - no_stop.race_time_s,
        laps_vs_no_stop=None if no_stop is None else total_laps - no_stop.laps,
        no_stop=no_stop,
        notes=tuple(notes),
    )
    _verify(plan, duration_s, energy_kwh)
    return plan


# -- where the curve comes from -------------------------------------------------------------------
