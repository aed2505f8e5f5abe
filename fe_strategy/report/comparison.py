"""The pieces of the paper report's sections: rows (paper against ours), findings, and the batch's results.

* ``Row``: one printed number of the paper beside ours; ``Finding``: one finding of a figure, what ours
  shows and whether it shows it.  ``compare_row`` and ``paper_row`` make a row from a function that
  measures ours, ``measure_finding`` a finding; a number that cannot be measured raises ``NotAvailable``,
  which becomes the row's (or finding's) status.
* ``Context`` gives a section its study's summaries, solutions and energy fit (``StudyData``).
* Measures the sections share: two laps on one distance grid, points on an energy curve, the race plans.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fe_strategy.errors import UserError
from fe_strategy.report.paper_values import paper_value, printed

FLAG_PCT = 3.0                                  # differences above this (per cent or pp) are marked
PRINTED_CURVE_DOMAIN_KWH = (1.0, 2.0)           # assumed for the printed curves: the paper does not print it
WIDE_DOMAIN_KWH = (0.85, 2.05)                  # the printed curves stretched to reach an 88 s lap
CURVE_ENERGIES_KWH = (1.2, 1.4, 1.6, 1.8, 2.0)  # where our fitted curves are compared with the printed ones
COEFFICIENT_NAMES = ("E^4", "E^3", "E^2", "E", "1")

SECTION_STUDIES = {
    "4.1": "sec4.1_references",
    "4.2": "sec4.2_energy_sweep",
    "4.3.1": "sec4.3.1_soc_cases",
    "4.3.2": "sec4.3.2_thermal_caps",
    "4.3.3": "sec4.3.3_resistance",
    "4.4": "sec4.4_gen2_gen3",
}
SECTION_TITLES = {
    "4.1": "Reference performance (Table 5, fig. 5)",
    "4.2": "Performance with limited energy (fig. 6-10, eq. 54a)",
    "4.3.1": "Battery thermal behaviour without a thermal limit (fig. 11-14)",
    "4.3.2": "Thermal constraints (fig. 15-18)",
    "4.3.3": "Battery resistance (Table 6, fig. 19)",
    "4.4": "Gen2 against Gen3 (Table 7, fig. 20-23, eq. 54b-55)",
}


class NotAvailable(Exception):
    """A number or finding that cannot be computed: ``kind`` is failed, missing or n/a."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind, self.message = kind, message


@dataclass
class Row:
    label: str
    paper: float | None
    ours: float | None
    unit: str                       # "%": the difference is in percentage points
    decimals: int = 3
    note: str = ""
    status: str = "ok"              # ok, failed, missing, n/a
    why: str = ""                   # for a row that is not ok

    @property
    def difference(self) -> float | None:
        """Per cent of the paper's value; percentage points when the unit is %."""
        if self.status != "ok" or self.ours is None or self.paper is None:
            return None
        if self.unit == "%":
            return self.ours - self.paper
        if self.paper == 0:
            return None
        return (self.ours - self.paper) / abs(self.paper) * 100.0

    @property
    def flagged(self) -> bool:
        d = self.difference
        return d is not None and abs(d) > FLAG_PCT

    def to_dict(self) -> dict:
        return {"label": self.label, "paper": self.paper, "ours": self.ours, "unit": self.unit,
                "difference": self.difference, "status": self.status, "why": self.why, "note": self.note}


@dataclass
class Finding:
    figure: str
    paper: str                      # the paper's finding, one line
    ours: str = ""                  # what ours shows, with numbers and the criterion
    verdict: str = "no"             # yes, no, partly, failed, missing
    figures: list[Path] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"figure": self.figure, "paper": self.paper, "ours": self.ours, "verdict": self.verdict,
                "figures": [str(p) for p in self.figures]}


def compare_row(label: str, paper: float | None, unit: str, measure: Callable[[], float], decimals: int = 3,
                note: str = "") -> Row:
    """The row of ``label``: the paper's number beside ``measure()``, or why ours is not a number."""
    try:
        ours = measure()
    except NotAvailable as exc:
        return Row(label, paper, None, unit, decimals, note, exc.kind, exc.message)
    if ours is None or not math.isfinite(float(ours)):
        return Row(label, paper, None, unit, decimals, note, "n/a", "not a finite number")
    return Row(label, paper, float(ours), unit, decimals, note)


def paper_row(label: str, key: str, measure: Callable[[], float], decimals: int = 3, note: str = "") -> Row:
    """``compare_row`` with the paper's number and unit from paper_values.toml at ``key``."""
    value = paper_value(key)
    return compare_row(label, value.value, value.unit, measure, decimals, note)


def measure_finding(figure: str, paper: str, measure: Callable[[], tuple[str, str]]) -> Finding:
    """The finding of ``figure``: what ``measure()`` says ours shows and its verdict, or why it cannot say."""
    try:
        ours, verdict = measure()
    except NotAvailable as exc:
        return Finding(figure, paper, exc.message, exc.kind)
    return Finding(figure, paper, ours, verdict)


def yes_if(cond: bool) -> str:
    return "yes" if cond else "no"


def fmt_or_dash(value: float | None, decimals: int = 3) -> str:
    if value is None or not math.isfinite(value):
        return "-"
    return f"{value:.{decimals}f}"


# ---------------------------------------------------------------------------------------------------
# The results of the batch


class StudyData:
    """Summaries, solutions (loaded once) and the energy fit (``EnergyFit`` or None) of one study."""

    def __init__(self, result, energy_fit=None):
        self.result = result
        self.energy_fit = energy_fit
        self.name = result.name
        self.path = result.out
        self._summaries = {s.case_id: s for s in result.summaries}
        self._solutions: dict[str, Any] = {}

    def summary(self, case_id: str):
        s = self._summaries.get(case_id)
        if s is None:
            raise NotAvailable("missing", f"case {case_id} is not in study {self.name}")
        if not s.ok:
            raise NotAvailable("failed", f"case {case_id} {s.status}: {s.message}")
        return s

    def sol(self, case_id: str):
        self.summary(case_id)
        if case_id not in self._solutions:
            from fe_strategy.study import store as results

            try:
                self._solutions[case_id] = results.load_solution(self.path, case_id)
            except UserError as exc:
                raise NotAvailable("failed", str(exc)) from None
        return self._solutions[case_id]

    def ok_ids(self, case_ids) -> list[str]:
        return [c for c in case_ids if c in self._summaries and self._summaries[c].ok]

    def not_ok(self, case_ids) -> list[str]:
        return [c for c in case_ids if c not in self._summaries or not self._summaries[c].ok]

    def spec(self, case_id: str) -> dict:
        return self.summary(case_id).spec

    @property
    def fit(self):
        fitted = self.energy_fit
        if fitted is None or fitted.fit is None:
            why = "its fit failed (see above)" if fitted is not None and fitted.error else \
                "no energy sweep in the study"
            raise NotAvailable("failed", f"no energy fit for {self.name}: {why}")
        return fitted.fit

    def car(self, case_id: str):
        for case in self.result.study.cases:
            if case.case_id == case_id:
                return case.car
        raise NotAvailable("missing", f"case {case_id} is not in study {self.name}")


class Context:
    """The batch's studies by name; ``fits``: study name -> its ``EnergyFit``."""

    def __init__(self, batch, fits: dict | None = None):
        self.batch = batch
        fits = fits or {}
        self.by_name = {r.name: StudyData(r, fits.get(r.name)) for r in batch.studies}

    def section(self, key: str) -> StudyData:
        name = SECTION_STUDIES[key]
        data = self.by_name.get(name)
        if data is None:
            raise NotAvailable("missing", f"study {name} (sec. {key}) is not in this batch")
        return data


def sweep_caps(ctx: Context, key: str) -> list[tuple[str, float | None]]:
    """(case id, energy cap) of the energy sweep of section ``key``'s study (none if it is not run)."""
    try:
        data = ctx.section(key)
    except NotAvailable:
        return []
    out = []
    from fe_strategy.study.batch import energy_grid_ids

    for cid in energy_grid_ids(data.result.study):
        try:
            case = data.result.study.case(cid)
        except KeyError:        # a batch run on a subset of the cases (run_batch(only=...))
            continue
        out.append((cid, case.fields.get("energy_cap_kwh")))
    return out


# ---------------------------------------------------------------------------------------------------
# Measures the sections share


def interp_on(sol_a, sol_b, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Channel ``name`` of both solutions on the nodes of ``sol_a`` (distance s)."""
    s = sol_a.channels["s"]
    return s, np.asarray(sol_a.channels[name], float), np.interp(s, sol_b.channels["s"], sol_b.channels[name])


def max_lateral_difference_m(a, b) -> float:
    """Largest distance between the racing lines of two laps, m (lateral offsets on a's nodes)."""
    _, n1, n2 = interp_on(a, b, "n")
    return float(np.max(np.abs(n1 - n2)))


def entropic_sign(car, soc: float) -> float:
    """Sign of the battery's entropic coefficient dU/dT at ``soc``."""
    from fe_strategy.model import battery

    return float(np.sign(float(battery.entropic_coefficient(car, float(soc)))))


def printed_curve(coefficients, domain=PRINTED_CURVE_DOMAIN_KWH):
    """A printed quartic as an EnergyCurve over ``domain`` (kWh)."""
    from fe_strategy.strategy.energy_curve import EnergyCurve

    return EnergyCurve(coefficients, domain, source="the paper's printed curve")


def curve_at(curve, e: float) -> float:
    """Lap time of ``curve`` at ``e`` kWh, s; n/a outside its fitted domain."""
    from fe_strategy.strategy.energy_curve import CurveDomainError

    try:
        return float(curve.lap_time_s(e))
    except CurveDomainError:
        lo, hi = curve.domain_kwh
        raise NotAvailable("n/a", f"{e:g} kWh is outside our fitted domain {lo:.3g}-{hi:.3g} kWh") from None


def energy_for(curve, t: float) -> float:
    """Energy per lap in kWh that ``curve`` needs for a ``t`` s lap; n/a where it never reaches it."""
    try:
        return float(curve.energy_for_lap_time(t))
    except UserError as exc:
        raise NotAvailable("n/a", f"{t:g} s not reached on the curve ({exc})") from None


def race_plans(curve) -> tuple[Any, Any]:
    """The race plans of eq. 54b (no stop) and eq. 55 (one fast-charge stop) on ``curve``."""
    from fe_strategy.strategy.stint_plan import plan_race, plan_race_with_stop

    race_kwh = printed("race_plan.race_energy")
    try:
        # By keyword: the with-stop plan must be the same race as the no-stop plan (docs/decisions.md).
        return plan_race(curve, race_kwh), plan_race_with_stop(curve, race_kwh,
                                                               pit_energy_kwh=printed("race_plan.pit_energy"),
                                                               pit_time_s=printed("race_plan.pit_time"))
    except UserError as exc:
        raise NotAvailable("n/a", f"race plan not possible on this curve ({exc})") from None


def curve_rows(label: str, key: str, get_fit: Callable[[], Any]) -> list[Row]:
    """Rows of a printed quartic (paper_values.toml ``key``) against our fit: its coefficients, then its lap
    times at CURVE_ENERGIES_KWH (the printed curve evaluated there)."""
    coefficients = printed(key)
    rows = []
    for i, (name, c) in enumerate(zip(COEFFICIENT_NAMES, coefficients, strict=True)):
        def coef(i=i):
            curve = get_fit().curve
            if curve.degree != 4:
                raise NotAvailable("n/a", f"our fit has degree {curve.degree}")
            return curve.coefficients[i]
        rows.append(compare_row(f"{label} coefficient of {name}", c, "", coef, 4,
                                "coefficients of a quartic are ill-conditioned: compare the lap times below"))
    pc = printed_curve(coefficients)
    for e in CURVE_ENERGIES_KWH:
        rows.append(compare_row(f"{label} lap time at {e:g} kWh [s]", round(pc.polynomial_s(e), 2), "s",
                                lambda e=e: curve_at(get_fit().curve, e), 2, "the printed curve evaluated"))
    return rows
