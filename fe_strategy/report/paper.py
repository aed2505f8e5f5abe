"""The side-by-side report of a paper batch (``fe-strategy batch studies/paper/``): paper against ours.

``write_report(batch, fits)`` writes ``OUT_DIR/report.md`` (``report_k<K>.md`` for a ``--mesh-intervals K``
run) and the figures (``figures/``, ``figures_k<K>/``) from the batch's results files and energy fits:

* for every number the paper prints in sec. 4 (Tables 5, 6, 7, the eq. 54a coefficients and the Gen3
  curve, the thermal-cap lap times, the race plans, the temperature rises of sec. 4.3.1) a row with the
  paper's value, ours and the difference (per cent; percentage points for quantities that are per
  cents); a case that is not a result shows as failed, never as a number;
* for every figure of sec. 4 the paper's finding in one line, what ours shows (numbers measured on the
  solutions, with the criterion used) and whether it shows the finding;
* the wall time, cases solved and reused per section, the conditions assumed (from each study's
  description), the calibrated car parameters, and the commit it was run at.

The paper's numbers are in ``paper_values.toml``; the sections (``fe_strategy.report.sections``) are keyed
by the study names of ``studies/paper/`` (``comparison.SECTION_STUDIES``); the findings are measured,
never written in.  A section whose study is not in the batch is listed as not run.
"""

from __future__ import annotations

import subprocess
from dataclasses import dataclass, field
from pathlib import Path

from fe_strategy.errors import UserError
from fe_strategy.report.comparison import SECTION_STUDIES, SECTION_TITLES, Context, Finding, Row
from fe_strategy.report.comparison import race_plans as _plans  # noqa: F401  (its name in tests/test_raceplan.py)
from fe_strategy.report.markdown import render
from fe_strategy.report.paper_figures import draw_section_figures
from fe_strategy.report.sections import BUILDERS_BY_SECTION


@dataclass
class SectionReport:
    key: str
    title: str
    study_name: str
    ran: bool = False
    description: str = ""
    results_file: str = ""
    wall_s: float = 0.0
    solver_time_s: float = 0.0
    n_cases: int = 0
    solved: int = 0
    reused: int = 0
    copied: int = 0                 # the same case as an earlier section's, solved there (batch copies)
    failed: list[tuple[str, str, str]] = field(default_factory=list)   # (case id, status, message)
    fit_error: str | None = None
    rows: list[Row] = field(default_factory=list)
    findings: list[Finding] = field(default_factory=list)
    figures: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


@dataclass
class WrittenReport:
    path: Path
    figures: list[Path]
    notes: list[str]
    sections: list[SectionReport]


def working_tree_commit() -> str:
    """The git commit of the current folder's checkout, marked when it has uncommitted changes."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return "unknown (git not available)"
    if head.returncode != 0:
        return "unknown (not a git checkout)"
    return head.stdout.strip() + (" (with uncommitted changes)" if dirty.stdout.strip() else "")


def fit_errors_of(fits: dict) -> list[tuple[str, str]]:
    """(study name, why) of every energy fit that failed, in the order of ``fits``."""
    return [(name, f.error) for name, f in fits.items() if f.error]


def build_sections(batch, fits: dict | None = None,
                   fig_dir: Path | None = None) -> tuple[list[SectionReport], list[Path], list[str]]:
    """Every section of the report (rows, findings and, with ``fig_dir``, figures), the figures drawn and the
    notes on figures not drawn."""
    fits = fits or {}
    ctx = Context(batch, fits)
    sections, figures, notes = [], [], []
    for key, name in SECTION_STUDIES.items():
        sec = SectionReport(key, SECTION_TITLES[key], name)
        data = ctx.by_name.get(name)
        if data is not None:
            r = data.result
            sec.ran = True
            sec.description = r.study.spec.description
            sec.results_file = str(r.out)
            sec.wall_s, sec.solver_time_s = r.wall_s, r.solver_time_s
            sec.n_cases, sec.solved, sec.reused = len(r.summaries), len(r.solved), len(r.reused)
            sec.copied = len(r.run.copied) if r.run is not None else 0
            sec.failed = [(s.case_id, s.status, s.message) for s in r.failed]
            sec.fit_error = fits[name].error if name in fits else None
        sec.rows, sec.findings = BUILDERS_BY_SECTION[key](ctx)
        if fig_dir is not None and sec.ran:
            drawn, not_drawn = draw_section_figures(sec, ctx, fig_dir)
            figures += drawn
            notes += not_drawn
        sections.append(sec)
    return sections, figures, notes


def report_paths(batch) -> tuple[Path, Path]:
    suffix = f"_k{batch.mesh_intervals}" if batch.mesh_intervals is not None else ""
    return Path(batch.out_dir) / f"report{suffix}.md", Path(batch.out_dir) / f"figures{suffix}"


def write_report(batch, fits: dict | None = None, figures: bool = True) -> WrittenReport:
    """Write the report (and the figures) of a batch (a BatchRun) with its energy fits (study name ->
    ``EnergyFit``); returns what was written."""
    fits = fits or {}
    path, fig_dir = report_paths(batch)
    if figures:
        try:
            fig_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UserError(f"{fig_dir}: cannot create the folder ({exc.strerror})") from None
    sections, figs, notes = build_sections(batch, fits, fig_dir if figures else None)
    text = render(batch, fit_errors_of(fits), sections, working_tree_commit())
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tmp.write_text(text)
        tmp.replace(path)
    except OSError as exc:
        raise UserError(f"{path}: cannot write the report ({exc.strerror})") from None
    return WrittenReport(path, figs, notes, sections)
