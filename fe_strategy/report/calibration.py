"""The markdown report of a calibration, from its result object (nothing is solved here).

Sections: what was fitted (track, car, mesh, observations, solves and wall time), the fitted values with
their standard errors and verdicts, the correlation matrix, and the residuals of the fitted and of the
held-out observations.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from fe_strategy.data.toml_writer import write_atomic

__all__ = ["render_calibration", "write_calibration_report"]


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


def _residual_lines(residuals) -> list[str]:
    if not residuals:
        return ["None."]
    lines = ["| observation | quantity | model | observed | sd | residual [sd] | residual [%] | source |",
             "|---|---|---:|---:|---:|---:|---:|---|"]
    for r in residuals:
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


def render_calibration(result) -> str:
    """The report of a ``CalibrationResult`` as markdown text."""
    fitted_ok = [r.residual_sd for r in result.fitted if r.ok]
    held_ok = [r.residual_pct for r in result.held_out if r.ok]
    unclear = [p for p in result.parameters if not p.identifiable]
    lines = [f"# Calibration `{result.name}`", ""]
    if result.description:
        lines += [result.description, ""]
    lines += [
        f"Calibration file `{result.file_label}`: track `{result.track}`, car `{result.car}`, mesh "
        f"{result.mesh[0]} x {result.mesh[1]}; {len(result.parameters)} free parameters, {len(result.fitted)} fitted "
        f"and {len(result.held_out)} held-out observations.",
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
              "## Residuals of the held-out observations (never fitted)", "", *_residual_lines(result.held_out), ""]
    outputs = [("record of every evaluation", result.record_path), ("fitted car", result.car_path),
               ("calibrated track sidecar", result.track_path)]
    lines += ["## Files", ""] + [f"- {what}: `{path}`" for what, path in outputs if path is not None]
    lines += [f"- note: {_cell(n)}" for n in result.notes]
    return "\n".join(lines).rstrip() + "\n"


def write_calibration_report(result, path: str | Path | None = None) -> Path:
    """Write the report (default: the result's ``report_path``, beside the record); returns its path."""
    path = Path(path) if path is not None else Path(result.report_path)
    write_atomic(path, render_calibration(result))
    result.report_path = path
    return path
