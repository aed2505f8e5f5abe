"""The side-by-side report of a paper batch (``fe-strategy batch studies/paper/``): paper against ours.

``write_report(batch)`` writes ``OUT_DIR/report.md`` (``report_k<K>.md`` for a ``--mesh-intervals K`` run)
and the figures (``figures/``, ``figures_k<K>/``) from the batch's results files:

* for every number the paper prints in sec. 4 (Tables 5, 6, 7, the eq. 54a coefficients and the Gen3
  curve, the thermal-cap lap times, the race plans, the temperature rises of sec. 4.3.1) a row with the
  paper's value, ours and the difference (per cent; percentage points for quantities that are per
  cents); a case that is not a result shows as failed, never as a number;
* for every figure of sec. 4 the paper's finding in one line, what ours shows (numbers measured on the
  solutions, with the criterion used) and whether it shows the finding;
* the wall time, cases solved and reused per section, the conditions assumed (from each study's
  description), the calibrated car parameters, and the commit it was run at.

The paper's numbers are in ``SECTIONS`` below, keyed by the study names of ``studies/paper/``; the
findings are measured, never written in.  A section whose study is not in the batch is listed as not run.
"""

from __future__ import annotations

import math
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fe_strategy.errors import UserError

# ---------------------------------------------------------------------------------------------------
# The paper's printed values (sec. 4 of ../shared/paper/fe-energy-thermal-ocp.md)

GEN2_CURVE = (2.717, -20.53, 64.13, -97.43, 139.6)      # eq. 54a
GEN3_CURVE = (3.063, -22.32, 67.24, -100.1, 138.3)      # sec. 4.4
PRINTED_DOMAIN_KWH = (1.0, 2.0)                         # the paper does not print the fitted range (race plans)
WIDE_DOMAIN_KWH = (0.85, 2.05)                          # for the 88 s comparison (Gen3 needs 0.92 kWh there)
CURVE_ENERGIES_KWH = (1.2, 1.4, 1.6, 1.8, 2.0)          # where the curves are compared
RACE_ENERGY_KWH = 51.0                                  # eq. 54b
PIT_ENERGY_KWH, PIT_TIME_S = 4.0, 30.0                  # eq. 55
FLAG_PCT = 3.0                                          # differences above this are marked

TORQUE_TOL_NM = 5.0
BIND_TOL_K = 0.02                                       # a delta-T cap within this counts as reached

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


# ---------------------------------------------------------------------------------------------------
# Rows and findings


@dataclass
class Row:
    label: str
    paper: float | None
    ours: float | None
    unit: str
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


@dataclass
class SectionReport:
    key: str
    title: str
    study_name: str
    ran: bool = False
    description: str = ""
    results_file: str = ""
    wall_s: float = 0.0
    solver_time_s: float = 0.0
    n_cases: int = 0
    solved: int = 0
    reused: int = 0
    failed: list[tuple[str, str, str]] = field(default_factory=list)   # (case id, status, message)
    fit_error: str | None = None
    rows: list[Row] = field(default_factory=list)
    findings: list[Finding] = field(default_factory=list)
    figures: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


@dataclass
class WrittenReport:
    path: Path
    figures: list[Path]
    notes: list[str]
    sections: list[SectionReport]


# ---------------------------------------------------------------------------------------------------
# Access to the results of one study


class StudyData:
    """Summaries, solutions (loaded once) and the energy fit of one study of the batch."""

    def __init__(self, result):
        self.result = result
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
            from fe_strategy import results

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
        if self.result.fit is None:
            why = "its fit failed (see above)" if self.result.fit_error else "no energy sweep in the study"
            raise NotAvailable("failed", f"no energy fit for {self.name}: {why}")
        return self.result.fit

    def car(self, case_id: str):
        for case in self.result.study.cases:
            if case.case_id == case_id:
                return case.car
        raise NotAvailable("missing", f"case {case_id} is not in study {self.name}")


class Context:
    def __init__(self, batch):
        self.batch = batch
        self.by_name = {r.name: StudyData(r) for r in batch.studies}

    def section(self, key: str) -> StudyData:
        name = SECTION_STUDIES[key]
        data = self.by_name.get(name)
        if data is None:
            raise NotAvailable("missing", f"study {name} (sec. {key}) is not in this batch")
        return data


def _row(label: str, paper: float | None, unit: str, fn: Callable[[], float], decimals: int = 3,
         note: str = "") -> Row:
    try:
        ours = fn()
    except NotAvailable as exc:
        return Row(label, paper, None, unit, decimals, note, exc.kind, exc.message)
    if ours is None or not math.isfinite(float(ours)):
        return Row(label, paper, None, unit, decimals, note, "n/a", "not a finite number")
    return Row(label, paper, float(ours), unit, decimals, note)


def _finding(figure: str, paper: str, fn: Callable[[], tuple[str, str]]) -> Finding:
    try:
        ours, verdict = fn()
    except NotAvailable as exc:
        return Finding(figure, paper, exc.message, exc.kind)
    return Finding(figure, paper, ours, verdict)


def _yes(cond: bool) -> str:
    return "yes" if cond else "no"


# ---------------------------------------------------------------------------------------------------
# Measures on solutions


def _interp_on(sol_a, sol_b, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Channel ``name`` of both solutions on the nodes of ``sol_a`` (distance s)."""
    s = sol_a.channels["s"]
    return s, np.asarray(sol_a.channels[name], float), np.interp(s, sol_b.channels["s"], sol_b.channels[name])


def lac_fraction(sol) -> float:
    return sol.lift_and_coast_m(TORQUE_TOL_NM) / float(sol.channels["s"][-1])


def paddle_m(sol) -> float:
    """Distance with the regen paddle pressed (torque_regen below -5 N m)."""
    return sol.integrate_s((np.asarray(sol.channels["torque_regen"]) < -TORQUE_TOL_NM).astype(float))


def time_mean(sol, values) -> float:
    return sol.integrate_t(np.asarray(values, float)) / sol.lap_time_s


def heat_w(sol) -> np.ndarray:
    return np.asarray(sol.channels["q_irr"], float) + np.asarray(sol.channels["q_rev"], float)


def _drive_power(sol) -> tuple[np.ndarray, float]:
    ch = sol.channels
    p = np.asarray(ch["power_drive_ress"] if "power_drive_ress" in ch else ch["power_drive"], float)
    limit = float(np.max(ch["power_ress_max"])) if "power_ress_max" in ch else float(np.max(p))
    return p, max(limit, 1.0)


def release(sol) -> tuple[float, float]:
    """Drive-power release: (distance in m over which the drive power falls, mean fall rate in % of the
    power limit per m).  A sharp lift falls fast over a short distance; a gentle release slowly over a
    long one."""
    s = np.asarray(sol.channels["s"], float)
    p, limit = _drive_power(sol)
    dp = np.diff(p) / np.maximum(np.diff(s), 1e-9) / limit           # per m, in units of the limit
    falling = (dp < -1e-3) & (p[:-1] > 0.02 * limit)
    ds = np.diff(s)
    dist = float(np.sum(ds[falling]))
    rate = float(np.sum(-dp[falling] * ds[falling]) / dist * 100.0) if dist > 0 else 0.0
    return dist, rate


def accel(sol) -> np.ndarray:
    ch = sol.channels
    if "ax" in ch:
        return np.asarray(ch["ax"], float)
    u = np.asarray(ch["u"], float)
    return u * np.gradient(u, ch["s"])


def front_regen_kwh(sol) -> float:
    ch = sol.channels
    if "power_motor_front" not in ch:
        return 0.0
    return sol.integrate_t(np.maximum(-np.asarray(ch["power_motor_front"], float), 0.0)) / 3.6e6


def _mean_signed(sol, values, mask) -> float:
    w = np.where(mask, 1.0, 0.0)
    t = sol.integrate_t(w)
    return sol.integrate_t(np.where(mask, values, 0.0)) / t if t > 0 else 0.0


def entropic_sign(car, soc: float) -> float:
    from fe_strategy.model import battery

    return float(np.sign(float(battery.entropic_coefficient(car, float(soc)))))


def _curve_at(curve, e: float) -> float:
    from fe_strategy.analysis.fit import CurveDomainError

    try:
        return float(curve.lap_time_s(e))
    except CurveDomainError:
        lo, hi = curve.domain_kwh
        raise NotAvailable("n/a", f"{e:g} kWh is outside our fitted domain {lo:.3g}-{hi:.3g} kWh") from None


def _energy_for(curve, t: float) -> float:
    try:
        return float(curve.energy_for_lap_time(t))
    except UserError as exc:
        raise NotAvailable("n/a", f"{t:g} s not reached on the curve ({exc})") from None


def printed_curve(coefficients, domain=PRINTED_DOMAIN_KWH):
    from fe_strategy.analysis.fit import EnergyCurve

    return EnergyCurve(coefficients, domain, source="the paper's printed curve")


def _plans(curve) -> tuple[Any, Any]:
    from fe_strategy.analysis.raceplan import plan_race, plan_race_with_stop

    try:
        # Keywords: positionally the pit energy and time landed in duration_min and extra_laps (a 4-minute
        # race plus 30 laps), which happened to reproduce the paper's numbers on its printed curve.
        return plan_race(curve, RACE_ENERGY_KWH), plan_race_with_stop(curve, RACE_ENERGY_KWH,
                                                                       pit_energy_kwh=PIT_ENERGY_KWH,
                                                                       pit_time_s=PIT_TIME_S)
    except UserError as exc:
        raise NotAvailable("n/a", f"race plan not possible on this curve ({exc})") from None


def _fmt(value: float | None, decimals: int = 3) -> str:
    if value is None or not math.isfinite(value):
        return "-"
    return f"{value:.{decimals}f}"


# ---------------------------------------------------------------------------------------------------
# Sections


def section_4_1(ctx: Context) -> tuple[list[Row], list[Finding]]:
    d = lambda: ctx.section("4.1")  # noqa: E731
    rows = []
    for cid, ref, energy, dt, lap in (("ref1", "Ref 1 (200 kW)", 2.03, 1.558, 80.48),
                                      ("ref2", "Ref 2 (250 kW)", 2.26, 2.071, 78.57)):
        rows.append(_row(f"{ref}: energy used [kWh]", energy, "kWh", lambda c=cid: d().summary(c).energy_kwh))
        rows.append(_row(f"{ref}: temperature rise [K]", dt, "K", lambda c=cid: d().summary(c).delta_t_k))
        rows.append(_row(f"{ref}: lap time [s]", lap, "s", lambda c=cid: d().summary(c).lap_time_s, 2))
    rows.append(_row("Ref 2 faster than Ref 1 [s]", 1.91, "s",
                     lambda: d().summary("ref1").lap_time_s - d().summary("ref2").lap_time_s, 2))
    rows.append(_row("Ref 2 faster than Ref 1 [%]", 2.37, "%",
                     lambda: (1 - d().summary("ref2").lap_time_s / d().summary("ref1").lap_time_s) * 100, 2))
    rows.append(_row("Ref 2 extra energy [kWh]", 0.23, "kWh",
                     lambda: d().summary("ref2").energy_kwh - d().summary("ref1").energy_kwh))
    rows.append(_row("Ref 2 extra energy [%]", 11.3, "%",
                     lambda: (d().summary("ref2").energy_kwh / d().summary("ref1").energy_kwh - 1) * 100, 1))
    rows.append(_row("largest racing-line difference, Ref 1 vs Ref 2 [m]", 0.5, "m",
                     lambda: _max_dn(d().sol("ref1"), d().sol("ref2")), 2, "near turn 2 in the paper"))

    def lines():
        a, b = d().sol("ref1"), d().sol("ref2")
        s, n1, n2 = _interp_on(a, b, "n")
        k = int(np.argmax(np.abs(n1 - n2)))
        dn = float(np.abs(n1 - n2)[k])
        return (f"largest lateral difference {dn:.2f} m at s = {s[k]:.0f} m, mean {np.mean(np.abs(n1 - n2)):.2f} m "
                "(criterion: below 1 m)"), _yes(dn < 1.0)

    def high_speed():
        a, b = d().sol("ref1"), d().sol("ref2")
        s, t1, t2 = _interp_on(a, b, "t")
        gain = np.diff(t1 - t2)                       # time Ref 2 gains per interval
        fast = np.asarray(a.channels["u"], float)[1:] > 50.0
        total = float(np.sum(gain))
        share = float(np.sum(gain[fast])) / total * 100.0 if total > 0 else float("nan")
        return (f"Ref 2 gains {total:.2f} s, {_fmt(share, 0)} % of it where Ref 1 is above 50 m/s "
                f"({np.mean(fast) * 100:.0f} % of the lap's distance) (criterion: more than half)"), \
            _yes(math.isfinite(share) and share > 50.0)

    def hotter():
        a, b = d().summary("ref1"), d().summary("ref2")
        return f"delta-T {a.delta_t_k:.3f} K (200 kW) against {b.delta_t_k:.3f} K (250 kW)", \
            _yes(b.delta_t_k > a.delta_t_k)

    findings = [
        _finding("fig. 5a, b, d", "More power hardly changes the racing line: at most 0.5 m apart (turn 2).", lines),
        _finding("fig. 5c", "The 250 kW car gains its time above about 50 m/s.", high_speed),
        _finding("sec. 4.1", "With 50 kW more the battery temperature rises higher.", hotter),
    ]
    return rows, findings


def _max_dn(a, b) -> float:
    _, n1, n2 = _interp_on(a, b, "n")
    return float(np.max(np.abs(n1 - n2)))


def _curve_rows(label: str, printed, get_curve) -> list[Row]:
    rows = []
    names = ("E^4", "E^3", "E^2", "E", "1")
    for i, (name, c) in enumerate(zip(names, printed, strict=True)):
        def coef(i=i):
            curve = get_curve().curve
            if curve.degree != 4:
                raise NotAvailable("n/a", f"our fit has degree {curve.degree}")
            return curve.coefficients[i]
        rows.append(_row(f"{label} coefficient of {name}", c, "", coef, 4,
                         "coefficients of a quartic are ill-conditioned: compare the lap times below"))
    pc = printed_curve(printed)
    for e in CURVE_ENERGIES_KWH:
        rows.append(_row(f"{label} lap time at {e:g} kWh [s]", round(pc.polynomial_s(e), 2), "s",
                         lambda e=e: _curve_at(get_curve().curve, e), 2, "the printed curve evaluated"))
    return rows


def section_4_2(ctx: Context) -> tuple[list[Row], list[Finding]]:
    d = lambda: ctx.section("4.2")  # noqa: E731
    rows = _curve_rows("eq. 54a (Gen2)", GEN2_CURVE, lambda: d().fit)
    rows.append(_row("eq. 54a fit rmse [s]", None, "s", lambda: d().fit.curve.rmse_s, 3, "not printed"))
    caps = _sweep_caps(ctx, "4.2")

    def speed_cut():
        a, b = d().sol("enone"), d().sol("e1.4")
        s, u0, u1 = _interp_on(a, b, "u")
        loss = u0 - u1
        hi, lo = u0 >= np.quantile(u0, 0.75), u0 <= np.quantile(u0, 0.5)
        return (f"1.4 kWh against unlimited: mean speed loss {np.mean(loss[hi]):.2f} m/s on the fastest quarter of "
                f"the lap, {np.mean(loss[lo]):.2f} m/s on the slower half; top speed {np.max(u0):.1f} -> "
                f"{np.max(u1):.1f} m/s"), _yes(np.mean(loss[hi]) > np.mean(loss[lo]))

    def lac_gap():
        a, b = d().sol("enone"), d().sol("e1.4")
        la, lb = a.lift_and_coast_m(TORQUE_TOL_NM), b.lift_and_coast_m(TORQUE_TOL_NM)
        return f"lift-and-coast {la:.0f} m unlimited, {lb:.0f} m at 1.4 kWh", _yes(lb > la)

    def lac_grows():
        pts = []
        for cid, cap in caps:
            if cap is not None and cid in d().ok_ids([cid]):
                pts.append((cap, lac_fraction(d().sol(cid))))
        if len(pts) < 2:
            raise NotAvailable("failed", "fewer than two energy-capped results")
        pts.sort()
        fr = [f for _, f in pts]
        mono = all(fr[i] >= fr[i + 1] - 0.01 for i in range(len(fr) - 1))
        text = ", ".join(f"{c:g}: {f * 100:.0f} %" for c, f in pts)
        return f"lift-and-coast share of the lap by cap [kWh]: {text} (criterion: grows as the cap falls, 1 % slack)", \
            _yes(mono)

    def lac_half():
        below = [(cap, cid) for cid, cap in caps if cap is not None and cap < 1.4 - 1e-9]
        if not below:
            raise NotAvailable("missing", "no cap below 1.4 kWh in the sweep")
        ok = [(cap, cid) for cap, cid in below if cid in d().ok_ids([cid])]
        if not ok:
            raise NotAvailable("failed", "no result below 1.4 kWh")
        fr = [(cap, lac_fraction(d().sol(cid))) for cap, cid in sorted(ok)]
        text = ", ".join(f"{c:g} kWh: {f * 100:.0f} %" for c, f in fr)
        n_half = sum(f > 0.5 for _, f in fr)
        return f"lift-and-coast share below 1.4 kWh: {text}", \
            "yes" if n_half == len(fr) else "partly" if n_half else "no"

    def paddle():
        m = paddle_m(d().sol("enone"))
        return f"regen paddle pressed over {m:.0f} m of the unlimited lap", _yes(m > 0)

    def lines():
        a, b = d().sol("enone"), d().sol("e1.4")
        _, n0, n1 = _interp_on(a, b, "n")
        dn = np.abs(n0 - n1)
        wider = float(np.mean(np.abs(n1)) - np.mean(np.abs(n0)))
        return (f"1.4 kWh against unlimited: largest lateral difference {np.max(dn):.2f} m, mean {np.mean(dn):.2f} m; "
                f"mean |n| {wider:+.2f} m with less energy (criterion: minor, largest below 1.5 m)"), \
            _yes(float(np.max(dn)) < 1.5)

    def smooth():
        fit = d().fit
        curve = fit.curve
        lo, hi = curve.domain_kwh
        return (f"quartic through {curve.n_points} binding caps on {lo:.3g}-{hi:.3g} kWh, rmse "
                f"{(curve.rmse_s or 0) * 1e3:.1f} ms, {'decreasing' if curve.is_decreasing() else 'not monotone'} "
                "(criterion: rmse below 50 ms and decreasing)"), \
            _yes((curve.rmse_s or 0) < 0.05 and curve.is_decreasing())

    findings = [
        _finding("fig. 6", "Less energy cuts speed mostly on the high-speed sections.", speed_cut),
        _finding("fig. 7", "Under an energy cap a gap opens between drive and brake torque: lift-and-coast.", lac_gap),
        _finding("fig. 8b", "Lift-and-coast grows as the energy cap is lowered.", lac_grows),
        _finding("fig. 8", "Below 1.4 kWh the car lifts and coasts over more than half of the lap.", lac_half),
        _finding("fig. 8a", "Even unlimited, the regen paddle is used (as brake bias).", paddle),
        _finding("fig. 9", "Energy limits change the racing line only slightly (a little wider).", lines),
        _finding("fig. 10", "Lap time against energy per lap is a smooth, regular quartic (eq. 54a).", smooth),
    ]
    return rows, findings


def _sweep_caps(ctx: Context, key: str) -> list[tuple[str, float | None]]:
    try:
        data = ctx.section(key)
    except NotAvailable:
        return []
    out = []
    from fe_strategy.batch import energy_grid_ids

    for cid in energy_grid_ids(data.result.study):
        try:
            case = data.result.study.case(cid)
        except KeyError:        # a batch run on a subset of the cases (run_batch(only=...))
            continue
        out.append((cid, case.fields.get("energy_cap_kwh")))
    return out


def section_4_3_1(ctx: Context) -> tuple[list[Row], list[Finding]]:
    d = lambda: ctx.section("4.3.1")  # noqa: E731
    rows = [
        _row("SOC 10 % from 35 C: temperature rise [K]", 4.8, "K", lambda: d().summary("soc0.1_tb35").delta_t_k, 2,
             "cooling_scale is calibrated on this number"),
        _row("SOC 100 % from 35 C: temperature rise [K]", 0.5, "K", lambda: d().summary("soc1_tb35").delta_t_k, 2),
        _row("ratio of the two rises", 9.0, "", lambda: d().summary("soc0.1_tb35").delta_t_k
             / d().summary("soc1_tb35").delta_t_k, 1, "the paper's 4.8 / 0.5 is 9.6; it says 9"),
        _row("SOC 10 % from 55 C: temperature rise [K]", 3.5, "K", lambda: d().summary("soc0.1_tb55").delta_t_k, 2,
             "cooling_scale is calibrated on this number"),
    ]
    socs = (("soc1_tb25", 1.0), ("soc0.5_tb25", 0.5), ("soc0.1_tb25", 0.1))

    def fig11():
        ids = ("fig11_none", "fig11_e1.8", "fig11_e1.6", "fig11_e1.4")
        pts = sorted((d().summary(c).energy_kwh, d().summary(c).delta_t_k) for c in d().ok_ids(ids))
        if len(pts) < 2:
            raise NotAvailable("failed", f"fewer than two results among {', '.join(ids)}")
        mono = all(pts[i][1] <= pts[i + 1][1] + 1e-3 for i in range(len(pts) - 1))
        text = ", ".join(f"{e:.2f} kWh: {t:.3f} K" for e, t in pts)
        return f"SOC 95 %: {text}", _yes(mono)

    def heat():
        vals = [(soc, time_mean(d().sol(c), np.abs(heat_w(d().sol(c)))) / 1e3) for c, soc in socs]
        text = ", ".join(f"SOC {soc * 100:.0f} %: {q:.2f} kW" for soc, q in vals)
        order = [q for _, q in vals]    # SOC 100, 50, 10
        return f"time-mean |Qirr + Qrev|: {text} (criterion: grows as SOC falls)", \
            _yes(order[0] < order[1] < order[2])

    def current():
        vals = [(soc, float(np.max(d().sol(c).channels["current"])), float(np.min(d().sol(c).channels["current"])))
                for c, soc in socs]
        text = ", ".join(f"SOC {soc * 100:.0f} %: {hi:.0f} / {lo:.0f} A" for soc, hi, lo in vals)
        his, los = [v[1] for v in vals], [v[2] for v in vals]
        return f"peak discharge / charge current: {text}", \
            _yes(his[0] < his[1] < his[2] and los[0] > los[1] > los[2])

    def rev_sign():
        parts, follows, text_dir = [], [], []
        for c, soc in socs:
            sol = d().sol(c)
            sgn = entropic_sign(d().car(c), soc)
            p = np.asarray(sol.channels["power_ress"], float)
            q = np.asarray(sol.channels["q_rev"], float)
            prop, regen = _mean_signed(sol, q, p > 1e3), _mean_signed(sol, q, p < -1e3)
            parts.append(f"SOC {soc * 100:.0f} % (dU/dT {'+' if sgn > 0 else '-'}): Qrev {prop / 1e3:+.2f} kW "
                         f"propelling, {regen / 1e3:+.2f} kW regenerating")
            # Eq. 46 as printed: Qrev = -I T dU/dT, so while propelling (I > 0) its sign is -sign(dU/dT).
            follows.append(np.sign(prop) == -sgn and np.sign(regen) == sgn)
            text_dir.append(np.sign(prop) == sgn and np.sign(regen) == -sgn)
        flips = all(follows) or all(text_dir)
        which = ("eq. 46 as printed (Qrev = -I T dU/dT: at 50 % SOC it lowers the heat while propelling), the "
                 "opposite of the paper's text" if all(follows) else
                 "the paper's text (at 50 % SOC it raises the heat while propelling)" if all(text_dir) else
                 "neither eq. 46 nor the text at every SOC")
        return "; ".join(parts) + f"; the sign follows {which}", "yes" if flips else "no"

    def start_temp():
        a, b = d().summary("soc0.1_tb35"), d().summary("soc0.1_tb55")
        return f"SOC 10 %: {a.delta_t_k:.2f} K from 35 C, {b.delta_t_k:.2f} K from 55 C", \
            _yes(b.delta_t_k < a.delta_t_k)

    def low_soc_hot():
        a, b = d().summary("soc1_tb35"), d().summary("soc0.1_tb35")
        return f"from 35 C: {a.delta_t_k:.2f} K at SOC 100 %, {b.delta_t_k:.2f} K at SOC 10 % (criterion: more " \
            "than 3 times)", \
            _yes(b.delta_t_k > 3 * a.delta_t_k)

    findings = [
        _finding("fig. 11", "More energy per lap, higher battery temperature rise.", fig11),
        _finding("fig. 12", "Heat generation is higher at lower SOC.", heat),
        _finding("fig. 13", "The current is larger at lower SOC, both discharging and charging.", current),
        _finding("fig. 12", "The reversible heat's sign follows the entropic coefficient (its sign changes with SOC).",
                 rev_sign),
        _finding("fig. 14a", "From 35 C the 10 % SOC lap heats the battery many times more than the 100 % lap "
                 "(4.8 K against 0.5 K).", low_soc_hot),
        _finding("fig. 14b", "A hotter start (55 C) lowers the rise: more cooling.", start_temp),
    ]
    return rows, findings


def section_4_3_2(ctx: Context) -> tuple[list[Row], list[Finding]]:
    d = lambda: ctx.section("4.3.2")  # noqa: E731
    rows = [
        _row("no thermal limit: temperature rise [K]", 0.82, "K", lambda: d().summary("dtnone").delta_t_k, 3),
        _row("no thermal limit: lap time [s]", 81.59, "s", lambda: d().summary("dtnone").lap_time_s, 2),
        _row("delta-T <= 0.67 K: lap time [s]", 81.89, "s", lambda: d().summary("dt0.67").lap_time_s, 2),
        _row("delta-T <= 0.48 K: lap time [s]", 83.01, "s", lambda: d().summary("dt0.48").lap_time_s, 2),
        _row("delta-T <= 0.67 K: lap time over the unlimited [s]", round(81.89 - 81.59, 2), "s",
             lambda: d().summary("dt0.67").lap_time_s - d().summary("dtnone").lap_time_s, 2),
        _row("delta-T <= 0.48 K: lap time over the unlimited [s]", round(83.01 - 81.59, 2), "s",
             lambda: d().summary("dt0.48").lap_time_s - d().summary("dtnone").lap_time_s, 2),
    ]
    for cid, cap in (("dt0.67", 0.67), ("dt0.48", 0.48)):
        rows.append(_row(f"{cid}: temperature rise reached [K]", cap, "K", lambda c=cid: d().summary(c).delta_t_k, 3,
                         "the cap; the paper's caps bind"))
    for cid in ("dtnone", "dt0.67", "dt0.48"):
        rows.append(_row(f"{cid}: energy used [kWh]", 1.6, "kWh", lambda c=cid: d().summary(c).energy_kwh, 3,
                         "every solution uses the full 1.6 kWh"))
    caps = ("dtnone", "dt0.75", "dt0.67", "dt0.58", "dt0.48")

    def curve():
        pts = []
        for cid in d().ok_ids(caps):
            s = d().summary(cid)
            pts.append((s.delta_t_k, s.lap_time_s))
        if len(pts) < 2:
            raise NotAvailable("failed", "fewer than two results")
        pts.sort()
        mono = all(pts[i][1] >= pts[i + 1][1] - 1e-3 for i in range(len(pts) - 1))
        return "lap time against the rise reached: " + ", ".join(f"{t:.3f} K: {lap:.2f} s" for t, lap in pts), \
            _yes(mono)

    def gentle():
        vals = [(cid, *release(d().sol(cid))) for cid in d().ok_ids(("dtnone", "dt0.67", "dt0.48"))]
        if len(vals) < 2 or vals[0][0] != "dtnone":
            raise NotAvailable("failed", "the unlimited case or every capped case is not a result")
        text = ", ".join(f"{cid}: {dist:.0f} m at {rate:.2f} %/m" for cid, dist, rate in vals)
        base, tight = vals[0], vals[-1]
        ok = tight[1] > base[1] and tight[2] < base[2]
        mono = all(vals[i][1] <= vals[i + 1][1] for i in range(len(vals) - 1))
        return (f"drive-power release distance and mean rate (of the power limit): {text} (criterion: the tightest cap "
                "releases over a longer distance at a lower rate than the unlimited lap"
                f"{'; longer the tighter the cap' if mono else ''})"), _yes(ok)

    def speed():
        a = d().sol("dtnone")
        ids = d().ok_ids(("dt0.48", "dt0.58", "dt0.67"))
        if not ids:
            raise NotAvailable("failed", "no capped result")
        b = d().sol(ids[0])
        vmax_a, vmax_b = float(np.max(a.channels["u"])), float(np.max(b.channels["u"]))
        dec_a, dec_b = float(-np.min(accel(a))), float(-np.min(accel(b)))
        return (f"{ids[0]} against unlimited: top speed {vmax_a:.1f} -> {vmax_b:.1f} m/s, peak braking {dec_a:.1f} -> "
                f"{dec_b:.1f} m/s^2 (criterion: lower top speed, braking within 10 %)"), \
            _yes(vmax_b < vmax_a and dec_b >= 0.9 * dec_a)

    def full_energy():
        vals = [(cid, d().summary(cid).energy_kwh) for cid in d().ok_ids(caps)]
        if not vals:
            raise NotAvailable("failed", "no result")
        return "energy used: " + ", ".join(f"{c}: {e:.3f} kWh" for c, e in vals), \
            _yes(all(e >= 1.6 - 0.01 for _, e in vals))

    findings = [
        _finding("fig. 15-16", "A tighter delta-T cap costs lap time, more and more steeply.", curve),
        _finding("sec. 4.3.2", "Every thermally capped solution still uses the full 1.6 kWh.", full_energy),
        _finding("fig. 17", "Under a thermal cap the drive torque is released gently, not the sharp lift of "
                 "lift-and-coast; the tighter the cap, the gentler.", gentle),
        _finding("fig. 18", "Thermal caps cut high speed; braking is not compromised.", speed),
    ]
    return rows, findings


def section_4_3_3(ctx: Context) -> tuple[list[Row], list[Finding]]:
    d = lambda: ctx.section("4.3.3")  # noqa: E731
    rows = []
    table = (("r1", "R(SOC)", 44.5, 16.97, 83.8975), ("r1.2", "R(SOC) + 20 %", 44.5, 19.99, 84.8694),
             ("r0.5", "R(SOC) - 50 %", 44.4185, 9.46, 81.6203))
    for cid, label, temp, peak, lap in table:
        rows.append(_row(f"{label}: terminal battery temperature [C]", temp, "C",
                         lambda c=cid: float(d().sol(c).channels["t_batt_c"][-1]), 3))
        rows.append(_row(f"{label}: peak heat while propelling [kW]", peak, "kW",
                         lambda c=cid: d().summary(c).peak_heat_kw, 2))
        rows.append(_row(f"{label}: lap time [s]", lap, "s", lambda c=cid: d().summary(c).lap_time_s, 3))

    def binding():
        dts = {c: d().summary(c).delta_t_k for c in ("r1", "r1.2", "r0.5")}
        ok = abs(dts["r1"] - 1.5) < BIND_TOL_K and abs(dts["r1.2"] - 1.5) < BIND_TOL_K and \
            dts["r0.5"] < 1.5 - BIND_TOL_K
        return ("delta-T " + ", ".join(f"{c}: {v:.3f} K" for c, v in dts.items())
                + f" (criterion: within {BIND_TOL_K} K of 1.5 K for R and R + 20 %, below for R - 50 %)"), _yes(ok)

    def proportional():
        p = {c: d().summary(c).peak_heat_kw for c in ("r1", "r1.2", "r0.5")}
        hi, lo = p["r1.2"] / p["r1"], p["r0.5"] / p["r1"]
        ok = abs(hi - 1.2) < 0.15 * 1.2 and abs(lo - 0.5) < 0.15 * 0.5
        return (f"peak heat ratios {hi:.3f} (R + 20 %) and {lo:.3f} (R - 50 %) of R(SOC) (paper 1.178 and 0.557; "
                "criterion: within 15 % of 1.2 and 0.5)"), _yes(ok)

    def lift():
        vals = {c: release(d().sol(c)) for c in ("r1", "r1.2", "r0.5")}
        text = ", ".join(f"{c}: {v[0]:.0f} m at {v[1]:.2f} %/m" for c, v in vals.items())
        ok = vals["r1.2"][0] > vals["r1"][0] > vals["r0.5"][0]
        return f"drive-power release distance and rate: {text} (criterion: longer with more resistance)", _yes(ok)

    findings = [
        _finding("Table 6", "R - 50 % does not reach the 1.5 K cap; the other two do.", binding),
        _finding("Table 6", "The peak propulsion heat is nearly proportional to the resistance.", proportional),
        _finding("fig. 19a", "More resistance needs a gentler, earlier lift-off; R - 50 % needs none.", lift),
    ]
    return rows, findings


def section_4_4(ctx: Context) -> tuple[list[Row], list[Finding]]:
    d = lambda: ctx.section("4.4")  # noqa: E731
    g2, g3 = "table7_gen2", "table7_gen3"
    quantities = (
        ("propelling energy [kWh]", 2.332, 2.733, 17.2, "kWh", lambda s, sol: s.propel_kwh, 3),
        ("regenerated energy [kWh]", 0.733, 1.133, 54.67, "kWh", lambda s, sol: s.regen_kwh, 3),
        ("lap time [s]", 81.59, 78.93, -3.26, "s", lambda s, sol: s.lap_time_s, 2),
        ("temperature rise [K]", 0.51, 1.11, 117.6, "K", lambda s, sol: s.delta_t_k, 3),
        ("heat from propelling [kJ]", 324.0, 528.0, 63.0, "kJ", lambda s, sol: sol.heat_propel_kj, 1),
        ("heat from regeneration [kJ]", 87.3, 94.6, 8.36, "kJ", lambda s, sol: sol.heat_regen_kj, 1),
    )
    rows = [_row("Gen2: energy per lap [kWh]", 1.6, "kWh", lambda: d().summary(g2).energy_kwh),
            _row("Gen3: energy per lap [kWh]", 1.6, "kWh", lambda: d().summary(g3).energy_kwh)]

    def value(cid, fn):
        return fn(d().summary(cid), d().sol(cid))

    for label, p2, p3, pdiff, unit, fn, dec in quantities:
        rows.append(_row(f"Table 7 Gen2 {label}", p2, unit, lambda fn=fn: value(g2, fn), dec))
        rows.append(_row(f"Table 7 Gen3 {label}", p3, unit, lambda fn=fn: value(g3, fn), dec))
        rows.append(_row(f"Table 7 difference, {label.split(' [')[0]} [%]", pdiff, "%",
                         lambda fn=fn: (value(g3, fn) / value(g2, fn) - 1) * 100, 1))
    rows += _curve_rows("Gen3 curve", GEN3_CURVE, lambda: d().fit)
    gen2_curve = lambda: ctx.section("4.2").fit.curve  # noqa: E731
    p3c = printed_curve(GEN3_CURVE)
    w2, w3 = printed_curve(GEN2_CURVE, WIDE_DOMAIN_KWH), printed_curve(GEN3_CURVE, WIDE_DOMAIN_KWH)
    for target, text in ((88.0, 10.0), (81.0, 30.0)):
        printed = (1 - w3.energy_for_lap_time(target) / w2.energy_for_lap_time(target)) * 100
        rows.append(_row(f"Gen3 energy saving at {target:g} s [%]", round(printed, 1), "%",
                         lambda t=target: (1 - _energy_for(d().fit.curve, t) / _energy_for(gen2_curve(), t)) * 100,
                         1, f"the printed quartics; the text says {text:g} %"))
    # Race plans: the printed curve (our planner on the paper's curve), then our fitted Gen3 curve.
    for label, get in (("printed Gen3 curve", lambda: p3c), ("our Gen3 curve", lambda: d().fit.curve)):
        rows.append(_row(f"race plan, {label}: laps without a stop", 34, "", lambda g=get: _plans(g())[0].laps, 0))
        rows.append(_row(f"race plan, {label}: lap time without a stop [s]", 79.62, "s",
                         lambda g=get: _plans(g())[0].lap_time_s, 2))
        rows.append(_row(f"race plan, {label}: laps with the fast-charge stop", 34, "",
                         lambda g=get: _plans(g())[1].laps, 0))
        rows.append(_row(f"race plan, {label}: mean lap time with the stop [s]", 78.82, "s",
                         lambda g=get: _plans(g())[1].lap_time_s, 2))
        rows.append(_row(f"race plan, {label}: the stop's race-time cost [s]", 2.8, "s",
                         lambda g=get: _plans(g())[1].delta_vs_no_stop_s, 2, "2.88 s on the printed curve (ERRATA)"))

    def faster():
        a, b = d().summary(g2), d().summary(g3)
        return f"lap {a.lap_time_s:.2f} s (Gen2) against {b.lap_time_s:.2f} s (Gen3) at 1.6 kWh", \
            _yes(b.lap_time_s < a.lap_time_s)

    def less_energy():
        c2, c3 = gen2_curve(), d().fit.curve
        parts, savings = [], []
        for t in (88.0, 81.0):
            try:
                sv = (1 - _energy_for(c3, t) / _energy_for(c2, t)) * 100
                savings.append(sv)
                parts.append(f"{sv:.1f} % at {t:g} s")
            except NotAvailable as exc:
                parts.append(f"{t:g} s: {exc.message}")
        if not savings:
            raise NotAvailable("n/a", "; ".join(parts))
        return "Gen3 saves " + "; ".join(parts) + " (criterion: 5-35 %)", \
            ("yes" if len(savings) == 2 and all(5 <= s <= 35 for s in savings) else
             "partly" if any(5 <= s <= 35 for s in savings) else "no")

    def regen():
        a, b = d().sol(g2), d().sol(g3)
        fa, fb = front_regen_kwh(a), front_regen_kwh(b)
        more = (b.regen_kwh / a.regen_kwh - 1) * 100 if a.regen_kwh > 0 else float("inf")
        return (f"regen {a.regen_kwh:.3f} kWh (Gen2) against {b.regen_kwh:.3f} kWh (Gen3), {more:+.0f} %; through the "
                f"front axle {fa:.3f} and {fb:.3f} kWh (criterion: Gen3 +25 % or more, front axle carrying it)"), \
            _yes(more >= 25 and fb > 0.1 * b.regen_kwh and fa < 1e-3)

    def hotter():
        a, b = d().sol(g2), d().sol(g3)
        return (f"delta-T {a.delta_t_k:.3f} -> {b.delta_t_k:.3f} K, heat while propelling {a.heat_propel_kj:.0f} -> "
                f"{b.heat_propel_kj:.0f} kJ, while regenerating {a.heat_regen_kj:.0f} -> {b.heat_regen_kj:.0f} kJ "
                "(criterion: Gen3 hotter, mostly from propelling)"), \
            _yes(b.delta_t_k > a.delta_t_k and (b.heat_propel_kj - a.heat_propel_kj)
                 > (b.heat_regen_kj - a.heat_regen_kj))

    def gg():
        a, b = d().sol(g2), d().sol(g3)
        v_split = float(np.median(a.channels["u"]))
        acc = []
        for sol in (a, b):
            fast = np.asarray(sol.channels["u"], float) > v_split
            acc.append(float(np.max(accel(sol)[fast])) if fast.any() else float("nan"))
        return f"largest forward acceleration above {v_split:.0f} m/s: {acc[0]:.2f} (Gen2) and {acc[1]:.2f} m/s^2 " \
            "(Gen3)", _yes(acc[1] > acc[0])

    def lac():
        a, b = d().sol(g2), d().sol(g3)
        la, lb = a.lift_and_coast_m(TORQUE_TOL_NM), b.lift_and_coast_m(TORQUE_TOL_NM)
        return f"lift-and-coast {la:.0f} m (Gen2), {lb:.0f} m (Gen3) (criterion: Gen3 still coasts, a little less)", \
            _yes(0 < lb < la)

    findings = [
        _finding("fig. 20", "At the same energy Gen3 is much faster.", faster),
        _finding("fig. 20", "For the same lap time Gen3 needs 10 % (88 s) to 30 % (81 s) less energy.", less_energy),
        _finding("fig. 21b", "Gen3 has more acceleration in the higher speed range (G-G).", gg),
        _finding("fig. 22", "Gen3 regenerates far more (+55 %), through its front-axle MGU.", regen),
        _finding("fig. 22", "Lift-and-coast still applies to Gen3, started slightly later.", lac),
        _finding("fig. 23", "Gen3 heats the battery more, mainly while propelling.", hotter),
    ]
    return rows, findings


BUILDERS_BY_SECTION = {"4.1": section_4_1, "4.2": section_4_2, "4.3.1": section_4_3_1, "4.3.2": section_4_3_2,
                       "4.3.3": section_4_3_3, "4.4": section_4_4}

# Figures: (file name, kind, section, case ids, the paper figure it belongs to).  Kinds are the figures of
# fe_strategy.plots.lap, or "fit", "lac", "current", "dt_curve", "gen_curves" (fe_strategy.plots.paper).
FIGURES = (
    ("fig05_map", "map", "4.1", ("ref1", "ref2"), "fig. 5a, b, d"),
    ("fig05_speed", "speed", "4.1", ("ref1", "ref2"), "fig. 5c"),
    ("fig06_speed", "speed", "4.2", ("enone", "e1.8", "e1.6", "e1.4"), "fig. 6"),
    ("fig07_torques", "torques", "4.2", ("enone", "e1.4"), "fig. 7"),
    ("fig08_lift_and_coast", "lac", "4.2", (), "fig. 8b"),
    ("fig09_map", "map", "4.2", ("enone", "e1.4"), "fig. 9"),
    ("fig10_energy_fit", "fit", "4.2", (), "fig. 10"),
    ("fig11_thermal", "thermal", "4.3.1", ("fig11_none", "fig11_e1.8", "fig11_e1.6", "fig11_e1.4"), "fig. 11"),
    ("fig12_thermal", "thermal", "4.3.1", ("soc1_tb25", "soc0.5_tb25", "soc0.1_tb25"), "fig. 12"),
    ("fig13_current", "current", "4.3.1", ("soc1_tb25", "soc0.5_tb25", "soc0.1_tb25"), "fig. 13"),
    ("fig14a_thermal", "thermal", "4.3.1", ("soc1_tb35", "soc0.5_tb35", "soc0.1_tb35"), "fig. 14a"),
    ("fig14b_thermal", "thermal", "4.3.1", ("soc0.1_tb35", "soc0.1_tb55"), "fig. 14b"),
    ("fig15_thermal", "thermal", "4.3.2", ("dtnone", "dt0.67", "dt0.48"), "fig. 15-16"),
    ("fig16_lap_time_vs_delta_t", "dt_curve", "4.3.2", ("dtnone", "dt0.75", "dt0.67", "dt0.58", "dt0.48"),
     "fig. 15-16"),
    ("fig17_torques", "torques", "4.3.2", ("dtnone", "dt0.67", "dt0.48"), "fig. 17"),
    ("fig18_speed", "speed", "4.3.2", ("dtnone", "dt0.67", "dt0.48"), "fig. 18"),
    ("fig19_torques", "torques", "4.3.3", ("r1", "r1.2", "r0.5"), "fig. 19a"),
    ("fig19_thermal", "thermal", "4.3.3", ("r1", "r1.2", "r0.5"), "fig. 19a"),
    ("fig19_speed", "speed", "4.3.3", ("r1", "r1.2", "r0.5"), "fig. 19a"),
    ("fig20_energy_curves", "gen_curves", "4.4", (), "fig. 20"),
    ("fig21_speed", "speed", "4.4", ("table7_gen2", "table7_gen3"), "fig. 21b"),
    ("fig21_gg", "gg", "4.4", ("table7_gen2", "table7_gen3"), "fig. 21b"),
    ("fig22_energy", "energy", "4.4", ("table7_gen2", "table7_gen3"), "fig. 22"),
    ("fig23_thermal", "thermal", "4.4", ("table7_gen2", "table7_gen3"), "fig. 23"),
)


def _draw(name: str, kind: str, key: str, case_ids, ctx: Context, fig_dir: Path) -> tuple[Path | None, str | None]:
    """Draw one figure; (path, None) or (None, why it was not drawn)."""
    from fe_strategy.plots import lap, paper
    from fe_strategy.plots.fit import fit_figure

    data = ctx.section(key)
    fig = None
    if kind in lap.BUILDERS or kind in ("current", "dt_curve"):
        ok = data.ok_ids(case_ids)
        if not ok:
            return None, f"no case is a result ({', '.join(case_ids)})"
        cases = [lap.PlotCase(c, data.sol(c), data.spec(c), lap.COLOURS[i % len(lap.COLOURS)])
                 for i, c in enumerate(ok)]
        if kind == "current":
            fig = paper.channel_figure(cases, "current", "RESS current [A]", "current against distance (fig. 13)")
        elif kind == "dt_curve":
            pts = sorted((data.summary(c).delta_t_k, data.summary(c).lap_time_s, c) for c in ok)
            fig = paper.xy_figure([("ours", [p[0] for p in pts], [p[1] for p in pts])],
                                  "battery temperature rise reached [K]", "lap time [s]",
                                  "lap time against the temperature rise (fig. 16)",
                                  marks=[(0.82, 81.59, "paper"), (0.67, 81.89, None), (0.48, 83.01, None)])
        else:
            track = lap._load_track(cases[0].spec)
            if track is not None and abs(float(track.length_m) - float(cases[0].ch["s"][-1])) > 1e-3 * track.length_m:
                track = None
            fig = lap.BUILDERS[kind](cases, track)
    elif kind == "fit":
        fig = fit_figure(data.fit)
    elif kind == "lac":
        pts = []
        for cid, cap in _sweep_caps(ctx, key):
            if cap is not None and data.ok_ids([cid]):
                sol = data.sol(cid)
                pts.append((sol.energy_kwh, lac_fraction(sol) * 100))
        if not pts:
            return None, "no energy-capped result"
        pts.sort()
        fig = paper.xy_figure([("ours", [p[0] for p in pts], [p[1] for p in pts])], "energy used [kWh]",
                              "lift-and-coast [% of the lap]", "lift-and-coast against energy per lap (fig. 8b)",
                              hline=(50.0, "half the lap"))
    elif kind == "gen_curves":
        curves = [("Gen2, eq. 54a (printed)", printed_curve(GEN2_CURVE, WIDE_DOMAIN_KWH), "--", "#1f77b4"),
                  ("Gen3, sec. 4.4 (printed)", printed_curve(GEN3_CURVE, WIDE_DOMAIN_KWH), "--", "#d62728")]
        for label, k, colour in (("Gen2, ours", "4.2", "#1f77b4"), ("Gen3, ours", "4.4", "#d62728")):
            try:
                curves.append((label, ctx.section(k).fit.curve, "-", colour))
            except NotAvailable:
                pass
        fig = paper.curves_figure(curves, "lap time against energy per lap: Gen2 and Gen3 (fig. 20)")
    if fig is None:
        return None, f"unknown figure kind {kind}"
    path = fig_dir / f"{name}.png"
    fig.savefig(path, dpi=lap.DPI)
    return path, None


# ---------------------------------------------------------------------------------------------------
# The report


def _git_commit() -> str:
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return "unknown (git not available)"
    if head.returncode != 0:
        return "unknown (not a git checkout)"
    return head.stdout.strip() + (" (with uncommitted changes)" if dirty.stdout.strip() else "")


def build_sections(batch, fig_dir: Path | None = None) -> tuple[list[SectionReport], list[Path], list[str]]:
    ctx = Context(batch)
    sections, figures, notes = [], [], []
    for key, name in SECTION_STUDIES.items():
        sec = SectionReport(key, SECTION_TITLES[key], name)
        data = ctx.by_name.get(name)
        if data is not None:
            r = data.result
            sec.ran = True
            sec.description = r.study.spec.description
            sec.results_file = str(r.out)
            sec.wall_s, sec.solver_time_s = r.wall_s, r.solver_time_s
            sec.n_cases, sec.solved, sec.reused = len(r.summaries), len(r.solved), len(r.reused)
            sec.failed = [(s.case_id, s.status, s.message) for s in r.failed]
            sec.fit_error = r.fit_error
        sec.rows, sec.findings = BUILDERS_BY_SECTION[key](ctx)
        if fig_dir is not None and sec.ran:
            for fname, kind, fkey, ids, paper_fig in FIGURES:
                if fkey != key:
                    continue
                try:
                    path, why = _draw(fname, kind, fkey, ids, ctx, fig_dir)
                except NotAvailable as exc:
                    path, why = None, exc.message
                except Exception as exc:  # a figure must not cost the report: say so in it
                    path, why = None, f"{type(exc).__name__}: {exc}"
                if path is None:
                    note = f"{fname}.png not drawn: {why}"
                    sec.notes.append(note)
                    notes.append(f"sec. {key}: {note}")
                    continue
                figures.append(path)
                sec.figures.append(path)
                for f in sec.findings:
                    if f.figure == paper_fig or paper_fig in f.figure:
                        f.figures.append(path)
        sections.append(sec)
    return sections, figures, notes


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _num(value: float | None, decimals: int) -> str:
    if value is None:
        return "-"
    return f"{value:.{decimals}f}" if decimals > 0 else f"{value:.0f}"


def _row_md(row: Row) -> str:
    paper = "not printed" if row.paper is None else f"{row.paper:.10g}"   # as the paper prints it
    if row.status == "ok":
        ours = _num(row.ours, row.decimals)
        d = row.difference
        if d is None:
            diff = "-"
        else:
            diff = f"{d:+.1f} pp" if row.unit == "%" else f"{d:+.1f} %"
            if row.flagged:
                diff = f"**{diff}**"
    else:
        ours = f"**{row.status.upper()}**: {row.why}" if row.status != "n/a" else f"n/a: {row.why}"
        diff = "-"
    return f"| {_cell(row.label)} | {paper} | {_cell(ours)} | {diff} | {_cell(row.note)} |"


VERDICT_TEXT = {"yes": "yes", "no": "**no**", "partly": "partly", "failed": "**FAILED**", "missing": "not run",
                "n/a": "n/a"}


def _calibration(batch) -> list[str]:
    lines, seen = [], set()
    for r in batch.studies:
        for case in r.study.cases:
            car = case.car
            if car.name in seen:
                continue
            seen.add(car.name)
            for pname, info in car.parameters().items():
                src = str(info.get("source", ""))
                if src.startswith("C"):
                    lines.append(f"| {car.name} | `{pname}` | {info['value']:g} | {_cell(src)} |")
    return lines


def render(batch, sections: list[SectionReport], notes: list[str], commit: str) -> str:
    from fe_strategy import __version__
    from fe_strategy.results import MODEL_VERSION

    mesh_line = "the studies' own mesh (the OCP default where a study has no [mesh])"
    if batch.mesh_intervals is not None:
        mesh_line = f"{batch.mesh_intervals} intervals (--mesh-intervals; a quick run, not the full accuracy)"
    mesh_detail = sorted({f"{r.study.mesh.intervals} x {r.study.mesh.degree}" for r in batch.studies})
    n_cases = sum(len(r.summaries) for r in batch.studies)
    failed = batch.failed
    out = ["# Reproduction of the paper's sec. 4: paper against ours", ""]
    out += [f"- commit: `{commit}`", f"- written: {time.strftime('%Y-%m-%d %H:%M:%S %z')}",
            f"- package {__version__}, model version {MODEL_VERSION}",
            f"- studies: `{batch.directory}` ({len(batch.studies)} studies, {n_cases} cases); results in "
            f"`{batch.out_dir}`",
            f"- mesh: {mesh_line}: {', '.join(mesh_detail) or '-'} (intervals x degree)",
            f"- workers: {batch.workers}",
            f"- wall time of the batch (solves and fits): {batch.wall_s:.1f} s ({batch.wall_s / 60:.1f} min); "
            "reused cases cost nothing here, their stored solve times are listed per section",
            f"- cases that are not results: {len(failed)}" + (" (listed per section; the batch exits 1)" if failed
                                                              else "")]
    for name, err in batch.fit_errors:
        out.append(f"- energy fit of {name} failed: {err}")
    out += ["", "Differences are ours against the paper's, in per cent of the paper's value (percentage points, pp, "
            f"for quantities that are per cents); those above {FLAG_PCT:g} % are in bold. A case that is not a result "
            "shows as FAILED with its status, never as a number. Findings are measured on our solutions; the "
            "criterion is stated with each.", ""]
    out += ["## Wall time per section", "", "| section | study | cases | solved now | reused | wall time [s] | "
            "stored solve time [s] | not results |", "| :-- | :-- | --: | --: | --: | --: | --: | --: |"]
    for sec in sections:
        if sec.ran:
            out.append(f"| {sec.key} | {sec.study_name} | {sec.n_cases} | {sec.solved} | {sec.reused} | "
                       f"{sec.wall_s:.1f} | {sec.solver_time_s:.1f} | {len(sec.failed)} |")
        else:
            out.append(f"| {sec.key} | {sec.study_name} | - | - | - | - | - | not run |")
    out.append("")
    known = set(SECTION_STUDIES.values())
    others = [r for r in batch.studies if r.name not in known]
    calib = _calibration(batch)
    out += ["## Calibrated parameters", ""]
    if calib:
        out += ["Estimated parameters calibrated against one published number (the car files' `C:` sources); the "
                "numbers they were calibrated on test the calibration, not the model.", "",
                "| car | parameter | value | source |", "| :-- | :-- | --: | :-- |", *calib, ""]
    else:
        out += ["None of the cars used has a calibrated parameter.", ""]
    for sec in sections:
        out += [f"## {sec.key} {sec.title}", ""]
        if not sec.ran:
            out += [f"Not run: study `{sec.study_name}` is not in this batch.", ""]
            continue
        out += [f"Study `{sec.study_name}` ({sec.n_cases} cases, results `{sec.results_file}`): "
                f"{_cell(sec.description)}", "",
                f"Wall time {sec.wall_s:.1f} s: {sec.solved} solved now, {sec.reused} reused; stored solve time "
                f"{sec.solver_time_s:.1f} s.", ""]
        if sec.failed:
            out += ["**Cases that are not results:**", ""]
            out += [f"- `{cid}`: **{status}**: {_cell(msg)}" for cid, status, msg in sec.failed]
            out.append("")
        if sec.fit_error:
            out += [f"**Energy fit failed:** {_cell(sec.fit_error)}", ""]
        out += ["| quantity | paper | ours | difference | note |", "| :-- | --: | --: | --: | :-- |"]
        out += [_row_md(r) for r in sec.rows]
        out += ["", "| figure | paper's finding | ours | shows it |", "| :-- | :-- | :-- | :-- |"]
        for f in sec.findings:
            figs = " ".join(f"[{p.stem}]({p.parent.name}/{p.name})" for p in f.figures)
            ours = f.ours + (f" ({figs})" if figs else "")
            out.append(f"| {f.figure} | {_cell(f.paper)} | {_cell(ours)} | {VERDICT_TEXT.get(f.verdict, f.verdict)} |")
        out.append("")
        if sec.figures:
            out += ["Figures: " + ", ".join(f"[{p.stem}]({p.parent.name}/{p.name})" for p in sec.figures), ""]
        for note in sec.notes:
            out.append(f"- note: {_cell(note)}")
        if sec.notes:
            out.append("")
    if others:
        out += ["## Other studies in the batch", ""]
        for r in others:
            out += [f"`{r.name}` ({len(r.summaries)} cases, {r.wall_s:.1f} s): "
                    + ", ".join(f"{s.case_id} {s.status}" + (f" {s.lap_time_s:.3f} s" if s.ok else "")
                                for s in r.summaries), ""]
    return "\n".join(out).rstrip() + "\n"


def report_paths(batch) -> tuple[Path, Path]:
    suffix = f"_k{batch.mesh_intervals}" if batch.mesh_intervals is not None else ""
    return Path(batch.out_dir) / f"report{suffix}.md", Path(batch.out_dir) / f"figures{suffix}"


def write_report(batch, figures: bool = True) -> WrittenReport:
    """Write the report (and the figures) of a batch; returns what was written."""
    path, fig_dir = report_paths(batch)
    if figures:
        try:
            fig_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UserError(f"{fig_dir}: cannot create the folder ({exc.strerror})") from None
    sections, figs, notes = build_sections(batch, fig_dir if figures else None)
    text = render(batch, sections, notes, _git_commit())
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tmp.write_text(text)
        tmp.replace(path)
    except OSError as exc:
        raise UserError(f"{path}: cannot write the report ({exc.strerror})") from None
    return WrittenReport(path, figs, notes, sections)
