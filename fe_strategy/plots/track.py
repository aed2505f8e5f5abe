"""Circuit figure: map (centreline, edges, corners, start/finish, direction) over curvature vs distance."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from fe_strategy.data.track import CORNER_CURVATURE_PER_M, Track
from fe_strategy.errors import UserError

LEFT_COLOUR, RIGHT_COLOUR = "#1f77b4", "#d62728"


def track_figure(track: Track) -> Figure:
    """One figure: the map on top, C(s) below, corners numbered in both."""
    # Size the map panel to the circuit's aspect ratio so long thin circuits do not waste the page.
    x, y = track.xy(track.s_grid(5.0))
    map_h = 8.5 * float(np.clip(np.ptp(y) / max(np.ptp(x), 1e-9), 0.4, 1.2)) + 0.8
    # Figure objects with an Agg canvas: no pyplot state, no global backend switch.
    fig = Figure(figsize=(10, map_h + 4.4), layout="constrained")
    FigureCanvasAgg(fig)
    gs = fig.add_gridspec(2, 1, height_ratios=[map_h, 3.4])
    ax_map, ax_c = fig.add_subplot(gs[0]), fig.add_subplot(gs[1])
    _draw_map(ax_map, track)
    _draw_curvature(ax_c, track)
    summ = track.summary()
    fig.suptitle(f"{track.title}\n{summ['length_m'] / 1000:.3f} km, {summ['corners']} corners, "
                 f"min radius {summ['min_radius_m']:.1f} m, width {summ['width_min_m']:.1f}-"
                 f"{summ['width_max_m']:.1f} m", fontsize=12)
    return fig


def save_track_figure(track: Track, path: str | Path) -> Path:
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        track_figure(track).savefig(path, dpi=110)
    except ValueError as exc:  # matplotlib: unsupported format
        raise UserError(f"{path}: cannot write the figure ({exc}); use a .png, .pdf or .svg name") from None
    except OSError as exc:
        raise UserError(f"{path}: cannot write the figure ({exc.strerror})") from None
    return path


def _draw_map(ax, track: Track) -> None:
    s = track.s_grid(1.0)
    s_closed = np.append(s, track.length_m)
    wl, wr = track.w_left(s_closed), track.w_right(s_closed)
    x, y = track.xy(s_closed)
    xl, yl = track.to_xy(s_closed, wl)
    xr, yr = track.to_xy(s_closed, -wr)
    ax.fill(np.concatenate([xl, xr[::-1]]), np.concatenate([yl, yr[::-1]]), color="0.9", lw=0, zorder=0)
    ax.plot(xl, yl, color=LEFT_COLOUR, lw=1.0, label="left edge")
    ax.plot(xr, yr, color=RIGHT_COLOUR, lw=1.0, label="right edge")
    ax.plot(x, y, color="0.35", lw=0.7, ls="--", label="smooth centreline")
    if len(track.raw_xy):
        ax.plot(track.raw_xy[:, 0], track.raw_xy[:, 1], ".", color="k", ms=1.2, alpha=0.4,
                label=f"raw points ({len(track.raw_xy)})")

    extent = max(np.ptp(x), np.ptp(y))
    label_offset = 0.035 * extent
    for c in track.corners():
        # Put the number outside the corner (away from the centre of curvature).
        n_out = -(track.w_right(c.s_apex_m) + label_offset) if c.direction == "left" else \
            track.w_left(c.s_apex_m) + label_offset
        lx, ly = track.to_xy(c.s_apex_m, n_out)
        ax.annotate(str(c.number), (float(lx), float(ly)), ha="center", va="center", fontsize=10,
                    fontweight="bold", bbox=dict(boxstyle="circle,pad=0.25", fc="white", ec="0.3", lw=0.8),
                    zorder=5)

    # Start/finish: a bar across the track at s = 0, labelled outside the right edge.
    bx, by = track.to_xy(np.zeros(2), np.array([float(track.w_left(0.0)), -float(track.w_right(0.0))]) * 1.6)
    ax.plot(bx, by, color="k", lw=3.0, solid_capstyle="butt", zorder=4, label="start/finish (s = 0)")
    tx, ty = track.to_xy(0.0, -(track.w_right(0.0) + 1.6 * label_offset))
    ax.annotate("S/F", (float(tx), float(ty)), ha="center", va="center", fontsize=9, fontweight="bold")

    # Direction of travel: an arrow along the centreline a little after the start.
    s_a = min(0.04 * track.length_m, 120.0)
    x0, y0 = track.xy(s_a)
    x1, y1 = track.xy(s_a + max(0.04 * extent, 20.0))
    ax.annotate("", xy=(float(x1), float(y1)), xytext=(float(x0), float(y0)),
                arrowprops=dict(arrowstyle="-|>,head_length=0.8,head_width=0.4", color="k", lw=2.0), zorder=6)

    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.legend(loc="best", fontsize=8, framealpha=0.85)
    ax.set_title(f"map ({track.direction}; arrow: direction of travel)", fontsize=10)


def _draw_curvature(ax, track: Track) -> None:
    s = track.s_grid(0.5)
    c = track.curvature(s)
    ax.axhline(0.0, color="0.5", lw=0.6)
    for sign in (1, -1):
        ax.axhline(sign * CORNER_CURVATURE_PER_M, color="0.4", lw=0.7, ls=":")
    ax.plot(s, c, color="k", lw=1.0)
    ymax = float(np.max(np.abs(c))) * 1.2
    for corner in track.corners():
        colour = LEFT_COLOUR if corner.direction == "left" else RIGHT_COLOUR
        spans = [(corner.s_start_m, corner.s_end_m)] if corner.s_end_m >= corner.s_start_m else \
            [(corner.s_start_m, track.length_m), (0.0, corner.s_end_m)]
        for a, b in spans:
            ax.axvspan(a, b, color=colour, alpha=0.15, lw=0)
        ca = float(track.curvature(corner.s_apex_m))
        ax.annotate(str(corner.number), (corner.s_apex_m, ca), xytext=(0, 6 if ca > 0 else -6),
                    textcoords="offset points", ha="center", va="bottom" if ca > 0 else "top", fontsize=9,
                    fontweight="bold", color=colour)
    ax.set_xlim(0.0, track.length_m)
    ax.set_ylim(-ymax, ymax)
    ax.set_xlabel("distance along the centreline s [m]")
    ax.set_ylabel("curvature C [1/m]  (left > 0)")
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.set_title(f"curvature; dotted: corner threshold |C| = 1/{1 / CORNER_CURVATURE_PER_M:.0f} 1/m; "
                 "shaded: corners (blue left, red right)", fontsize=10)
