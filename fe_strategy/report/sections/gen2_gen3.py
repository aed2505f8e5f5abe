"""Sec. 4.4, Gen2 against Gen3 (Table 7, fig. 20-23, eq. 54b-55): the two cars, their curves, the race plans."""

from __future__ import annotations

import numpy as np

from fe_strategy.ocp.lap_metrics import TORQUE_TOL_NM
from fe_strategy.report.comparison import (
    WIDE_DOMAIN_KWH,
    Context,
    Finding,
    NotAvailable,
    Row,
    compare_row,
    curve_rows,
    energy_for,
    measure_finding,
    paper_row,
    printed_curve,
    race_plans,
    yes_if,
)
from fe_strategy.report.paper_values import printed

GEN2_CASE, GEN3_CASE = "table7_gen2", "table7_gen3"
# Table 7: label, key in paper_values.toml (table7.gen2_<key>, gen3_<key>, <key>_difference), ours, decimals.
TABLE7 = (
    ("propelling energy [kWh]", "propel_energy", lambda s, sol: s.propel_kwh, 3),
    ("regenerated energy [kWh]", "regen_energy", lambda s, sol: s.regen_kwh, 3),
    ("lap time [s]", "lap_time", lambda s, sol: s.lap_time_s, 2),
    ("temperature rise [K]", "delta_t", lambda s, sol: s.delta_t_k, 3),
    ("heat from propelling [kJ]", "heat_propel", lambda s, sol: sol.heat_propel_kj, 1),
    ("heat from regeneration [kJ]", "heat_regen", lambda s, sol: sol.heat_regen_kj, 1),
)
# The energy saving of Gen3 for the same lap time: keys of the lap time and of the saving the text gives.
SAVINGS = (("sec4_4.saving_slow_lap_time", "sec4_4.saving_slow"), ("sec4_4.saving_fast_lap_time", "sec4_4.saving_fast"))


def section_4_4(ctx: Context) -> tuple[list[Row], list[Finding]]:
    d = lambda: ctx.section("4.4")  # noqa: E731
    g2, g3 = GEN2_CASE, GEN3_CASE
    rows = [paper_row("Gen2: energy per lap [kWh]", "table7.energy_per_lap", lambda: d().summary(g2).energy_kwh),
            paper_row("Gen3: energy per lap [kWh]", "table7.energy_per_lap", lambda: d().summary(g3).energy_kwh)]

    def value(cid, fn):
        return fn(d().summary(cid), d().sol(cid))

    for label, key, fn, dec in TABLE7:
        rows.append(paper_row(f"Table 7 Gen2 {label}", f"table7.gen2_{key}", lambda fn=fn: value(g2, fn), dec))
        rows.append(paper_row(f"Table 7 Gen3 {label}", f"table7.gen3_{key}", lambda fn=fn: value(g3, fn), dec))
        rows.append(paper_row(f"Table 7 difference, {label.split(' [')[0]} [%]", f"table7.{key}_difference",
                              lambda fn=fn: (value(g3, fn) / value(g2, fn) - 1) * 100, 1))
    rows += curve_rows("Gen3 curve", "sec4_4.gen3_curve", lambda: d().fit)
    gen2_curve = lambda: ctx.section("4.2").fit.curve  # noqa: E731
    p3c = printed_curve(printed("sec4_4.gen3_curve"))
    w2 = printed_curve(printed("eq54a.gen2_curve"), WIDE_DOMAIN_KWH)
    w3 = printed_curve(printed("sec4_4.gen3_curve"), WIDE_DOMAIN_KWH)
    targets = [printed(lap_key) for lap_key, _ in SAVINGS]
    for lap_key, saving_key in SAVINGS:
        target = printed(lap_key)
        on_printed = (1 - w3.energy_for_lap_time(target) / w2.energy_for_lap_time(target)) * 100
        rows.append(compare_row(f"Gen3 energy saving at {target:g} s [%]", round(on_printed, 1), "%",
                                lambda t=target: (1 - energy_for(d().fit.curve, t) / energy_for(gen2_curve(), t)) * 100,
                                1, f"the printed quartics; the text says {printed(saving_key):g} %"))
    # Race plans: the printed curve (our planner on the paper's curve), then our fitted Gen3 curve.
    for label, get in (("printed Gen3 curve", lambda: p3c), ("our Gen3 curve", lambda: d().fit.curve)):
        rows.append(paper_row(f"race plan, {label}: laps without a stop", "race_plan.laps",
                              lambda g=get: race_plans(g())[0].laps, 0))
        rows.append(paper_row(f"race plan, {label}: lap time without a stop [s]", "race_plan.lap_time",
                              lambda g=get: race_plans(g())[0].lap_time_s, 2))
        rows.append(paper_row(f"race plan, {label}: laps with the fast-charge stop", "race_plan.stop_laps",
                              lambda g=get: race_plans(g())[1].laps, 0))
        rows.append(paper_row(f"race plan, {label}: mean lap time with the stop [s]", "race_plan.stop_lap_time",
                              lambda g=get: race_plans(g())[1].lap_time_s, 2))
        rows.append(paper_row(f"race plan, {label}: the stop's race-time cost [s]", "race_plan.stop_cost",
                              lambda g=get: race_plans(g())[1].delta_vs_no_stop_s, 2,
                              "2.88 s on the printed curve (ERRATA)"))

    def faster():
        a, b = d().summary(g2), d().summary(g3)
        return (f"lap {a.lap_time_s:.2f} s (Gen2) against {b.lap_time_s:.2f} s (Gen3) at "
                f"{printed('table7.energy_per_lap'):g} kWh"), \
            yes_if(b.lap_time_s < a.lap_time_s)

    def less_energy():
        c2, c3 = gen2_curve(), d().fit.curve
        parts, savings = [], []
        for t in targets:
            try:
                sv = (1 - energy_for(c3, t) / energy_for(c2, t)) * 100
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
        fa, fb = a.regen_front_kwh, b.regen_front_kwh
        more = (b.regen_kwh / a.regen_kwh - 1) * 100 if a.regen_kwh > 0 else float("inf")
        return (f"regen {a.regen_kwh:.3f} kWh (Gen2) against {b.regen_kwh:.3f} kWh (Gen3), {more:+.0f} %; through the "
                f"front axle {fa:.3f} and {fb:.3f} kWh (criterion: Gen3 +25 % or more, front axle carrying it)"), \
            yes_if(more >= 25 and fb > 0.1 * b.regen_kwh and fa < 1e-3)

    def hotter():
        a, b = d().sol(g2), d().sol(g3)
        return (f"delta-T {a.delta_t_k:.3f} -> {b.delta_t_k:.3f} K, heat while propelling {a.heat_propel_kj:.0f} -> "
                f"{b.heat_propel_kj:.0f} kJ, while regenerating {a.heat_regen_kj:.0f} -> {b.heat_regen_kj:.0f} kJ "
                "(criterion: Gen3 hotter, mostly from propelling)"), \
            yes_if(b.delta_t_k > a.delta_t_k and (b.heat_propel_kj - a.heat_propel_kj)
                   > (b.heat_regen_kj - a.heat_regen_kj))

    def gg():
        a, b = d().sol(g2), d().sol(g3)
        v_split = float(np.median(a.channels["u"]))
        acc = []
        for sol in (a, b):
            fast = np.asarray(sol.channels["u"], float) > v_split
            acc.append(float(np.max(sol.longitudinal_accel_ms2[fast])) if fast.any() else float("nan"))
        return f"largest forward acceleration above {v_split:.0f} m/s: {acc[0]:.2f} (Gen2) and {acc[1]:.2f} m/s^2 " \
            "(Gen3)", yes_if(acc[1] > acc[0])

    def lac():
        a, b = d().sol(g2), d().sol(g3)
        la, lb = a.lift_and_coast_m(TORQUE_TOL_NM), b.lift_and_coast_m(TORQUE_TOL_NM)
        return f"lift-and-coast {la:.0f} m (Gen2), {lb:.0f} m (Gen3) (criterion: Gen3 still coasts, a little less)", \
            yes_if(0 < lb < la)

    findings = [
        measure_finding("fig. 20", "At the same energy Gen3 is much faster.", faster),
        measure_finding("fig. 20", "For the same lap time Gen3 needs 10 % (88 s) to 30 % (81 s) less energy.",
                        less_energy),
        measure_finding("fig. 21b", "Gen3 has more acceleration in the higher speed range (G-G).", gg),
        measure_finding("fig. 22", "Gen3 regenerates far more (+55 %), through its front-axle MGU.", regen),
        measure_finding("fig. 22", "Lift-and-coast still applies to Gen3, started slightly later.", lac),
        measure_finding("fig. 23", "Gen3 heats the battery more, mainly while propelling.", hotter),
    ]
    return rows, findings
