"""The figure of ``fe-strategy compare``: a logged lap over the optimal one against distance.

Top: both speeds, the corners labelled T1, T2 ... at the optimal lap's minimum-speed points, the braking
points marked (triangles); bottom: delta_t(s) = t_log - t_opt (above zero: the log is behind), the segment
boundaries dotted and each segment's delta written at its middle.

It draws a ``LapComparison`` (``fe_strategy.report.compare``), read through its attributes only.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

DPI = 110
LOG_COLOUR = "#d62728"
OPT_COLOUR = "#1f77b4"


def compare_figure(comparison) -> Figure:
    c = comparison
    curves = c.curves
    # Figure objects with an Agg canvas: no pyplot state (as the other plots modules).
    fig = Figure(figsize=(12, 7.5), layout="constrained")
    FigureCanvasAgg(fig)
    ax, ax_d = fig.subplots(2, 1, sharex=True, height_ratios=[3, 1.6])
    log_name = Path(c.log_path).name
    ax.plot(curves.s_m, curves.speed_opt_kmh, color=OPT_COLOUR, lw=1.3,
            label=f"optimal: {c.case_id} ({c.lap_time_opt_s:.3f} s)")
    ax.plot(curves.s_m, curves.speed_log_kmh, color=LOG_COLOUR, lw=1.1,
            label=f"log: {log_name} ({c.lap_time_log_s:.3f} s)")
    top = float(np.max([curves.speed_opt_kmh.max(), curves.speed_log_kmh.max()]))
    bottom = float(np.min([curves.speed_opt_kmh.min(), curves.speed_log_kmh.min()]))
    ax.set_ylim(max(bottom - 0.12 * (top - bottom), 0.0), top + 0.05 * (top - bottom))
    for corner in c.corners:
        ax.annotate(corner.name, (corner.s_min_opt_m, corner.min_opt_kmh), xytext=(0, -14),
                    textcoords="offset points", ha="center", va="top", fontsize=8, fontweight="bold",
                    bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="0.6", lw=0.5, alpha=0.9))
        for s_brake, colour, speed in ((corner.brake_opt_s_m, OPT_COLOUR, curves.speed_opt_kmh),
                                       (corner.brake_log_s_m, LOG_COLOUR, curves.speed_log_kmh)):
            if s_brake is not None:
                ax.plot([s_brake], [float(np.interp(s_brake, curves.s_m, speed))], marker="v", ms=5,
                        color=colour, ls="none")
    ax.plot([], [], marker="v", color="0.4", ls="none", label="braking points")
    ax.set_ylabel("speed [km/h]")
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.legend(fontsize=8, loc="lower right", framealpha=0.9)
    ax.set_title(f"{log_name} against {c.case_id} on {c.track}: {c.delta_s:+.3f} s "
                 f"({'lost' if c.delta_s >= 0 else 'gained'} by the log)", fontsize=10)

    d = curves.delta_t_s
    ax_d.plot(curves.s_m, d, color="k", lw=1.0)
    ax_d.fill_between(curves.s_m, 0.0, d, where=d >= 0, color=LOG_COLOUR, alpha=0.25, lw=0)
    ax_d.fill_between(curves.s_m, 0.0, d, where=d < 0, color="#2ca02c", alpha=0.25, lw=0)
    ax_d.axhline(0.0, color="0.3", lw=0.6)
    for k, seg in enumerate(c.segments):
        for a in (ax, ax_d):
            a.axvline(seg.s_end_m, color="0.65", lw=0.5, ls=":", zorder=0)
        # Narrow segments take turns one line lower, so neighbouring labels do not run into each other.
        low = seg.s_end_m - seg.s_start_m < 0.05 * c.length_m and k % 2 == 1
        ax_d.annotate(f"{seg.name}\n{seg.delta_s:+.2f}", (0.5 * (seg.s_start_m + seg.s_end_m), 1.0),
                      xycoords=("data", "axes fraction"), xytext=(0, -22 if low else -3),
                      textcoords="offset points", ha="center", va="top", fontsize=6.5, color="0.25")
    span = float(np.ptp(d)) or 1.0
    ax_d.set_ylim(min(float(d.min()), 0.0) - 0.1 * span, max(float(d.max()), 0.0) + 0.45 * span)
    ax_d.set_ylabel("delta t = log - optimal [s]")
    ax_d.set_xlabel("distance along the centreline s [m]")
    ax_d.set_xlim(0.0, c.length_m)
    ax_d.grid(True, lw=0.3, alpha=0.5)
    return fig
