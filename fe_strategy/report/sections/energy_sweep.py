"""Sec. 4.2, performance with limited energy (fig. 6-10, eq. 54a): the Gen2 car under energy caps."""

from __future__ import annotations

import numpy as np

from fe_strategy.ocp.lap_metrics import TORQUE_TOL_NM
from fe_strategy.report.comparison import (
    Context,
    Finding,
    NotAvailable,
    Row,
    compare_row,
    curve_rows,
    interp_on,
    measure_finding,
    sweep_caps,
    yes_if,
)
from fe_strategy.report.paper_values import printed


def section_4_2(ctx: Context) -> tuple[list[Row], list[Finding]]:
    d = lambda: ctx.section("4.2")  # noqa: E731
    rows = curve_rows("eq. 54a (Gen2)", "eq54a.gen2_curve", lambda: d().fit)
    rows.append(compare_row("eq. 54a fit rmse [s]", None, "s", lambda: d().fit.curve.rmse_s, 3, "not printed"))
    caps = sweep_caps(ctx, "4.2")
    majority_below_kwh = printed("sec4_2.lift_and_coast_majority_below")
    majority = printed("sec4_2.lift_and_coast_majority")

    def speed_cut():
        a, b = d().sol("enone"), d().sol("e1.4")
        s, u0, u1 = interp_on(a, b, "u")
        loss = u0 - u1
        hi, lo = u0 >= np.quantile(u0, 0.75), u0 <= np.quantile(u0, 0.5)
        return (f"1.4 kWh against unlimited: mean speed loss {np.mean(loss[hi]):.2f} m/s on the fastest quarter of "
                f"the lap, {np.mean(loss[lo]):.2f} m/s on the slower half; top speed {np.max(u0):.1f} -> "
                f"{np.max(u1):.1f} m/s"), yes_if(np.mean(loss[hi]) > np.mean(loss[lo]))

    def lac_gap():
        a, b = d().sol("enone"), d().sol("e1.4")
        la, lb = a.lift_and_coast_m(TORQUE_TOL_NM), b.lift_and_coast_m(TORQUE_TOL_NM)
        return f"lift-and-coast {la:.0f} m unlimited, {lb:.0f} m at 1.4 kWh", yes_if(lb > la)

    def lac_grows():
        pts = []
        for cid, cap in caps:
            if cap is not None and cid in d().ok_ids([cid]):
                pts.append((cap, d().sol(cid).lift_and_coast_fraction))
        if len(pts) < 2:
            raise NotAvailable("failed", "fewer than two energy-capped results")
        pts.sort()
        fr = [f for _, f in pts]
        mono = all(fr[i] >= fr[i + 1] - 0.01 for i in range(len(fr) - 1))
        text = ", ".join(f"{c:g}: {f * 100:.0f} %" for c, f in pts)
        return f"lift-and-coast share of the lap by cap [kWh]: {text} (criterion: grows as the cap falls, 1 % slack)", \
            yes_if(mono)

    def lac_majority():
        below = [(cap, cid) for cid, cap in caps if cap is not None and cap < majority_below_kwh - 1e-9]
        if not below:
            raise NotAvailable("missing", f"no cap below {majority_below_kwh:g} kWh in the sweep")
        ok = [(cap, cid) for cap, cid in below if cid in d().ok_ids([cid])]
        if not ok:
            raise NotAvailable("failed", f"no result below {majority_below_kwh:g} kWh")
        fr = [(cap, d().sol(cid).lift_and_coast_fraction) for cap, cid in sorted(ok)]
        text = ", ".join(f"{c:g} kWh: {f * 100:.0f} %" for c, f in fr)
        n_over = sum(f > majority for _, f in fr)
        return f"lift-and-coast share below {majority_below_kwh:g} kWh: {text}", \
            "yes" if n_over == len(fr) else "partly" if n_over else "no"

    def paddle():
        m = d().sol("enone").paddle_distance_m
        return f"regen paddle pressed over {m:.0f} m of the unlimited lap", yes_if(m > 0)

    def lines():
        a, b = d().sol("enone"), d().sol("e1.4")
        _, n0, n1 = interp_on(a, b, "n")
        dn = np.abs(n0 - n1)
        wider = float(np.mean(np.abs(n1)) - np.mean(np.abs(n0)))
        return (f"1.4 kWh against unlimited: largest lateral difference {np.max(dn):.2f} m, mean {np.mean(dn):.2f} m; "
                f"mean |n| {wider:+.2f} m with less energy (criterion: minor, largest below 1.5 m)"), \
            yes_if(float(np.max(dn)) < 1.5)

    def smooth():
        curve = d().fit.curve
        lo, hi = curve.domain_kwh
        return (f"quartic through {curve.n_points} binding caps on {lo:.3g}-{hi:.3g} kWh, rmse "
                f"{(curve.rmse_s or 0) * 1e3:.1f} ms, {'decreasing' if curve.is_decreasing() else 'not monotone'} "
                "(criterion: rmse below 50 ms and decreasing)"), \
            yes_if((curve.rmse_s or 0) < 0.05 and curve.is_decreasing())

    findings = [
        measure_finding("fig. 6", "Less energy cuts speed mostly on the high-speed sections.", speed_cut),
        measure_finding("fig. 7", "Under an energy cap a gap opens between drive and brake torque: lift-and-coast.",
                        lac_gap),
        measure_finding("fig. 8b", "Lift-and-coast grows as the energy cap is lowered.", lac_grows),
        measure_finding("fig. 8", "Below 1.4 kWh the car lifts and coasts over more than half of the lap.",
                        lac_majority),
        measure_finding("fig. 8a", "Even unlimited, the regen paddle is used (as brake bias).", paddle),
        measure_finding("fig. 9", "Energy limits change the racing line only slightly (a little wider).", lines),
        measure_finding("fig. 10", "Lap time against energy per lap is a smooth, regular quartic (eq. 54a).", smooth),
    ]
    return rows, findings
