"""Figures of solved laps, cases overlaid, in the spirit of the paper's (sec. 4):

* ``map``: racing line on the track coloured by speed (fig. 5, 9) and the lateral offset n(s);
* ``speed``: speed against distance (fig. 6);
* ``torques``: drive, brake-pedal and regen torque against distance, one panel per case (fig. 7, 17);
* ``thermal``: irreversible and reversible heat generation and battery temperature (fig. 12, 15, 18);
* ``gg``: G-G diagram from ax, ay (fig. 21);
* ``energy``: cumulative RESS energy out while driving and regenerated, the regenerated energy by axle
  (rear and front MGU), and the net energy (fig. 22);
* ``time_delta``: time difference to the first case against distance (interpolated on s).

Each takes the cases as ``PlotCase`` objects (a solved lap with its spec and colour) and the track or None,
and returns the figure; ``BUILDERS`` names them.  Reading a results file and writing the PNGs is
``fe_strategy.report.figures.plot_results``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure

FIGURES = ("map", "speed", "torques", "thermal", "gg", "energy", "time_delta")
G = 9.81
DPI = 110
# Most cases drawn with one panel each (torques); the rest are listed in the figure title.
MAX_PANELS = 8
COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#7f7f7f",
           "#bcbd22")
TORQUE_TOL_NM = 5.0


@dataclass
class PlotCase:
    case_id: str
    solution: object            # LapSolution
    spec: dict = field(default_factory=dict)
    colour: str = "k"

    @property
    def label(self) -> str:
        sp = self.spec
        parts = []
        if sp.get("power_limit_kw") is not None:
            parts.append(f"{sp['power_limit_kw']:g} kW")
        if sp.get("energy_cap_kwh") is not None:
            parts.append(f"E<={sp['energy_cap_kwh']:g} kWh")
        if sp.get("delta_t_cap_k") is not None:
            parts.append(f"dT<={sp['delta_t_cap_k']:g} K")
        return f"{self.case_id} ({', '.join(parts)})" if parts else self.case_id

    @property
    def ch(self) -> dict:
        return self.solution.channels

    @property
    def has_front_mgu(self) -> bool | None:
        """The car has a front motor, from the stored car (None for a spec without the car's parameters)."""
        car = self.spec.get("car")
        if isinstance(car, dict) and "driveline.front_motor" in car:
            return float(car["driveline.front_motor"]) >= 0.5
        return None


def _figure(width: float, height: float) -> Figure:
    # Figure objects with an Agg canvas: no pyplot state, no global backend switch (as plots/track.py).
    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _legend(ax, n_cases: int, **kw) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, framealpha=0.85, ncol=1 if n_cases <= 5 else 2, **kw)


def _grid(ax) -> None:
    ax.grid(True, lw=0.3, alpha=0.5)


def _cumulative(sol, values) -> np.ndarray:
    """Time integral from the start to every node: trapezoids in s (smooth; the uneven Radau weights would
    draw steps), scaled to end at the solution's own lap integral (e.g. regen_kwh)."""
    s = np.asarray(sol.channels["s"], dtype=float)
    f = np.asarray(values, dtype=float) * np.asarray(sol.channels["sf"], dtype=float)
    trap = np.concatenate([[0.0], np.cumsum(0.5 * (f[1:] + f[:-1]) * np.diff(s))])
    exact = sol.integrate_s(f)
    return trap * (exact / trap[-1]) if abs(trap[-1]) > 1e-12 else trap


def _corner_marks(ax, track, top: bool = True) -> None:
    """Corner apexes as dotted lines with their numbers along the top of a distance axis."""
    if track is None:
        return
    for c in track.corners():
        ax.axvline(c.s_apex_m, color="0.6", lw=0.6, ls=":", zorder=0)
        # Inside the top edge, so the labels never collide with a panel title.
        ax.annotate(f"T{c.number}", (c.s_apex_m, 1.0 if top else 0.0), xycoords=("data", "axes fraction"),
                    xytext=(0, -3 if top else 3), textcoords="offset points", ha="center",
                    va="top" if top else "bottom", fontsize=7, color="0.35",
                    bbox=dict(boxstyle="round,pad=0.1", fc="white", ec="none", alpha=0.7))


def _distance_axis(ax, cases) -> None:
    ax.set_xlim(0.0, max(float(c.ch["s"][-1]) for c in cases))
    ax.set_xlabel("distance along the centreline s [m]")


# ---------------------------------------------------------------------------------------------- figures


def map_figure(cases: list[PlotCase], track=None) -> Figure:
    first = cases[0]
    x, y = first.ch["x"], first.ch["y"]
    aspect = float(np.clip(np.ptp(y) / max(np.ptp(x), 1e-9), 0.4, 1.3))
    fig = _figure(11, 8.0 * aspect + 3.8)
    gs = fig.add_gridspec(2, 1, height_ratios=[8.0 * aspect, 2.8])
    ax, ax_n = fig.add_subplot(gs[0]), fig.add_subplot(gs[1])
    if track is not None:
        s = track.s_grid(1.0)
        s = np.append(s, track.length_m)
        xl, yl = track.to_xy(s, track.w_left(s))
        xr, yr = track.to_xy(s, -track.w_right(s))
        ax.fill(np.concatenate([xl, xr[::-1]]), np.concatenate([yl, yr[::-1]]), color="0.92", lw=0, zorder=0)
        ax.plot(xl, yl, color="0.55", lw=0.7)
        ax.plot(xr, yr, color="0.55", lw=0.7, label="track edges")
        extent = max(np.ptp(xl), np.ptp(yl))
        for c in track.corners():
            n_out = -(track.w_right(c.s_apex_m) + 0.03 * extent) if c.direction == "left" else \
                track.w_left(c.s_apex_m) + 0.03 * extent
            lx, ly = track.to_xy(c.s_apex_m, n_out)
            ax.annotate(str(c.number), (float(lx), float(ly)), ha="center", va="center", fontsize=9,
                        fontweight="bold", bbox=dict(boxstyle="circle,pad=0.2", fc="white", ec="0.4", lw=0.6))
        bx, by = track.to_xy(np.zeros(2), np.array([float(track.w_left(0.0)), -float(track.w_right(0.0))]) * 1.3)
        ax.plot(bx, by, color="k", lw=2.5, solid_capstyle="butt", label="start/finish")
    speed = first.ch["u"] * 3.6
    pts = np.column_stack([x, y]).reshape(-1, 1, 2)
    segs = np.concatenate([pts[:-1], pts[1:]], axis=1)
    lc = LineCollection(segs, cmap="turbo", linewidths=2.6, zorder=3)
    lc.set_array(0.5 * (speed[:-1] + speed[1:]))
    ax.add_collection(lc)
    cb = fig.colorbar(lc, ax=ax, shrink=0.8, pad=0.01)
    cb.set_label(f"speed of {first.case_id} [km/h]")
    for c in cases[1:]:
        ax.plot(c.ch["x"], c.ch["y"], color=c.colour, lw=0.9, zorder=4, label=f"line of {c.label}")
    ax.plot([], [], color="k", lw=2.6, label=f"line of {first.label} (coloured by speed)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    _grid(ax)
    _legend(ax, len(cases), loc="best")
    ax.set_title("racing line", fontsize=10)
    for c in cases:
        ax_n.plot(c.ch["s"], c.ch["n"], color=c.colour, lw=1.1, label=c.label)
    if track is not None:
        s = track.s_grid(2.0)
        ax_n.fill_between(s, -track.w_right(s), track.w_left(s), color="0.92", lw=0, zorder=0, label="track")
    _corner_marks(ax_n, track)
    _distance_axis(ax_n, cases)
    ax_n.set_ylabel("lateral offset n [m] (left > 0)")
    _grid(ax_n)
    _legend(ax_n, len(cases), loc="upper right")
    fig.suptitle("Racing line and lateral position", fontsize=12)
    return fig


def speed_figure(cases: list[PlotCase], track=None) -> Figure:
    fig = _figure(12, 5.0)
    ax = fig.add_subplot()
    for c in cases:
        ax.plot(c.ch["s"], c.ch["u"] * 3.6, color=c.colour, lw=1.3,
                label=f"{c.label}: {c.solution.lap_time_s:.2f} s")
    _corner_marks(ax, track)
    _distance_axis(ax, cases)
    ax.set_ylabel("speed u [km/h]")
    _grid(ax)
    _legend(ax, len(cases), loc="lower right")
    fig.suptitle("Speed against distance", fontsize=12)
    return fig


def torques_figure(cases: list[PlotCase], track=None) -> Figure:
    shown = cases[:MAX_PANELS]
    fig = _figure(12, 1.0 + 2.6 * len(shown))
    axes = fig.subplots(len(shown), 1, sharex=True, squeeze=False)[:, 0]
    for ax, c in zip(axes, shown, strict=True):
        s = c.ch["s"]
        coast = (c.ch["torque_drive"] <= TORQUE_TOL_NM) & (c.ch["torque_brake"] >= -TORQUE_TOL_NM)
        ax.fill_between(s, 0, 1, where=coast, transform=ax.get_xaxis_transform(), color="0.85", lw=0,
                        label="lift and coast")
        ax.plot(s, c.ch["torque_drive"], color="#2ca02c", lw=1.2, label="drive")
        ax.plot(s, c.ch["torque_brake"], color="#d62728", lw=1.2, label="brake pedal")
        ax.plot(s, c.ch["torque_regen"], color="#1f77b4", lw=1.2, label="regen")
        ax.axhline(0.0, color="0.4", lw=0.5)
        ax.set_ylabel("torque [N m]")
        ax.set_title(f"{c.label}: lift and coast {c.solution.lift_and_coast_m():.0f} m", fontsize=10, loc="left")
        _grid(ax)
        _legend(ax, 4, loc="upper right")
        _corner_marks(ax, track)
    _distance_axis(axes[-1], cases)
    title = "Drive, brake-pedal and regenerative torque (wheel torques)"
    if len(cases) > len(shown):
        title += f"; not shown: {', '.join(c.case_id for c in cases[len(shown):])}"
    fig.suptitle(title, fontsize=12)
    return fig


def thermal_figure(cases: list[PlotCase], track=None) -> Figure:
    fig = _figure(12, 9.5)
    ax_irr, ax_rev, ax_t = fig.subplots(3, 1, sharex=True)
    for c in cases:
        s = c.ch["s"]
        ax_irr.plot(s, c.ch["q_irr"] / 1e3, color=c.colour, lw=1.1, label=c.label)
        ax_rev.plot(s, c.ch["q_rev"] / 1e3, color=c.colour, lw=1.1, label=c.label)
        ax_t.plot(s, c.ch["t_batt_c"], color=c.colour, lw=1.3,
                  label=f"{c.label}: dT = {c.solution.delta_t_k:.2f} K")
    ax_irr.set_ylabel("irreversible heat\nQ_irr [kW]")
    ax_rev.set_ylabel("reversible heat\nQ_rev [kW]")
    ax_rev.axhline(0.0, color="0.4", lw=0.5)
    ax_t.set_ylabel("battery temperature\nT_b [degC]")
    for ax in (ax_irr, ax_rev, ax_t):
        _grid(ax)
        _corner_marks(ax, track)
    _legend(ax_irr, len(cases), loc="upper right")
    _legend(ax_t, len(cases), loc="upper left")
    _distance_axis(ax_t, cases)
    fig.suptitle("Battery heat generation and temperature", fontsize=12)
    return fig


def gg_figure(cases: list[PlotCase], track=None) -> Figure:
    fig = _figure(8, 7.5)
    ax = fig.add_subplot()
    lim = 0.0
    for c in cases:
        ax_g, ay_g = c.ch["ax"] / G, c.ch["ay"] / G
        lim = max(lim, float(np.max(np.abs(ax_g))), float(np.max(np.abs(ay_g))))
        ax.scatter(ay_g, ax_g, s=7, color=c.colour, alpha=0.55, lw=0, label=c.label)
    ax.axhline(0.0, color="0.4", lw=0.5)
    ax.axvline(0.0, color="0.4", lw=0.5)
    lim = 1.1 * max(lim, 0.1)
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.set_xlabel("lateral acceleration a_y [g] (left > 0)")
    ax.set_ylabel("longitudinal acceleration a_x [g] (accelerating > 0)")
    _grid(ax)
    _legend(ax, len(cases), loc="lower right", markerscale=2.5)
    fig.suptitle("G-G diagram", fontsize=12)
    return fig


def _regen_by_axle(ax, c: PlotCase) -> None:
    """Cumulative RESS energy regenerated through the rear MGU (solid) and the front one (dashed; none drawn
    for a lap that regenerated nothing in front, the legend says why)."""
    sol, s = c.solution, c.ch["s"]
    front_w, rear_w = sol.regen_ress_by_axle_w
    if sol.regen_front_kwh > 0.0:
        front = f"front {sol.regen_front_kwh:.3f} kWh"
        ax.plot(s, _cumulative(sol, front_w) / 3.6e6, color=c.colour, lw=1.3, ls="--")
    else:
        front = "no front MGU" if c.has_front_mgu is False else "no front regen"
    brakes = f"friction brakes {sol.friction_brake_kwh:.3f} kWh"
    ax.plot(s, _cumulative(sol, rear_w) / 3.6e6, color=c.colour, lw=1.3,
            label=f"{c.label}: rear {sol.regen_rear_kwh:.3f} kWh, {front}; {brakes}")


def energy_figure(cases: list[PlotCase], track=None) -> Figure:
    fig = _figure(12, 11.0)
    ax_e, ax_axle, ax_net = fig.subplots(3, 1, sharex=True)
    for c in cases:
        sol, s = c.solution, c.ch["s"]
        ax_e.plot(s, _cumulative(sol, c.ch["power_drive_ress"]) / 3.6e6, color=c.colour, lw=1.3,
                  label=f"{c.label}: out {sol.propel_kwh:.3f}, regenerated {sol.regen_kwh:.3f} kWh")
        ax_e.plot(s, _cumulative(sol, c.ch["power_regen_ress"]) / 3.6e6, color=c.colour, lw=1.3, ls="--")
        _regen_by_axle(ax_axle, c)
        ax_net.plot(s, c.ch["energy_j"] / 3.6e6, color=c.colour, lw=1.3, label=f"{c.label}: {sol.energy_kwh:.3f} kWh")
        cap = c.spec.get("energy_cap_kwh")
        if cap is not None:
            ax_net.axhline(cap, color=c.colour, lw=0.8, ls=":")
    ax_e.set_ylabel("cumulative RESS energy [kWh]\n(solid: out, dashed: regenerated)")
    ax_axle.set_ylabel("cumulative RESS energy\nregenerated [kWh]\n(solid: rear MGU, dashed: front)")
    ax_net.set_ylabel("net RESS energy used [kWh]\n(dotted: the cap)")
    for ax in (ax_e, ax_axle, ax_net):
        _grid(ax)
        _corner_marks(ax, track)
        _legend(ax, len(cases), loc="upper left")
    _distance_axis(ax_net, cases)
    fig.suptitle("Energy out of and back into the RESS, and the regenerated energy by axle", fontsize=12)
    return fig


def time_delta_figure(cases: list[PlotCase], track=None) -> Figure:
    fig = _figure(12, 5.0)
    ax = fig.add_subplot()
    ref = cases[0]
    s_ref, t_ref = ref.ch["s"], ref.ch["t"]
    ax.axhline(0.0, color=ref.colour, lw=1.3, label=f"{ref.label} (reference)")
    for c in cases[1:]:
        s_c = c.ch["s"]
        # On the reference's distances; both laps run over the same s in [0, L].
        dt = np.interp(s_ref, s_c, c.ch["t"]) - t_ref
        ax.plot(s_ref, dt, color=c.colour, lw=1.3, label=f"{c.label}: {dt[-1]:+.2f} s at the line")
    _corner_marks(ax, track)
    _distance_axis(ax, cases)
    ax.set_ylabel(f"time difference to {ref.case_id} [s]\n(> 0: behind)")
    _grid(ax)
    _legend(ax, len(cases), loc="upper left")
    fig.suptitle(f"Time difference to {ref.case_id} against distance", fontsize=12)
    return fig


BUILDERS = {"map": map_figure, "speed": speed_figure, "torques": torques_figure, "thermal": thermal_figure,
            "gg": gg_figure, "energy": energy_figure, "time_delta": time_delta_figure}
