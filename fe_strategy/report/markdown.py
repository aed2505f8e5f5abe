"""The paper report as markdown: the header, the wall time per section, the calibrated parameters, then per
section its rows (paper against ours) and findings.

``render(batch, fit_errors, sections, commit)`` returns the text; ``fit_errors`` is (study name, why) of
every energy fit that failed.
"""

from __future__ import annotations

import time

from fe_strategy.report.comparison import FLAG_PCT, SECTION_STUDIES, Row

VERDICT_TEXT = {"yes": "yes", "no": "**no**", "partly": "partly", "failed": "**FAILED**", "missing": "not run",
                "n/a": "n/a"}


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _num(value: float | None, decimals: int) -> str:
    if value is None:
        return "-"
    return f"{value:.{decimals}f}" if decimals > 0 else f"{value:.0f}"


def _row_md(row: Row) -> str:
    paper = "not printed" if row.paper is None else f"{row.paper:.10g}"   # as the paper prints it
    if row.status == "ok":
        ours = _num(row.ours, row.decimals)
        d = row.difference
        if d is None:
            diff = "-"
        else:
            diff = f"{d:+.1f} pp" if row.unit == "%" else f"{d:+.1f} %"
            if row.flagged:
                diff = f"**{diff}**"
    else:
        ours = f"**{row.status.upper()}**: {row.why}" if row.status != "n/a" else f"n/a: {row.why}"
        diff = "-"
    return f"| {_cell(row.label)} | {paper} | {_cell(ours)} | {diff} | {_cell(row.note)} |"


def _calibration(batch) -> list[str]:
    """Table lines of the cars' parameters calibrated on a published number (their ``C:`` sources)."""
    lines, seen = [], set()
    for r in batch.studies:
        for case in r.study.cases:
            car = case.car
            if car.name in seen:
                continue
            seen.add(car.name)
            for pname, info in car.parameters().items():
                src = str(info.get("source", ""))
                if src.startswith("C"):
                    lines.append(f"| {car.name} | `{pname}` | {info['value']:g} | {_cell(src)} |")
    return lines


def _header(batch, fit_errors: list[tuple[str, str]], commit: str) -> list[str]:
    from fe_strategy.study.store import MODEL_VERSION
    from fe_strategy.version import __version__

    mesh_line = "the studies' own mesh (the OCP default where a study has no [mesh])"
    if batch.mesh_intervals is not None:
        mesh_line = f"{batch.mesh_intervals} intervals (--mesh-intervals; a quick run, not the full accuracy)"
    mesh_detail = sorted({f"{r.study.mesh.intervals} x {r.study.mesh.degree}" for r in batch.studies})
    n_cases = sum(len(r.summaries) for r in batch.studies)
    failed = batch.failed
    out = ["# Reproduction of the paper's sec. 4: paper against ours", ""]
    out += [f"- commit: `{commit}`", f"- written: {time.strftime('%Y-%m-%d %H:%M:%S %z')}",
            f"- package {__version__}, model version {MODEL_VERSION}",
            f"- studies: `{batch.directory}` ({len(batch.studies)} studies, {n_cases} cases); results in "
            f"`{batch.out_dir}`",
            f"- mesh: {mesh_line}: {', '.join(mesh_detail) or '-'} (intervals x degree)",
            f"- workers: {batch.workers}",
            f"- wall time of the batch (solves and fits): {batch.wall_s:.1f} s ({batch.wall_s / 60:.1f} min); "
            "reused and copied cases cost nothing here, their stored solve times are listed per section (with "
            "--workers the sections run side by side: a section's wall time counts from the batch's start)",
            f"- cases that are not results: {len(failed)}" + (" (listed per section; the batch exits 1)" if failed
                                                              else "")]
    for name, err in fit_errors:
        out.append(f"- energy fit of {name} failed: {err}")
    out += ["", "Differences are ours against the paper's, in per cent of the paper's value (percentage points, pp, "
            f"for quantities that are per cents); those above {FLAG_PCT:g} % are in bold. A case that is not a result "
            "shows as FAILED with its status, never as a number. Findings are measured on our solutions; the "
            "criterion is stated with each.", ""]
    return out


def _section(sec) -> list[str]:
    out = [f"## {sec.key} {sec.title}", ""]
    if not sec.ran:
        return out + [f"Not run: study `{sec.study_name}` is not in this batch.", ""]
    out += [f"Study `{sec.study_name}` ({sec.n_cases} cases, results `{sec.results_file}`): "
            f"{_cell(sec.description)}", "",
            f"Wall time {sec.wall_s:.1f} s: {sec.solved} solved now, {sec.reused} reused"
            + (f", {sec.copied} the same case as an earlier section's (solved there, copied)" if sec.copied else "")
            + f"; stored solve time {sec.solver_time_s:.1f} s.", ""]
    if sec.failed:
        out += ["**Cases that are not results:**", ""]
        out += [f"- `{cid}`: **{status}**: {_cell(msg)}" for cid, status, msg in sec.failed]
        out.append("")
    if sec.fit_error:
        out += [f"**Energy fit failed:** {_cell(sec.fit_error)}", ""]
    out += ["| quantity | paper | ours | difference | note |", "| :-- | --: | --: | --: | :-- |"]
    out += [_row_md(r) for r in sec.rows]
    out += ["", "| figure | paper's finding | ours | shows it |", "| :-- | :-- | :-- | :-- |"]
    for f in sec.findings:
        figs = " ".join(f"[{p.stem}]({p.parent.name}/{p.name})" for p in f.figures)
        ours = f.ours + (f" ({figs})" if figs else "")
        out.append(f"| {f.figure} | {_cell(f.paper)} | {_cell(ours)} | {VERDICT_TEXT.get(f.verdict, f.verdict)} |")
    out.append("")
    if sec.figures:
        out += ["Figures: " + ", ".join(f"[{p.stem}]({p.parent.name}/{p.name})" for p in sec.figures), ""]
    for note in sec.notes:
        out.append(f"- note: {_cell(note)}")
    if sec.notes:
        out.append("")
    return out


def render(batch, fit_errors: list[tuple[str, str]], sections, commit: str) -> str:
    """The report of ``batch`` (a BatchRun) and its ``sections`` (SectionReport) as markdown."""
    out = _header(batch, fit_errors, commit)
    out += ["## Wall time per section", "", "| section | study | cases | solved now | reused | copied | "
            "wall time [s] | stored solve time [s] | not results |",
            "| :-- | :-- | --: | --: | --: | --: | --: | --: | --: |"]
    for sec in sections:
        if sec.ran:
            out.append(f"| {sec.key} | {sec.study_name} | {sec.n_cases} | {sec.solved} | {sec.reused} | {sec.copied} | "
                       f"{sec.wall_s:.1f} | {sec.solver_time_s:.1f} | {len(sec.failed)} |")
        else:
            out.append(f"| {sec.key} | {sec.study_name} | - | - | - | - | - | - | not run |")
    out.append("")
    known = set(SECTION_STUDIES.values())
    others = [r for r in batch.studies if r.name not in known]
    calib = _calibration(batch)
    out += ["## Calibrated parameters", ""]
    if calib:
        out += ["Estimated parameters calibrated against one published number (the car files' `C:` sources); the "
                "numbers they were calibrated on test the calibration, not the model.", "",
                "| car | parameter | value | source |", "| :-- | :-- | --: | :-- |", *calib, ""]
    else:
        out += ["None of the cars used has a calibrated parameter.", ""]
    for sec in sections:
        out += _section(sec)
    if others:
        out += ["## Other studies in the batch", ""]
        for r in others:
            out += [f"`{r.name}` ({len(r.summaries)} cases, {r.wall_s:.1f} s): "
                    + ", ".join(f"{s.case_id} {s.status}" + (f" {s.lap_time_s:.3f} s" if s.ok else "")
                                for s in r.summaries), ""]
    return "\n".join(out).rstrip() + "\n"
