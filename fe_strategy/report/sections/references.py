"""Sec. 4.1, reference performance (Table 5, fig. 5): the Gen2 car at 200 kW (Ref 1) and 250 kW (Ref 2)."""

from __future__ import annotations

import math

import numpy as np

from fe_strategy.report.comparison import (
    Context,
    Finding,
    Row,
    fmt_or_dash,
    interp_on,
    max_lateral_difference_m,
    measure_finding,
    paper_row,
    yes_if,
)
from fe_strategy.report.paper_values import printed


def section_4_1(ctx: Context) -> tuple[list[Row], list[Finding]]:
    d = lambda: ctx.section("4.1")  # noqa: E731
    rows = []
    for cid, ref in (("ref1", "Ref 1 (200 kW)"), ("ref2", "Ref 2 (250 kW)")):
        rows.append(paper_row(f"{ref}: energy used [kWh]", f"table5.{cid}_energy",
                              lambda c=cid: d().summary(c).energy_kwh))
        rows.append(paper_row(f"{ref}: temperature rise [K]", f"table5.{cid}_delta_t",
                              lambda c=cid: d().summary(c).delta_t_k))
        rows.append(paper_row(f"{ref}: lap time [s]", f"table5.{cid}_lap_time",
                              lambda c=cid: d().summary(c).lap_time_s, 2))
    rows.append(paper_row("Ref 2 faster than Ref 1 [s]", "sec4_1.ref2_faster",
                          lambda: d().summary("ref1").lap_time_s - d().summary("ref2").lap_time_s, 2))
    rows.append(paper_row("Ref 2 faster than Ref 1 [%]", "sec4_1.ref2_faster_pct",
                          lambda: (1 - d().summary("ref2").lap_time_s / d().summary("ref1").lap_time_s) * 100, 2))
    rows.append(paper_row("Ref 2 extra energy [kWh]", "sec4_1.ref2_extra_energy",
                          lambda: d().summary("ref2").energy_kwh - d().summary("ref1").energy_kwh))
    rows.append(paper_row("Ref 2 extra energy [%]", "sec4_1.ref2_extra_energy_pct",
                          lambda: (d().summary("ref2").energy_kwh / d().summary("ref1").energy_kwh - 1) * 100, 1))
    rows.append(paper_row("largest racing-line difference, Ref 1 vs Ref 2 [m]", "sec4_1.line_difference_max",
                          lambda: max_lateral_difference_m(d().sol("ref1"), d().sol("ref2")), 2,
                          "near turn 2 in the paper"))

    def lines():
        a, b = d().sol("ref1"), d().sol("ref2")
        s, n1, n2 = interp_on(a, b, "n")
        k = int(np.argmax(np.abs(n1 - n2)))
        dn = float(np.abs(n1 - n2)[k])
        return (f"largest lateral difference {dn:.2f} m at s = {s[k]:.0f} m, mean {np.mean(np.abs(n1 - n2)):.2f} m "
                "(criterion: below 1 m)"), yes_if(dn < 1.0)

    def high_speed():
        a, b = d().sol("ref1"), d().sol("ref2")
        s, t1, t2 = interp_on(a, b, "t")
        gain = np.diff(t1 - t2)                       # time Ref 2 gains per interval
        v_fast = printed("sec4_1.high_speed_from")
        fast = np.asarray(a.channels["u"], float)[1:] > v_fast
        total = float(np.sum(gain))
        share = float(np.sum(gain[fast])) / total * 100.0 if total > 0 else float("nan")
        return (f"Ref 2 gains {total:.2f} s, {fmt_or_dash(share, 0)} % of it where Ref 1 is above {v_fast:g} m/s "
                f"({np.mean(fast) * 100:.0f} % of the lap's distance) (criterion: more than half)"), \
            yes_if(math.isfinite(share) and share > 50.0)

    def hotter():
        a, b = d().summary("ref1"), d().summary("ref2")
        return f"delta-T {a.delta_t_k:.3f} K (200 kW) against {b.delta_t_k:.3f} K (250 kW)", \
            yes_if(b.delta_t_k > a.delta_t_k)

    findings = [
        measure_finding("fig. 5a, b, d", "More power hardly changes the racing line: at most 0.5 m apart (turn 2).",
                        lines),
        measure_finding("fig. 5c", "The 250 kW car gains its time above about 50 m/s.", high_speed),
        measure_finding("sec. 4.1", "With 50 kW more the battery temperature rises higher.", hotter),
    ]
    return rows, findings
