"""Sec. 4.3.1, battery thermal behaviour without a thermal limit (fig. 11-14): SOC and start temperature."""

from __future__ import annotations

import numpy as np

from fe_strategy.report.comparison import (
    Context,
    Finding,
    NotAvailable,
    Row,
    entropic_sign,
    measure_finding,
    paper_row,
    yes_if,
)
from fe_strategy.report.paper_values import printed

# The fig. 12-13 cases (25 degC start) and their start SOC.
SOC_CASES = (("soc1_tb25", 1.0), ("soc0.5_tb25", 0.5), ("soc0.1_tb25", 0.1))
FIG11_CASES = ("fig11_none", "fig11_e1.8", "fig11_e1.6", "fig11_e1.4")


def section_4_3_1(ctx: Context) -> tuple[list[Row], list[Finding]]:
    d = lambda: ctx.section("4.3.1")  # noqa: E731
    low, full = printed("sec4_3_1.soc10_from35_delta_t"), printed("sec4_3_1.soc100_from35_delta_t")
    rows = [
        paper_row("SOC 10 % from 35 C: temperature rise [K]", "sec4_3_1.soc10_from35_delta_t",
                  lambda: d().summary("soc0.1_tb35").delta_t_k, 2, "cooling_scale is calibrated on this number"),
        paper_row("SOC 100 % from 35 C: temperature rise [K]", "sec4_3_1.soc100_from35_delta_t",
                  lambda: d().summary("soc1_tb35").delta_t_k, 2),
        paper_row("ratio of the two rises", "sec4_3_1.rise_ratio",
                  lambda: d().summary("soc0.1_tb35").delta_t_k / d().summary("soc1_tb35").delta_t_k, 1,
                  f"the paper's {low:g} / {full:g} is {low / full:g}; it says {printed('sec4_3_1.rise_ratio'):g}"),
        paper_row("SOC 10 % from 55 C: temperature rise [K]", "sec4_3_1.soc10_from55_delta_t",
                  lambda: d().summary("soc0.1_tb55").delta_t_k, 2, "cooling_scale is calibrated on this number"),
    ]

    def fig11():
        pts = sorted((d().summary(c).energy_kwh, d().summary(c).delta_t_k) for c in d().ok_ids(FIG11_CASES))
        if len(pts) < 2:
            raise NotAvailable("failed", f"fewer than two results among {', '.join(FIG11_CASES)}")
        mono = all(pts[i][1] <= pts[i + 1][1] + 1e-3 for i in range(len(pts) - 1))
        text = ", ".join(f"{e:.2f} kWh: {t:.3f} K" for e, t in pts)
        return f"SOC 95 %: {text}", yes_if(mono)

    def heat():
        vals = [(soc, d().sol(c).time_mean(np.abs(d().sol(c).battery_heat_w)) / 1e3) for c, soc in SOC_CASES]
        text = ", ".join(f"SOC {soc * 100:.0f} %: {q:.2f} kW" for soc, q in vals)
        order = [q for _, q in vals]    # SOC 100, 50, 10
        return f"time-mean |Qirr + Qrev|: {text} (criterion: grows as SOC falls)", \
            yes_if(order[0] < order[1] < order[2])

    def current():
        vals = [(soc, float(np.max(d().sol(c).channels["current"])), float(np.min(d().sol(c).channels["current"])))
                for c, soc in SOC_CASES]
        text = ", ".join(f"SOC {soc * 100:.0f} %: {hi:.0f} / {lo:.0f} A" for soc, hi, lo in vals)
        his, los = [v[1] for v in vals], [v[2] for v in vals]
        return f"peak discharge / charge current: {text}", \
            yes_if(his[0] < his[1] < his[2] and los[0] > los[1] > los[2])

    def rev_sign():
        parts, follows, text_dir = [], [], []
        for c, soc in SOC_CASES:
            sol = d().sol(c)
            sgn = entropic_sign(d().car(c), soc)
            p = np.asarray(sol.channels["power_ress"], float)
            q = np.asarray(sol.channels["q_rev"], float)
            prop, regen = sol.time_mean_where(q, p > 1e3), sol.time_mean_where(q, p < -1e3)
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
            yes_if(b.delta_t_k < a.delta_t_k)

    def low_soc_hot():
        a, b = d().summary("soc1_tb35"), d().summary("soc0.1_tb35")
        return f"from 35 C: {a.delta_t_k:.2f} K at SOC 100 %, {b.delta_t_k:.2f} K at SOC 10 % (criterion: more " \
            "than 3 times)", \
            yes_if(b.delta_t_k > 3 * a.delta_t_k)

    findings = [
        measure_finding("fig. 11", "More energy per lap, higher battery temperature rise.", fig11),
        measure_finding("fig. 12", "Heat generation is higher at lower SOC.", heat),
        measure_finding("fig. 13", "The current is larger at lower SOC, both discharging and charging.", current),
        measure_finding("fig. 12", "The reversible heat's sign follows the entropic coefficient (its sign changes "
                        "with SOC).", rev_sign),
        measure_finding("fig. 14a", "From 35 C the 10 % SOC lap heats the battery many times more than the 100 % lap "
                        "(4.8 K against 0.5 K).", low_soc_hot),
        measure_finding("fig. 14b", "A hotter start (55 C) lowers the rise: more cooling.", start_temp),
    ]
    return rows, findings
