"""The figure of a speed trace at a calibration's fit: the fitted lap over the logged lap, and the residuals.

``speed_trace_figure(trace)`` takes a ``fe_strategy.study.calibration.result.SpeedTrace`` (duck-typed: the
log's and the model's s and speed, and the points' residuals) and draws, against the centreline distance,
the log (grey), the model's lap at the fitted values (blue) and the trace's points, fitted or held out
(corner minima and top speeds labelled); underneath, model - log at each point with the +/- sd band.
Speeds in m/s, as the calibration's residuals.  Writing the PNG is ``fe_strategy.report.calibration``.
"""

from __future__ import annotations

import numpy as np

from fe_strategy.plots.lap import _figure, _grid

__all__ = ["speed_trace_figure"]

LOG_COLOUR, MODEL_COLOUR, POINT_COLOUR = "0.55", "#1f77b4", "#d62728"


def speed_trace_figure(trace, title: str = ""):
    """Figure of one speed trace at the fit (``SpeedTrace``)."""
    fig = _figure(12.0, 6.5)
    top, bottom = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    top.plot(trace.log_s_m, trace.log_speed_ms, ".", color=LOG_COLOUR, ms=2.5, label=f"log ({trace.log_path.name})")
    if len(trace.model_s_m):
        top.plot(trace.model_s_m, trace.model_speed_ms, color=MODEL_COLOUR, lw=1.3, label="model at the fit")
    kind = "held out" if trace.held_out else "fitted"
    points = [r for r in trace.points if r.ok]
    s = np.array([r.s_m for r in points])
    residual = np.array([r.model - r.observed for r in points])
    if points:
        top.plot(s, [r.observed for r in points], "o", mfc="none", color=POINT_COLOUR, ms=6,
                 label=f"{kind} points ({trace.points_label})")
        for r in points:
            if r.point_kind == "corner minimum":  # the corner's number under its minimum
                top.annotate(r.point_label, (r.s_m, r.observed), xytext=(0, -11), textcoords="offset points",
                             ha="center", fontsize=7, color="0.3")
        bottom.axhspan(-trace.sd_ms, trace.sd_ms, color=POINT_COLOUR, alpha=0.08, lw=0, label=f"+/- sd {trace.sd_ms:g}")
        bottom.vlines(s, 0.0, residual, color=POINT_COLOUR, lw=1.0)
        bottom.plot(s, residual, "o", color=POINT_COLOUR, ms=3.5)
    bottom.axhline(0.0, color="k", lw=0.6)
    rms = float(np.sqrt(np.mean(residual**2))) if len(residual) else float("nan")
    top.set_title(title or f"{trace.id} ({kind}, case {trace.case_id}): {len(points)} points, RMS residual "
                  f"{rms:.3g} m/s", fontsize=10)
    top.set_ylabel("speed [m/s]")
    top.legend(fontsize=8, framealpha=0.85, loc="lower right")
    bottom.set_ylabel("model - log [m/s]")
    bottom.set_xlabel("distance along the centreline s [m]")
    right = max([float(np.max(a)) for a in (trace.log_s_m, trace.model_s_m) if len(a)] or [1.0])
    bottom.set_xlim(0.0, right)
    _grid(top)
    _grid(bottom)
    return fig
