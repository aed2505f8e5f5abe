"""Sec. 4.3.3, battery resistance (Table 6, fig. 19): R(SOC), R + 20 % and R - 50 % under a delta-T cap."""

from __future__ import annotations

from fe_strategy.report.comparison import Context, Finding, Row, measure_finding, paper_row, yes_if
from fe_strategy.report.paper_values import printed

BIND_TOL_K = 0.02                       # a delta-T cap within this counts as reached
PROPORTIONAL_TOL = 0.15                 # peak-heat ratios within this share of the resistance ratio
# Case id, label, key prefix in paper_values.toml.
RESISTANCE_CASES = (("r1", "R(SOC)", "table6.r1"), ("r1.2", "R(SOC) + 20 %", "table6.r1_2"),
                    ("r0.5", "R(SOC) - 50 %", "table6.r0_5"))


def section_4_3_3(ctx: Context) -> tuple[list[Row], list[Finding]]:
    d = lambda: ctx.section("4.3.3")  # noqa: E731
    rows = []
    for cid, label, key in RESISTANCE_CASES:
        rows.append(paper_row(f"{label}: terminal battery temperature [C]", f"{key}_terminal_temp",
                              lambda c=cid: d().sol(c).battery_temp_end_c, 3))
        rows.append(paper_row(f"{label}: peak heat while propelling [kW]", f"{key}_peak_heat",
                              lambda c=cid: d().summary(c).peak_heat_kw, 2))
        rows.append(paper_row(f"{label}: lap time [s]", f"{key}_lap_time", lambda c=cid: d().summary(c).lap_time_s, 3))
    cap_k = printed("table6.delta_t_cap")

    def binding():
        dts = {c: d().summary(c).delta_t_k for c in ("r1", "r1.2", "r0.5")}
        ok = abs(dts["r1"] - cap_k) < BIND_TOL_K and abs(dts["r1.2"] - cap_k) < BIND_TOL_K and \
            dts["r0.5"] < cap_k - BIND_TOL_K
        return ("delta-T " + ", ".join(f"{c}: {v:.3f} K" for c, v in dts.items())
                + f" (criterion: within {BIND_TOL_K} K of {cap_k:g} K for R and R + 20 %, below for R - 50 %)"), \
            yes_if(ok)

    def proportional():
        p = {c: d().summary(c).peak_heat_kw for c in ("r1", "r1.2", "r0.5")}
        hi, lo = p["r1.2"] / p["r1"], p["r0.5"] / p["r1"]
        scale_hi, scale_lo = printed("table6.r1_2_scale"), printed("table6.r0_5_scale")
        paper_hi = printed("table6.r1_2_peak_heat") / printed("table6.r1_peak_heat")
        paper_lo = printed("table6.r0_5_peak_heat") / printed("table6.r1_peak_heat")
        ok = abs(hi - scale_hi) < PROPORTIONAL_TOL * scale_hi and abs(lo - scale_lo) < PROPORTIONAL_TOL * scale_lo
        return (f"peak heat ratios {hi:.3f} (R + 20 %) and {lo:.3f} (R - 50 %) of R(SOC) (paper {paper_hi:.3f} and "
                f"{paper_lo:.3f}; criterion: within {PROPORTIONAL_TOL * 100:g} % of {scale_hi:g} and {scale_lo:g})"), \
            yes_if(ok)

    def lift():
        vals = {c: d().sol(c).drive_power_release for c in ("r1", "r1.2", "r0.5")}
        text = ", ".join(f"{c}: {v[0]:.0f} m at {v[1]:.2f} %/m" for c, v in vals.items())
        ok = vals["r1.2"][0] > vals["r1"][0] > vals["r0.5"][0]
        return f"drive-power release distance and rate: {text} (criterion: longer with more resistance)", yes_if(ok)

    findings = [
        measure_finding("Table 6", "R - 50 % does not reach the 1.5 K cap; the other two do.", binding),
        measure_finding("Table 6", "The peak propulsion heat is nearly proportional to the resistance.", proportional),
        measure_finding("fig. 19a", "More resistance needs a gentler, earlier lift-off; R - 50 % needs none.", lift),
    ]
    return rows, findings
