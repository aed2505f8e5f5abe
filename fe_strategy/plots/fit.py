"""The lap-time-versus-energy figure (paper fig. 10): the sweep points, the fitted curve and the residuals.

``fit_figure(fitted)`` draws the binding points (filled) and the caps that did not bind (hollow, at the
energy the car used), the polynomial over its fitted domain, the unconstrained lap time above it
(dashed), and the residuals of the fitted points underneath.  Reading the fit from a results file and
writing the PNG is ``fe_strategy.report.figures.plot_fit``.
"""

from __future__ import annotations

import numpy as np

from fe_strategy.plots.lap import _figure, _grid


def fit_figure(fitted, title: str = ""):
    """Figure of a ``fe_strategy.strategy.curve_store.FileFit``."""
    curve = fitted.curve
    lo, hi = curve.domain_kwh
    fig = _figure(7.5, 6.0)
    top, bottom = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    e = np.linspace(lo, hi, 300)
    top.plot(e, curve.lap_time_s(e), color="#1f77b4", lw=1.8, label=curve.format())
    right = hi
    p = fitted.points
    if p is not None:
        b = p.binding
        top.plot(p.energy_used_kwh[b], p.lap_time_s[b], "o", color="#1f77b4", ms=6, label="sweep points (fitted)")
        if np.any(~b):
            top.plot(p.energy_used_kwh[~b], p.lap_time_s[~b], "o", mfc="none", color="#7f7f7f", ms=7,
                     label="cap not binding (excluded)")
        right = max(right, float(np.max(p.energy_used_kwh)))
        bottom.axhline(0.0, color="k", lw=0.6)
        bottom.plot(p.energy_used_kwh[b], p.residual_s[b], "o", color="#d62728", ms=5)
        bottom.vlines(p.energy_used_kwh[b], 0.0, p.residual_s[b], color="#d62728", lw=1.0)
    else:
        bottom.text(0.5, 0.5, "no points stored with this curve", ha="center", va="center",
                    transform=bottom.transAxes)
    unconstrained = curve.unconstrained_point()
    if unconstrained is not None:
        t_u, e_u = unconstrained
        right = max(right, e_u)
        top.hlines(t_u, hi, max(right, hi) + 0.05 * (hi - lo), colors="#2ca02c", linestyles="--",
                   label=f"unconstrained lap {t_u:.3f} s")
    top.axvspan(lo, hi, color="#1f77b4", alpha=0.06, lw=0)
    top.set_ylabel("lap time [s]")
    rmse = "" if curve.rmse_s is None else f", rmse {curve.rmse_s * 1e3:.1f} ms"
    top.set_title(title or f"lap time against energy per lap: degree {curve.degree} on {lo:g}-{hi:g} kWh, "
                  f"{curve.n_points} points{rmse}", fontsize=9)
    top.legend(fontsize=8, framealpha=0.85)
    bottom.set_ylabel("residual [s]")
    bottom.set_xlabel("energy per lap [kWh]")
    _grid(top)
    _grid(bottom)
    return fig
