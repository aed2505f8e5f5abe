"""Figures of a results file (``fe-strategy plot``): the cases' laps and the energy fit, read and written here.

``plot_results(path, case_ids, out_dir)`` loads the chosen cases (results only; the others are skipped
with why) and writes every lap figure of ``fe_strategy.plots.lap`` as ``<stem>_<figure>.png``;
``plot_fit(path, out_dir)`` writes ``<stem>_energy_fit.png`` (``fe_strategy.plots.fit``) when the file
holds ``/fits/energy``.  The plots modules draw objects; reading the file is done here.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from fe_strategy.errors import UserError
from fe_strategy.plots.fit import fit_figure
from fe_strategy.plots.lap import BUILDERS, COLOURS, DPI, FIGURES, PlotCase


@dataclass
class PlotReport:
    written: list[Path]
    skipped: list[tuple[str, str]]      # (case id, why)


def case_track(spec: dict, lap_length_m: float):
    """The case's track for edges and corner numbers, or None when it cannot be loaded or no longer has the
    solved lap's length (the circuit file changed since the solve: draw the stored lines only)."""
    track = spec.get("track")
    ref = track.get("ref") if isinstance(track, dict) else None
    if not ref:
        return None
    from fe_strategy.data.track import load_track

    try:
        track = load_track(ref)
    except UserError:
        return None
    if abs(float(track.length_m) - float(lap_length_m)) > 1e-3 * track.length_m:
        return None
    return track


def load_cases(results_path, case_ids: list[str] | None = None) -> tuple[list[PlotCase], list[tuple[str, str]]]:
    """The cases to draw (results only) and the ones skipped with why."""
    from fe_strategy.study import store as results

    summaries = results.read_summaries(results_path, case_ids if case_ids else None)
    cases, skipped = [], []
    for summ in summaries:
        if not summ.ok:
            skipped.append((summ.case_id, f"{summ.status}: {summ.message}"))
            continue
        if not summ.has_trajectory:
            skipped.append((summ.case_id, "no trajectory stored"))
            continue
        sol = results.load_solution(results_path, summ.case_id)
        colour = COLOURS[len(cases) % len(COLOURS)]
        cases.append(PlotCase(summ.case_id, sol, summ.spec, colour))
    return cases, skipped


def _make_folder(out_dir) -> Path:
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{out_dir}: cannot create the folder ({exc.strerror})") from None
    return out_dir


def _save(fig, path: Path) -> Path:
    try:
        fig.savefig(path, dpi=DPI)
    except OSError as exc:
        raise UserError(f"{path}: cannot write the figure ({exc.strerror})") from None
    return path


def plot_results(results_path, case_ids: list[str] | None, out_dir, figures: tuple[str, ...] = FIGURES) -> PlotReport:
    """Write every figure for the chosen cases (all results when ``case_ids`` is empty) as PNGs."""
    cases, skipped = load_cases(results_path, case_ids)
    if not cases:
        why = "; ".join(f"{cid} ({reason})" for cid, reason in skipped) or "no cases"
        raise UserError(f"{results_path}: nothing to plot: no case is a result ({why})")
    out_dir = _make_folder(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise UserError(f"{out_dir}: not a folder; give -o DIR")
    track = case_track(cases[0].spec, cases[0].ch["s"][-1])
    stem = Path(results_path).stem
    written = [_save(BUILDERS[name](cases, track), out_dir / f"{stem}_{name}.png") for name in figures]
    return PlotReport(written, skipped)


def plot_fit(results_path, out_dir) -> Path | None:
    """Write the fit figure of a results file into ``out_dir``; None when the file has no fit."""
    from fe_strategy.strategy.curve_store import read_stored_fit

    fitted = read_stored_fit(results_path)
    if fitted is None:
        return None
    out_dir = _make_folder(out_dir)
    return _save(fit_figure(fitted), out_dir / f"{Path(results_path).stem}_energy_fit.png")
