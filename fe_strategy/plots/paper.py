"""Figures of the paper report that are not lap figures (drawn for fe_strategy.report.paper_figures).

* ``channel_figure``: one channel against distance, cases overlaid (fig. 13, the RESS current);
* ``xy_figure``: points and lines of one quantity against another (fig. 8b, fig. 16), with the paper's
  printed points marked;
* ``curves_figure``: lap time against energy per lap for several curves (fig. 20: ours and the printed).
"""

from __future__ import annotations

import numpy as np

from fe_strategy.plots.lap import _figure, _grid, _legend


def channel_figure(cases, channel: str, ylabel: str, title: str):
    fig = _figure(10.0, 4.0)
    ax = fig.subplots()
    for case in cases:
        ax.plot(case.ch["s"], case.ch[channel], color=case.colour, lw=1.0, label=case.label)
    ax.set_xlabel("distance [m]")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    _legend(ax, len(cases))
    _grid(ax)
    return fig


def xy_figure(series, xlabel: str, ylabel: str, title: str, marks=(), hline=None):
    """``series``: (label, xs, ys); ``marks``: the paper's points (x, y, label or None)."""
    fig = _figure(7.0, 4.5)
    ax = fig.subplots()
    for label, xs, ys in series:
        ax.plot(xs, ys, "o-", lw=1.4, ms=5, label=label)
    first = True
    for x, y, label in marks:
        ax.plot([x], [y], "s", color="#7f7f7f", mfc="none", ms=8, label=(label or "paper") if first else None)
        first = False
    if hline is not None:
        ax.axhline(hline[0], color="#7f7f7f", ls=":", lw=1.0, label=hline[1])
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    _grid(ax)
    return fig


def curves_figure(curves, title: str):
    """``curves``: (label, EnergyCurve, line style, colour); each drawn over its own domain."""
    fig = _figure(7.5, 5.0)
    ax = fig.subplots()
    for label, curve, style, colour in curves:
        lo, hi = curve.domain_kwh
        e = np.linspace(lo, hi, 200)
        ax.plot(e, [curve.polynomial_s(x) for x in e], style, color=colour, lw=1.6, label=label)
    ax.set_xlabel("energy per lap [kWh]")
    ax.set_ylabel("lap time [s]")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    _grid(ax)
    return fig
