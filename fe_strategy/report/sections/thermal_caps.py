"""Sec. 4.3.2, thermal constraints (fig. 15-18): the 1.6 kWh lap under caps on the temperature rise."""

from __future__ import annotations

import numpy as np

from fe_strategy.report.comparison import (
    Context,
    Finding,
    NotAvailable,
    Row,
    compare_row,
    measure_finding,
    paper_row,
    yes_if,
)
from fe_strategy.report.paper_values import printed

CAP_CASES = ("dtnone", "dt0.75", "dt0.67", "dt0.58", "dt0.48")
FIGURE_CASES = ("dtnone", "dt0.67", "dt0.48")      # the caps the paper draws (fig. 15, 17, 18)


def section_4_3_2(ctx: Context) -> tuple[list[Row], list[Finding]]:
    d = lambda: ctx.section("4.3.2")  # noqa: E731
    unlimited_s = printed("sec4_3_2.no_cap_lap_time")
    energy_kwh = printed("sec4_3_2.energy_per_lap")
    capped = (("dt0.67", "sec4_3_2.cap_067"), ("dt0.48", "sec4_3_2.cap_048"))
    rows = [
        paper_row("no thermal limit: temperature rise [K]", "sec4_3_2.no_cap_delta_t",
                  lambda: d().summary("dtnone").delta_t_k, 3),
        paper_row("no thermal limit: lap time [s]", "sec4_3_2.no_cap_lap_time",
                  lambda: d().summary("dtnone").lap_time_s, 2),
    ]
    for cid, key in capped:
        rows.append(paper_row(f"delta-T <= {printed(key):g} K: lap time [s]", f"{key}_lap_time",
                              lambda c=cid: d().summary(c).lap_time_s, 2))
    for cid, key in capped:
        rows.append(compare_row(f"delta-T <= {printed(key):g} K: lap time over the unlimited [s]",
                                round(printed(f"{key}_lap_time") - unlimited_s, 2), "s",
                                lambda c=cid: d().summary(c).lap_time_s - d().summary("dtnone").lap_time_s, 2))
    for cid, key in capped:
        rows.append(paper_row(f"{cid}: temperature rise reached [K]", key, lambda c=cid: d().summary(c).delta_t_k, 3,
                              "the cap; the paper's caps bind"))
    for cid in FIGURE_CASES:
        rows.append(paper_row(f"{cid}: energy used [kWh]", "sec4_3_2.energy_per_lap",
                              lambda c=cid: d().summary(c).energy_kwh, 3,
                              f"every solution uses the full {energy_kwh:g} kWh"))

    def curve():
        pts = []
        for cid in d().ok_ids(CAP_CASES):
            s = d().summary(cid)
            pts.append((s.delta_t_k, s.lap_time_s))
        if len(pts) < 2:
            raise NotAvailable("failed", "fewer than two results")
        pts.sort()
        mono = all(pts[i][1] >= pts[i + 1][1] - 1e-3 for i in range(len(pts) - 1))
        return "lap time against the rise reached: " + ", ".join(f"{t:.3f} K: {lap:.2f} s" for t, lap in pts), \
            yes_if(mono)

    def gentle():
        vals = [(cid, *d().sol(cid).drive_power_release) for cid in d().ok_ids(FIGURE_CASES)]
        if len(vals) < 2 or vals[0][0] != "dtnone":
            raise NotAvailable("failed", "the unlimited case or every capped case is not a result")
        text = ", ".join(f"{cid}: {dist:.0f} m at {rate:.2f} %/m" for cid, dist, rate in vals)
        base, tight = vals[0], vals[-1]
        ok = tight[1] > base[1] and tight[2] < base[2]
        mono = all(vals[i][1] <= vals[i + 1][1] for i in range(len(vals) - 1))
        return (f"drive-power release distance and mean rate (of the power limit): {text} (criterion: the tightest cap "
                "releases over a longer distance at a lower rate than the unlimited lap"
                f"{'; longer the tighter the cap' if mono else ''})"), yes_if(ok)

    def speed():
        a = d().sol("dtnone")
        ids = d().ok_ids(("dt0.48", "dt0.58", "dt0.67"))
        if not ids:
            raise NotAvailable("failed", "no capped result")
        b = d().sol(ids[0])
        vmax_a, vmax_b = a.top_speed_ms, b.top_speed_ms
        dec_a, dec_b = float(-np.min(a.longitudinal_accel_ms2)), float(-np.min(b.longitudinal_accel_ms2))
        return (f"{ids[0]} against unlimited: top speed {vmax_a:.1f} -> {vmax_b:.1f} m/s, peak braking {dec_a:.1f} -> "
                f"{dec_b:.1f} m/s^2 (criterion: lower top speed, braking within 10 %)"), \
            yes_if(vmax_b < vmax_a and dec_b >= 0.9 * dec_a)

    def full_energy():
        vals = [(cid, d().summary(cid).energy_kwh) for cid in d().ok_ids(CAP_CASES)]
        if not vals:
            raise NotAvailable("failed", "no result")
        return "energy used: " + ", ".join(f"{c}: {e:.3f} kWh" for c, e in vals), \
            yes_if(all(e >= energy_kwh - 0.01 for _, e in vals))

    findings = [
        measure_finding("fig. 15-16", "A tighter delta-T cap costs lap time, more and more steeply.", curve),
        measure_finding("sec. 4.3.2", "Every thermally capped solution still uses the full 1.6 kWh.", full_energy),
        measure_finding("fig. 17", "Under a thermal cap the drive torque is released gently, not the sharp lift of "
                        "lift-and-coast; the tighter the cap, the gentler.", gentle),
        measure_finding("fig. 18", "Thermal caps cut high speed; braking is not compromised.", speed),
    ]
    return rows, findings
