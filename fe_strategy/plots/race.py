"""The race-plan figure: energy per lap, battery temperature and SOC against lap, attack laps marked.

``race_figure(plan)`` returns the figure; ``plot_race(plan, path)`` writes it as PNG.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fe_strategy.plots.lap import DPI, _figure, _grid


def race_figure(plan, title: str = "", uniform_kwh: float | None = None):
    """Three panels sharing the lap axis; attack laps shaded, event laps hatched, the temperature limit and the SOC
    floor dashed; ``uniform_kwh``: the energy per lap of the uniform plan (eq. 54b), dotted."""
    laps = np.array([lp.lap for lp in plan.plan])
    fig = _figure(8.0, 7.5)
    ax_e, ax_t, ax_s = fig.subplots(3, 1, sharex=True)
    colours = {"race": "#1f77b4", "attack": "#d62728", "fcy": "#ffbf00", "safety_car": "#ff7f0e"}
    ax_e.bar(laps, [lp.energy_kwh for lp in plan.plan], color=[colours.get(lp.mode, "#7f7f7f") for lp in plan.plan])
    if uniform_kwh is not None:
        ax_e.axhline(uniform_kwh, color="k", ls=":", lw=1.0, label=f"uniform plan {uniform_kwh:.3f} kWh")
        ax_e.legend(loc="lower right", fontsize=8)
    ax_e.set_ylabel("energy per lap [kWh]")
    ax_t.plot(laps, [lp.t_batt_end_c for lp in plan.plan], "o-", color="#d62728", ms=3)
    if plan.t_batt_limit_c is not None:
        ax_t.axhline(plan.t_batt_limit_c, color="k", ls="--", lw=1.0, label=f"limit {plan.t_batt_limit_c:g} degC")
        ax_t.legend(loc="lower right", fontsize=8)
    ax_t.set_ylabel("battery temperature\nat the line [degC]")
    ax_s.plot(laps, [lp.soc_end for lp in plan.plan], "o-", color="#2ca02c", ms=3)
    if getattr(plan, "soc_floor", None):
        ax_s.axhline(plan.soc_floor, color="k", ls="--", lw=1.0, label=f"floor {plan.soc_floor:g}")
        ax_s.legend(loc="upper right", fontsize=8)
    ax_s.set_ylabel("SOC at the line [-]")
    ax_s.set_xlabel("lap")
    for ax in (ax_e, ax_t, ax_s):
        for lp in plan.plan:
            if lp.mode == "attack":
                ax.axvspan(lp.lap - 0.5, lp.lap + 0.5, color="#d62728", alpha=0.12, lw=0)
            elif lp.mode in ("fcy", "safety_car"):
                ax.axvspan(lp.lap - 0.5, lp.lap + 0.5, color="#ffbf00", alpha=0.2, lw=0)
        _grid(ax)
    ax_e.set_title(title or f"{plan.laps_completed} laps, {plan.race_time_s:.1f} s (red: attack mode, yellow: "
                   "FCY / safety car)", fontsize=10)
    return fig


def plot_race(plan, path: str | Path, title: str = "", uniform_kwh: float | None = None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    race_figure(plan, title, uniform_kwh).savefig(path, dpi=DPI)
    return path
