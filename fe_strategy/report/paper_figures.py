"""The figures of the paper report: which figure of sec. 4 is drawn from which cases, and the drawing.

``PAPER_FIGURES`` lists them; ``draw_section_figures(section, ctx, fig_dir)`` draws a section's figures
into ``fig_dir`` and links each to the findings of its paper figure.  A figure that cannot be drawn is a
note in the report, never an error of the batch.
"""

from __future__ import annotations

from pathlib import Path

from fe_strategy.plots import lap, paper
from fe_strategy.plots.fit import fit_figure
from fe_strategy.report.comparison import WIDE_DOMAIN_KWH, Context, NotAvailable, printed_curve, sweep_caps
from fe_strategy.report.figures import case_track
from fe_strategy.report.paper_values import printed

# (file name, kind, section, case ids, the paper figure it belongs to).  Kinds are the figures of
# fe_strategy.plots.lap, or "fit", "lac", "current", "dt_curve", "gen_curves" (fe_strategy.plots.paper).
PAPER_FIGURES = (
    ("fig05_map", "map", "4.1", ("ref1", "ref2"), "fig. 5a, b, d"),
    ("fig05_speed", "speed", "4.1", ("ref1", "ref2"), "fig. 5c"),
    ("fig06_speed", "speed", "4.2", ("enone", "e1.8", "e1.6", "e1.4"), "fig. 6"),
    ("fig07_torques", "torques", "4.2", ("enone", "e1.4"), "fig. 7"),
    ("fig08_lift_and_coast", "lac", "4.2", (), "fig. 8b"),
    ("fig09_map", "map", "4.2", ("enone", "e1.4"), "fig. 9"),
    ("fig10_energy_fit", "fit", "4.2", (), "fig. 10"),
    ("fig11_thermal", "thermal", "4.3.1", ("fig11_none", "fig11_e1.8", "fig11_e1.6", "fig11_e1.4"), "fig. 11"),
    ("fig12_thermal", "thermal", "4.3.1", ("soc1_tb25", "soc0.5_tb25", "soc0.1_tb25"), "fig. 12"),
    ("fig13_current", "current", "4.3.1", ("soc1_tb25", "soc0.5_tb25", "soc0.1_tb25"), "fig. 13"),
    ("fig14a_thermal", "thermal", "4.3.1", ("soc1_tb35", "soc0.5_tb35", "soc0.1_tb35"), "fig. 14a"),
    ("fig14b_thermal", "thermal", "4.3.1", ("soc0.1_tb35", "soc0.1_tb55"), "fig. 14b"),
    ("fig15_thermal", "thermal", "4.3.2", ("dtnone", "dt0.67", "dt0.48"), "fig. 15-16"),
    ("fig16_lap_time_vs_delta_t", "dt_curve", "4.3.2", ("dtnone", "dt0.75", "dt0.67", "dt0.58", "dt0.48"),
     "fig. 15-16"),
    ("fig17_torques", "torques", "4.3.2", ("dtnone", "dt0.67", "dt0.48"), "fig. 17"),
    ("fig18_speed", "speed", "4.3.2", ("dtnone", "dt0.67", "dt0.48"), "fig. 18"),
    ("fig19_torques", "torques", "4.3.3", ("r1", "r1.2", "r0.5"), "fig. 19a"),
    ("fig19_thermal", "thermal", "4.3.3", ("r1", "r1.2", "r0.5"), "fig. 19a"),
    ("fig19_speed", "speed", "4.3.3", ("r1", "r1.2", "r0.5"), "fig. 19a"),
    ("fig20_energy_curves", "gen_curves", "4.4", (), "fig. 20"),
    ("fig21_speed", "speed", "4.4", ("table7_gen2", "table7_gen3"), "fig. 21b"),
    ("fig21_gg", "gg", "4.4", ("table7_gen2", "table7_gen3"), "fig. 21b"),
    ("fig22_energy", "energy", "4.4", ("table7_gen2", "table7_gen3"), "fig. 22"),
    ("fig23_thermal", "thermal", "4.4", ("table7_gen2", "table7_gen3"), "fig. 23"),
)


def _thermal_cap_marks() -> list[tuple[float, float, str | None]]:
    """The paper's points of fig. 16: (temperature rise in K, lap time in s, legend label or None)."""
    return [(printed("sec4_3_2.no_cap_delta_t"), printed("sec4_3_2.no_cap_lap_time"), "paper"),
            (printed("sec4_3_2.cap_067"), printed("sec4_3_2.cap_067_lap_time"), None),
            (printed("sec4_3_2.cap_048"), printed("sec4_3_2.cap_048_lap_time"), None)]


def draw_figure(name: str, kind: str, key: str, case_ids, ctx: Context,
                fig_dir: Path) -> tuple[Path | None, str | None]:
    """Draw one figure; (path, None) or (None, why it was not drawn)."""
    data = ctx.section(key)
    fig = None
    if kind in lap.BUILDERS or kind in ("current", "dt_curve"):
        ok = data.ok_ids(case_ids)
        if not ok:
            return None, f"no case is a result ({', '.join(case_ids)})"
        cases = [lap.PlotCase(c, data.sol(c), data.spec(c), lap.COLOURS[i % len(lap.COLOURS)])
                 for i, c in enumerate(ok)]
        if kind == "current":
            fig = paper.channel_figure(cases, "current", "RESS current [A]", "current against distance (fig. 13)")
        elif kind == "dt_curve":
            pts = sorted((data.summary(c).delta_t_k, data.summary(c).lap_time_s, c) for c in ok)
            fig = paper.xy_figure([("ours", [p[0] for p in pts], [p[1] for p in pts])],
                                  "battery temperature rise reached [K]", "lap time [s]",
                                  "lap time against the temperature rise (fig. 16)", marks=_thermal_cap_marks())
        else:
            fig = lap.BUILDERS[kind](cases, case_track(cases[0].spec, cases[0].ch["s"][-1]))
    elif kind == "fit":
        fig = fit_figure(data.fit)
    elif kind == "lac":
        pts = []
        for cid, cap in sweep_caps(ctx, key):
            if cap is not None and data.ok_ids([cid]):
                sol = data.sol(cid)
                pts.append((sol.energy_kwh, sol.lift_and_coast_fraction * 100))
        if not pts:
            return None, "no energy-capped result"
        pts.sort()
        fig = paper.xy_figure([("ours", [p[0] for p in pts], [p[1] for p in pts])], "energy used [kWh]",
                              "lift-and-coast [% of the lap]", "lift-and-coast against energy per lap (fig. 8b)",
                              hline=(printed("sec4_2.lift_and_coast_majority") * 100, "half the lap"))
    elif kind == "gen_curves":
        curves = [("Gen2, eq. 54a (printed)", printed_curve(printed("eq54a.gen2_curve"), WIDE_DOMAIN_KWH), "--",
                   "#1f77b4"),
                  ("Gen3, sec. 4.4 (printed)", printed_curve(printed("sec4_4.gen3_curve"), WIDE_DOMAIN_KWH), "--",
                   "#d62728")]
        for label, k, colour in (("Gen2, ours", "4.2", "#1f77b4"), ("Gen3, ours", "4.4", "#d62728")):
            try:
                curves.append((label, ctx.section(k).fit.curve, "-", colour))
            except NotAvailable:
                pass
        fig = paper.curves_figure(curves, "lap time against energy per lap: Gen2 and Gen3 (fig. 20)")
    if fig is None:
        return None, f"unknown figure kind {kind}"
    path = fig_dir / f"{name}.png"
    fig.savefig(path, dpi=lap.DPI)
    return path, None


def draw_section_figures(sec, ctx: Context, fig_dir: Path) -> tuple[list[Path], list[str]]:
    """Draw the figures of report section ``sec`` (a SectionReport): each is added to ``sec.figures`` and to
    the findings of its paper figure, each one not drawn to ``sec.notes``.  Returns (drawn, batch notes)."""
    drawn, notes = [], []
    for fname, kind, fkey, ids, paper_fig in PAPER_FIGURES:
        if fkey != sec.key:
            continue
        try:
            path, why = draw_figure(fname, kind, fkey, ids, ctx, fig_dir)
        except NotAvailable as exc:
            path, why = None, exc.message
        except Exception as exc:  # a figure must not cost the report: say so in it
            path, why = None, f"{type(exc).__name__}: {exc}"
        if path is None:
            note = f"{fname}.png not drawn: {why}"
            sec.notes.append(note)
            notes.append(f"sec. {sec.key}: {note}")
            continue
        drawn.append(path)
        sec.figures.append(path)
        for f in sec.findings:
            if f.figure == paper_fig or paper_fig in f.figure:
                f.figures.append(path)
    return drawn, notes
