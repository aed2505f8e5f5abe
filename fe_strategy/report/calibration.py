"""The markdown report of a calibration, from its result object (nothing is solved here).

Sections: what was fitted (track, car, mesh, observations, solves and wall time), the fitted values with
their standard errors and verdicts, the correlation matrix, the residuals of the fitted and of the
held-out observations (a speed trace in one row: its points' RMS), and per speed trace its figure (the
fitted lap over the log, ``<report>-<trace id>-speed.png`` beside the report) and a table of its residuals'
RMS by kind of point.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from fe_strategy.data.toml_writer import write_atomic
from fe_strategy.errors import UserError
from fe_strategy.plots.lap import DPI
from fe_strategy.study.calibration.result import TraceSummary, grouped

__all__ = ["figure_name", "render_calibration", "write_calibration_report", "write_trace_figures"]


def _cell(text) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _g(value: float | None, spec: str = ".6g") -> str:
    if value is None:
        return "-"
    if not math.isfinite(value):
        return "unbounded" if value > 0 else "-"
    return format(value, spec)


def _parameter_lines(result) -> list[str]:
    lines = ["| parameter | unit | start | fitted | standard error | from the observations alone | prior | bounds | "
             "verdict |", "|---|---|---:|---:|---:|---:|---|---|---|"]
    for p in result.parameters:
        prior = "-" if p.prior_sd is None else f"{p.prior:g} +/- {p.prior_sd:g}"
        fitted = _g(p.value) + (f" (**{p.bound} bound**)" if p.bound else "")
        lines.append(f"| `{p.name}` | {p.unit} | {p.start:g} | {fitted} | {_g(p.se, '.3g')} | {_g(p.se_data, '.3g')} "
                     f"| {prior} | [{p.low:g}, {p.high:g}] | {_cell(p.verdict)} |")
    return lines


def _correlation_lines(result) -> list[str]:
    names = result.names
    if len(names) < 2:
        return ["One free parameter: no correlations."]
    lines = ["| | " + " | ".join(f"`{n}`" for n in names) + " |", "|---|" + "---:|" * len(names)]
    corr = np.asarray(result.correlation)
    for i, n in enumerate(names):
        lines.append(f"| `{n}` | " + " | ".join(_g(float(corr[i, j]), "+.3f") for j in range(len(names))) + " |")
    return lines


def _trace_row(t) -> str:
    if not t.ok:
        return (f"| {_cell(t.id)} | speed_trace ({len(t.points)} points) | **{t.status.upper()}**: {_cell(t.message)} "
                f"| - | {t.sd:g} | - | - | {_cell(t.source)} |")
    return (f"| {_cell(t.id)} | speed_trace ({len(t.points)} points; RMS, mean) | RMS {t.rms():.3g} {t.unit}, mean "
            f"{t.mean():+.3g} {t.unit} | the log | {t.sd:g} | RMS {t.rms_sd():.2f} | - | {_cell(t.source)} |")


def _residual_lines(residuals) -> list[str]:
    if not residuals:
        return ["None."]
    lines = ["| observation | quantity | model | observed | sd | residual [sd] | residual [%] | source |",
             "|---|---|---:|---:|---:|---:|---:|---|"]
    for r in grouped(residuals):
        if isinstance(r, TraceSummary):
            lines.append(_trace_row(r))
            continue
        if r.ok:
            model, in_sd, pct = _g(r.model, ".5g"), f"{r.residual_sd:+.2f}", f"{r.residual_pct:+.2f}"
        else:
            model, in_sd, pct = f"**{r.status.upper()}**: {_cell(r.message)}", "-", "-"
        unit = "" if r.unit == "-" else f" {r.unit}"
        lines.append(f"| {_cell(r.id)} | {_cell(r.quantity)} | {model}{unit if r.ok else ''} | {r.observed:.5g}{unit} "
                     f"| {r.sd:g} | {in_sd} | {pct} | {_cell(r.source)} |")
    return lines


def _rms(values: list[float]) -> float:
    return float(np.sqrt(np.mean(np.square(values)))) if values else float("nan")


def _counted(residuals) -> str:
    """How many observations; with speed traces, also how many residuals they make."""
    n = len(grouped(residuals))
    return str(n) if n == len(residuals) else f"{n} ({len(residuals)} residuals: a speed trace is one per point)"


def figure_name(report_path: Path, trace_id: str) -> str:
    """The file name of a speed trace's figure beside the report."""
    return f"{Path(report_path).stem}-{trace_id}-speed.png"


def _trace_lines(result, figures: dict[str, str]) -> list[str]:
    """Per speed trace: the figure and a table of the residuals' RMS by kind of point (and the corner points)."""
    if not result.traces:
        return []
    lines = ["## Speed traces", "",
             "Residual = model - log at each point (m/s): the model's ground speed on the lap at the fitted values, "
             "the log's speed at the same centreline distance.", ""]
    for tr in result.traces:
        summary = tr.summary
        kind = "held out, never fitted" if tr.held_out else "fitted"
        lines += [f"### `{tr.id}` ({kind}; case {tr.case_id}, log `{tr.log_path.name}`, {tr.points_label}, sd "
                  f"{tr.sd_ms:g} m/s)", ""]
        if tr.id in figures:
            lines += [f"![{tr.id}: the fitted lap against the log]({figures[tr.id]})", ""]
        lines += ["| points | n | mean residual [m/s] | RMS residual [m/s] | RMS [sd] | largest residual [m/s] "
                  "(at s) |", "|---|---:|---:|---:|---:|---|"]
        for kind in (None, *summary.kinds):
            chosen = [r for r in tr.points if r.ok and (kind is None or r.point_kind == kind)]
            if not chosen:
                lines.append(f"| {kind or 'all'} | {len(tr.points)} | - | - | - | the solve failed |")
                continue
            worst = max(chosen, key=lambda r: abs(r.model - r.observed))
            lines.append(f"| {kind or 'all'} | {len(chosen)} | {summary.mean(kind):+.3f} | {summary.rms(kind):.3f} | "
                         f"{_rms([r.residual_sd for r in chosen]):.2f} | {worst.model - worst.observed:+.3f} (s = "
                         f"{worst.s_m:.1f} m{', ' + worst.point_label if worst.point_label else ''}) |")
        lines.append("")
        if summary.kinds:
            lines += ["| point | s [m] | model [m/s] | log [m/s] | residual [m/s] | residual [sd] |",
                      "|---|---:|---:|---:|---:|---:|"]
            for r in tr.points:
                model = f"{r.model:.3f}" if r.ok else "-"
                res = f"{r.model - r.observed:+.3f} | {r.residual_sd:+.2f}" if r.ok else "- | -"
                lines.append(f"| {r.point_label} {r.point_kind} | {r.s_m:.1f} | {model} | {r.observed:.3f} | {res} |")
            lines.append("")
        else:
            lines += ["Each point's residual is in the record (`/evaluations/model`, ids `<trace>@<s_m>`).", ""]
    return lines


def render_calibration(result, figures: dict[str, str] | None = None) -> str:
    """The report of a ``CalibrationResult`` as markdown text; ``figures``: trace id -> its figure's file name."""
    fitted_ok = [r.residual_sd for r in result.fitted if r.ok]
    held_ok = [r.residual_pct for r in result.held_out if r.ok]
    unclear = [p for p in result.parameters if not p.identifiable]
    lines = [f"# Calibration `{result.name}`", ""]
    if result.description:
        lines += [result.description, ""]
    lines += [
        f"Calibration file `{result.file_label}`: track `{result.track}`, car `{result.car}`, mesh "
        f"{result.mesh[0]} x {result.mesh[1]}; {len(result.parameters)} free parameters, "
        f"{_counted(result.fitted)} fitted and {_counted(result.held_out)} held-out observations.",
        "",
        f"Solves: {result.solves} ({result.evaluations} evaluations of the residuals, {result.iterations} "
        f"iterations) in {result.wall_s:.1f} s wall time on {result.workers} worker process(es). Optimizer: "
        f"{_cell(result.optimizer_message)}",
        "",
        f"Cost 0.5 sum r^2 = {result.cost:.4g} (residuals in standard deviations); RMS fitted residual "
        f"{_rms(fitted_ok):.3g} sd" + (f"; RMS held-out residual {_rms(held_ok):.3g} %." if held_ok else "."),
        "",
        "## Fitted values",
        "",
        "Standard errors from (J^T J)^-1 at the optimum with the residuals scaled by their sd (no variance factor "
        "from the residuals); the column 'from the observations alone' leaves the priors out. A parameter is not "
        "identifiable when it correlates above 0.95 with another, when the observations alone pin it down less "
        "than its prior does, or when the fit ends on a bound (docs/correlation.md).",
        "",
        *_parameter_lines(result),
        "",
    ]
    if unclear:
        lines += ["**Not identifiable:** " + "; ".join(f"`{p.name}` ({_cell(p.verdict)})" for p in unclear), ""]
    else:
        lines += ["Every free parameter is identifiable from these observations.", ""]
    lines += ["## Correlations", "", *_correlation_lines(result), "",
              "## Residuals of the fitted observations", "", *_residual_lines(result.fitted), "",
              "## Residuals of the held-out observations (never fitted)", "", *_residual_lines(result.held_out), "",
              *_trace_lines(result, figures or {})]
    outputs = [("record of every evaluation", result.record_path), ("fitted car", result.car_path),
               ("calibrated track sidecar", result.track_path)]
    lines += ["## Files", ""] + [f"- {what}: `{path}`" for what, path in outputs if path is not None]
    lines += [f"- note: {_cell(n)}" for n in result.notes]
    return "\n".join(lines).rstrip() + "\n"


def write_trace_figures(result, report_path: Path) -> dict[str, str]:
    """Each speed trace's figure beside the report; trace id -> file name."""
    from fe_strategy.plots.calibration import speed_trace_figure

    out = {}
    for tr in result.traces:
        name = figure_name(report_path, tr.id)
        path = Path(report_path).with_name(name)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            speed_trace_figure(tr).savefig(path, dpi=DPI)
        except OSError as exc:
            raise UserError(f"{path}: cannot write the speed-trace figure ({exc.strerror})") from None
        out[tr.id] = name
    return out


def write_calibration_report(result, path: str | Path | None = None) -> Path:
    """Write the report (default: the result's ``report_path``, beside the record) and each speed trace's
    figure beside it; returns the report's path."""
    path = Path(path) if path is not None else Path(result.report_path)
    figures = write_trace_figures(result, path)
    write_atomic(path, render_calibration(result, figures))
    result.report_path = path
    return path
