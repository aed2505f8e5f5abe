"""`fe-strategy batch`: the paper's studies in one run, resumable, and the side-by-side report.

The fast tests run the committed studies/paper/*.toml (copied to a temp folder) on FakeLapProblem at a
coarse mesh; the slow one runs one case of every section with the real solver.
"""

from __future__ import annotations

import re
import shutil
import time
from pathlib import Path

import h5py
import pytest
from conftest import FakeLapProblem

from fe_strategy.errors import UserError
from fe_strategy.report.comparison import FLAG_PCT
from fe_strategy.report.reproduce import run_paper_batch
from fe_strategy.study import store as results
from fe_strategy.study.batch import energy_grid_ids, find_studies, load_batch, run_batch

PAPER_DIR = Path(__file__).resolve().parent.parent / "studies" / "paper"
K = 20
SECTIONS = ("4.1", "4.2", "4.3.1", "4.3.2", "4.3.3", "4.4")

# Every number the paper prints in sec. 4 that the report must quote (typed from the paper's text).
PAPER_NUMBERS = [
    # Table 5 and the text of 4.1
    "2.03", "1.558", "80.48", "2.26", "2.071", "78.57", "1.91", "2.37", "0.23", "11.3", "0.5",
    # eq. 54a
    "2.717", "-20.53", "64.13", "-97.43", "139.6",
    # 4.3.1
    "4.8", "9", "3.5",
    # 4.3.2
    "0.82", "81.59", "81.89", "83.01", "0.67", "0.48", "1.6",
    # Table 6
    "44.5", "44.4185", "16.97", "19.99", "9.46", "83.8975", "84.8694", "81.6203",
    # Table 7
    "2.332", "2.733", "17.2", "0.733", "1.133", "54.67", "78.93", "-3.26", "0.51", "1.11", "117.6", "324", "528",
    "63", "87.3", "94.6", "8.36",
    # Gen3 curve, race plans
    "3.063", "-22.32", "67.24", "-100.1", "138.3", "34", "79.62", "78.82", "2.8",
]


class ScaledFake(FakeLapProblem):
    """FakeLapProblem with 1.5 times the RESS energy, so that on Marrakesh its unconstrained Gen2 lap uses more
    than the paper's energy caps, the caps bind and the sweeps can be fitted (docs/decisions.md)."""

    SCALE = 1.5

    def _make(self, conditions, ch, w, status, ipopt, message, warm_start, power_scale=None):
        ch = dict(ch)
        for key in ("energy_j", "power_ress", "power_drive_ress", "power_regen_ress", "current", "q_irr"):
            ch[key] = ch[key] * self.SCALE
        return super()._make(conditions, ch, w, status, ipopt, message, warm_start, power_scale)


@pytest.fixture
def paper_copy(tmp_path):
    folder = tmp_path / "paper"
    folder.mkdir()
    for path in PAPER_DIR.glob("*.toml"):
        shutil.copy(path, folder / path.name)
    return folder


@pytest.fixture
def scaled(fake_problem, monkeypatch):
    import fe_strategy.study.runner as runner

    monkeypatch.setattr(runner, "PROBLEM_FACTORY", ScaledFake)
    for knob in ("interrupt_at", "fail_when", "raise_when"):
        monkeypatch.setattr(ScaledFake, knob, None)
    monkeypatch.setattr(ScaledFake, "builds", 0)
    return ScaledFake


def _row(report: str, label: str) -> str:
    lines = [ln for ln in report.splitlines() if ln.startswith(f"| {label} |")]
    assert len(lines) == 1, (label, lines)
    return lines[0]


def _finding(report: str, figure: str, contains: str = "") -> tuple[str, str]:
    """(what ours shows, verdict) of the one finding row of ``figure`` (whose text has ``contains``)."""
    lines = [ln for ln in report.splitlines() if ln.startswith(f"| {figure} |") and contains in ln]
    assert len(lines) == 1, (figure, lines)
    cells = [c.strip() for c in lines[0].strip().strip("|").split(" | ")]
    return cells[-2], cells[-1].strip("*")


# ---------------------------------------------------------------------------------------------------


def test_the_committed_studies_resolve_in_section_order():
    files = find_studies(PAPER_DIR)
    assert [f.stem for f in files] == ["sec4.1_references", "sec4.2_energy_sweep", "sec4.3.1_soc_cases",
                                       "sec4.3.2_thermal_caps", "sec4.3.3_resistance", "sec4.4_gen2_gen3"]
    loaded = dict((s.name, s) for _, s in load_batch(PAPER_DIR))
    assert len(energy_grid_ids(loaded["sec4.2_energy_sweep"])) == 13
    gen3 = loaded["sec4.4_gen2_gen3"]
    assert {c.case_id: c.car.name for c in gen3.cases}["table7_gen2"] == "gen2-fit"
    assert all(gen3.case(c).car.name == "gen3-paper" for c in energy_grid_ids(gen3))
    assert gen3.case("table7_gen3").conditions.power_limit_kw == 300.0
    tab6 = loaded["sec4.3.3_resistance"]
    # R(SOC), + 20 %, - 50 %: factors on the fitted car's own resistance, not absolute scales.
    assert sorted(c.conditions.resistance_factor for c in tab6.cases) == [0.5, 1.0, 1.2]
    assert {c.conditions.resistance_scale for c in tab6.cases} == {tab6.cases[0].car.battery.resistance_scale}
    # Where the paper gives no condition, the study says it assumed one.
    # Table 6's ambient is the battery's start (inferred from its heat balance), Table 7's the usual 25 degC.
    for name, ambient in (("sec4.3.3_resistance", "43 degC assumed"), ("sec4.4_gen2_gen3", "25 degC assumed")):
        assert "assumed" in loaded[name].spec.description
        assert ambient in (PAPER_DIR / f"{name}.toml").read_text()
    assert {c.conditions.t_ambient_c for c in tab6.cases} == {43.0}


def test_batch_report_has_every_section_and_the_papers_numbers(paper_copy, tmp_path, scaled, monkeypatch):
    from fe_strategy.report import paper_values

    every = paper_values.paper_values()
    used = set()

    class Recording(dict):
        def __getitem__(self, key):
            used.add(key)
            return super().__getitem__(key)

    monkeypatch.setattr(paper_values, "paper_values", lambda: Recording(every))
    out = tmp_path / "out"
    batch = run_paper_batch(paper_copy, out, mesh_intervals=K, problem_factory=ScaledFake)
    assert used == set(every), ("paper_values.toml entries the report never reads", sorted(set(every) - used))
    assert batch.exit_code == 0, (batch.failed, batch.fit_errors)
    assert batch.report_path == out / f"report_k{K}.md"
    report = batch.report_path.read_text()
    for key in SECTIONS:
        assert re.search(rf"^## {re.escape(key)} ", report, re.M), key
        assert re.search(rf"^\| {re.escape(key)} \| sec", report, re.M), key   # wall time per section
    cells = set(re.findall(r"\| ([^|]+?) (?=\|)", report))
    missing = [n for n in PAPER_NUMBERS if n not in cells]
    assert not missing, missing
    assert "**FAILED**" not in report and "not drawn" not in report  # (n/a: the fake laps never take 88 s)
    assert "Calibrated parameters" in report and "cooling.cooling_scale" in report
    assert "assumed" in report
    # Ours beside the paper's: our stored lap, and the difference in per cent of the paper's, in bold above
    # the report's flag threshold.
    row = _row(report, "Ref 1 (200 kW): lap time [s]")
    paper, ours, diff = [c.strip() for c in row.split("|")[2:5]]
    refs = out / f"sec4.1_references_k{K}.h5"
    laps = {x.case_id: x.lap_time_s for x in results.read_summaries(refs)}
    pct = (laps["ref1"] - 80.48) / 80.48 * 100
    assert paper == "80.48" and ours == f"{laps['ref1']:.2f}"
    assert diff == (f"**{pct:+.1f} %**" if abs(pct) > FLAG_PCT else f"{pct:+.1f} %")
    assert _row(report, "race plan, printed Gen3 curve: lap time without a stop [s]").split("|")[3].strip() == "79.62"
    # Findings are measured: a verdict per figure of the paper ...
    for fig in ("fig. 5c", "fig. 8b", "fig. 12", "fig. 13", "fig. 17", "fig. 22", "fig. 23"):
        assert re.search(rf"^\| {re.escape(fig)} \|.*\| (yes|\*\*no\*\*|partly) \|$", report, re.M), fig
    # ... which follows the finding's criterion applied to the stored results (recomputed here).
    ours, verdict = _finding(report, "fig. 5c")
    gain, share = (float(x) for x in re.search(r"Ref 2 gains (-?[\d.]+) s, (-?[\d.]+) % of it", ours).groups())
    assert gain == pytest.approx(laps["ref1"] - laps["ref2"], abs=0.006)
    # The share is printed to 0 decimals: at a printed 50 % the criterion's side is not in the text.
    assert verdict == ("yes" if share > 50 else "no") or round(share) == 50
    socs = out / f"sec4.3.1_soc_cases_k{K}.h5"
    peaks = []
    ours, verdict = _finding(report, "fig. 13")
    for cid, pct_soc in (("soc1_tb25", 100), ("soc0.5_tb25", 50), ("soc0.1_tb25", 10)):
        current = results.load_solution(socs, cid).channels["current"]
        peaks.append((current.max(), current.min()))
        assert f"SOC {pct_soc} %: {current.max():.0f} / {current.min():.0f} A" in ours
    larger = all(hi1 < hi2 and lo1 > lo2 for (hi1, lo1), (hi2, lo2) in zip(peaks, peaks[1:], strict=False))
    assert verdict == ("yes" if larger else "no")
    gens = out / f"sec4.4_gen2_gen3_k{K}.h5"
    g2, g3 = (results.load_solution(gens, cid) for cid in ("table7_gen2", "table7_gen3"))
    more = (g3.regen_kwh / g2.regen_kwh - 1) * 100
    ours, verdict = _finding(report, "fig. 22", "regen ")
    assert f"{more:+.0f} %" in ours
    assert verdict == ("yes" if more >= 25 and g3.regen_front_kwh > 0.1 * g3.regen_kwh
                       and g2.regen_front_kwh < 1e-3 else "no")
    ours, verdict = _finding(report, "fig. 23")
    assert f"delta-T {g2.delta_t_k:.3f} -> {g3.delta_t_k:.3f} K" in ours
    hotter_from_propelling = g3.delta_t_k > g2.delta_t_k and \
        g3.heat_propel_kj - g2.heat_propel_kj > g3.heat_regen_kj - g2.heat_regen_kj
    assert verdict == ("yes" if hotter_from_propelling else "no")
    # The fits are stored in the sweeps' files, the figures written.
    for name in ("sec4.2_energy_sweep", "sec4.4_gen2_gen3"):
        with h5py.File(out / f"{name}_k{K}.h5") as f:
            assert "fits/energy" in f
    pngs = sorted(p.name for p in (out / f"figures_k{K}").glob("*.png"))
    assert len(pngs) == len(batch.figures) >= 20
    assert "fig10_energy_fit.png" in pngs and "fig20_energy_curves.png" in pngs
    # Every case solved once: the three that an earlier section has too are copied from it.
    copied = {(r.name, cid): results.read_summary(r.out, cid).copied_from
              for r in batch.studies for cid in r.run.copied}
    assert copied == {("sec4.2_energy_sweep", "enone"): "sec4.1_references/ref1",
                      ("sec4.3.1_soc_cases", "soc1_tb25"): "sec4.2_energy_sweep/e1.6",
                      ("sec4.4_gen2_gen3", "table7_gen2"): "sec4.3.1_soc_cases/soc1_tb35"}
    for study in batch.studies:
        assert study.wall_s > 0 and len(study.solved) + len(study.run.copied) == len(study.study.cases)
    assert "| 4.2 | sec4.2_energy_sweep | 13 | 12 | 0 | 1 |" in batch.report_path.read_text()
    # A copy's solve time is counted once, in the section that solved it.
    sweep = next(r for r in batch.studies if r.name == "sec4.2_energy_sweep")
    assert sweep.solver_time_s == pytest.approx(sum(s.solve_time_s for s in sweep.summaries if s.case_id != "enone"))


def test_a_failed_case_is_flagged_in_the_report_and_exits_1(paper_copy, tmp_path, scaled, cli):
    scaled.fail_when = staticmethod(lambda c: ("infeasible", "synthetic: the limits cannot all be met",
                                               "Infeasible_Problem_Detected") if c.resistance_factor == 1.2 else None)
    out = tmp_path / "out"
    code, stdout, err = cli("batch", paper_copy, "--out-dir", out, "--mesh-intervals", K, "--no-figures")
    assert code == 1, err
    assert "r1.2 infeasible" in err and "Traceback" not in err
    report = (out / f"report_k{K}.md").read_text()
    row = _row(report, "R(SOC) + 20 %: lap time [s]")
    assert "**FAILED**" in row and "infeasible" in row
    assert re.search(r"\| 84\.8694 \| \*\*FAILED\*\*", row)          # the paper's value, no number of ours
    assert "- `r1.2`: **infeasible**" in report
    assert "R(SOC) - 50 %: lap time [s]" in report and "**FAILED**" not in _row(report, "R(SOC) - 50 %: lap time [s]")
    # A finding that needs the failed case says so instead of a verdict.
    assert re.search(r"^\| Table 6 \|.*\| \*\*FAILED\*\* \|$", report, re.M)


def test_resume_reuses_solved_cases(paper_copy, tmp_path, scaled):
    out = tmp_path / "out"
    n_cases = sum(len(s.cases) for _, s in load_batch(paper_copy))
    scaled.interrupt_at = 20
    with pytest.raises(KeyboardInterrupt):
        run_paper_batch(paper_copy, out, mesh_intervals=K, problem_factory=ScaledFake)
    assert len(scaled.calls) == 20
    # Stored so far: the cases finished before the 20th call (some calls are boundary re-solves), and the
    # copies of those a later study has too.
    summaries = [s for f in out.glob("*.h5") for s in results.read_summaries(f)]
    stored = sum(1 for s in summaries if s.ok)
    assert 0 < stored - sum(1 for s in summaries if s.copied_from) < 20
    scaled.interrupt_at = None
    first = run_paper_batch(paper_copy, out, mesh_intervals=K, problem_factory=ScaledFake, report=False)
    assert first.exit_code == 0, (first.failed, first.fit_errors)
    solved = sum(len(s.solved) for s in first.studies)
    reused = sum(len(s.reused) for s in first.studies)
    copied_now = sum(len(s.run.copied) for s in first.studies)
    # The interrupted solve was not stored; the resumed run solves the rest or copies it from an earlier study.
    assert solved + copied_now == n_cases - stored and reused == stored
    calls = len(scaled.calls)
    again = run_paper_batch(paper_copy, out, mesh_intervals=K, problem_factory=ScaledFake, figures=False)
    assert len(scaled.calls) == calls                   # nothing solved again
    assert all(not s.solved and len(s.reused) == len(s.study.cases) for s in again.studies)
    assert again.exit_code == 0 and "| 4.2 | sec4.2_energy_sweep | 13 | 0 | 13 |" in again.report_path.read_text()


def test_cli_exit_codes_and_bad_input(paper_copy, tmp_path, scaled, cli):
    out = tmp_path / "out"
    code, stdout, err = cli("batch", paper_copy, "--out-dir", out, "--mesh-intervals", K, "--no-figures")
    assert code == 0, err
    assert f"wrote {out / f'report_k{K}.md'}" in stdout.replace("\n", "")
    for argv, needle in (((tmp_path / "nowhere",), "not found"), ((paper_copy, "--workers", "0"), "--workers"),
                         ((paper_copy, "--mesh-intervals", "3"), "--mesh-intervals")):
        code, _, err = cli("batch", *argv, "--out-dir", out)
        assert code == 2 and needle in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    empty = tmp_path / "empty"
    empty.mkdir()
    code, _, err = cli("batch", empty)
    assert code == 2 and "no study .toml files" in err


def test_a_bad_study_stops_the_batch_before_anything_is_solved(paper_copy, tmp_path, scaled, cli):
    bad = paper_copy / "sec4.3.3_resistance.toml"
    bad.write_text(bad.read_text().replace("soc0 = 0.5", "soc0 = 1.5"))
    code, _, err = cli("batch", paper_copy, "--out-dir", tmp_path / "out", "--mesh-intervals", K)
    assert code == 2 and "sec4.3.3_resistance.toml" in err and "soc0" in err and len(err.strip().splitlines()) == 1
    assert scaled.calls == [] and not (tmp_path / "out" / f"sec4.1_references_k{K}.h5").exists()
    twin = paper_copy / "zz_twin.toml"
    shutil.copy(paper_copy / "sec4.1_references.toml", twin)
    bad.write_text(bad.read_text().replace("soc0 = 1.5", "soc0 = 0.5"))
    with pytest.raises(UserError, match="also the name of"):
        run_paper_batch(paper_copy, tmp_path / "out", mesh_intervals=K, problem_factory=ScaledFake)


def test_a_study_outside_the_paper_is_listed_and_missing_sections_say_not_run(tmp_path, scaled):
    folder = tmp_path / "some"
    folder.mkdir()
    shutil.copy(PAPER_DIR / "sec4.3.3_resistance.toml", folder)
    (folder / "extra.toml").write_text('track = "test_circuit"\ncar = "gen2"\n[[cases]]\nid = "a"\n')
    batch = run_paper_batch(folder, tmp_path / "out", mesh_intervals=K, problem_factory=ScaledFake, figures=False)
    report = batch.report_path.read_text()
    assert "Not run: study `sec4.1_references` is not in this batch." in report
    assert "## Other studies in the batch" in report and "`extra`" in report
    assert re.search(r"^\| 4\.3\.3 \| sec4\.3\.3_resistance \| 3 \| 3 \| 0 \|", report, re.M)


def test_the_study_layer_batch_only_solves(tmp_path, scaled):
    """study.batch.run_batch solves and nothing else: no fit, no report (the report layer adds them through its
    hooks, which run in order: after each study's solves, then once after the last study)."""
    folder = tmp_path / "sweep"
    folder.mkdir()
    shutil.copy(PAPER_DIR / "sec4.2_energy_sweep.toml", folder)
    shutil.copy(PAPER_DIR / "sec4.3.3_resistance.toml", folder)
    out = tmp_path / "out"
    events = []
    batch = run_batch(folder, out, mesh_intervals=K, problem_factory=ScaledFake,
                      after_study=lambda r: events.append(("study", r.name, r.wall_s)),
                      after_batch=lambda b: events.append(("batch", len(b.studies), b.wall_s > 0)))
    assert batch.exit_code == 0 and len(batch.studies) == 2
    assert events == [("study", "sec4.2_energy_sweep", 0.0), ("study", "sec4.3.3_resistance", 0.0),
                      ("batch", 2, True)]
    with h5py.File(out / f"sec4.2_energy_sweep_k{K}.h5") as f:
        assert "fits" not in f
    assert not list(out.glob("*.md")) and not list(out.glob("figures*"))


class ChainFake(ScaledFake):
    """ScaledFake whose laps record their chain (a cold start and each warm step land a little slower), so
    results that match come from the same chains and warm starts."""

    local_optima = True


def test_studies_side_by_side_store_what_one_after_another_stores(paper_copy, tmp_path, scaled, monkeypatch):
    """With --workers 2 the batch runs its studies side by side on one pool (a thread each): every case is
    solved from the same start as in the batch run one study after another, so the stored results are
    the same; the report's hooks still run in study order, each after its own study's solves.  A case that
    an earlier study has too (the same spec hash: sec. 4.2's unlimited lap is Table 5's Ref 1) is solved once
    and copied, so both studies store the same lap."""
    monkeypatch.setattr(ChainFake, "calls", [])
    folder = tmp_path / "three"
    folder.mkdir()
    for name in ("sec4.1_references.toml", "sec4.2_energy_sweep.toml", "sec4.3.3_resistance.toml"):
        shutil.copy(paper_copy / name, folder)
    stored = {}
    for workers in (1, 2):
        hooks = []
        out = tmp_path / f"out{workers}"
        batch = run_batch(folder, out, mesh_intervals=K, workers=workers, problem_factory=ChainFake,
                          after_study=lambda r, hooks=hooks: hooks.append((r.name, len(r.solved))))
        assert batch.exit_code == 0
        assert hooks == [("sec4.1_references", 2), ("sec4.2_energy_sweep", 12), ("sec4.3.3_resistance", 3)]
        assert [r.run.copied for r in batch.studies] == [[], ["enone"], []]
        stored[workers] = {(f.name, s.case_id): (s.status, s.lap_time_s, s.energy_kwh, s.warm_start_from,
                                                 s.copied_from)
                           for f in sorted(out.glob("*.h5")) for s in results.read_summaries(f)}
    assert len(stored[1]) == 18 and stored[2] == stored[1]
    ref1 = stored[1][(f"sec4.1_references_k{K}.h5", "ref1")]
    assert stored[1][(f"sec4.2_energy_sweep_k{K}.h5", "enone")] == (*ref1[:4], "sec4.1_references/ref1")
    # The copy stands where the study's own chain would have solved it (here cold, as ref1 was): the study
    # run alone stores the same laps from the same starts.
    from fe_strategy.study.runner import run_study

    alone = run_study(folder / "sec4.2_energy_sweep.toml", tmp_path / "alone.h5", mesh_intervals=K,
                      problem_factory=ChainFake)
    assert {s.case_id: (s.status, s.lap_time_s, s.energy_kwh, s.warm_start_from) for s in alone.summaries} == \
        {cid: v[:4] for (f, cid), v in stored[1].items() if f.startswith("sec4.2")}
    # The fake records its chain in its laps: a cold start is slower than the warm chain's neighbours.
    assert len({lap for _, lap, *_ in stored[1].values()}) > 10


# A fake whose worker processes solve their first case at once and then "run in IPOPT" for minutes: a
# module of its own, so that the batch's spawned workers can import it.
SLOW_WORKER_FAKE = """
import os, time
import conftest

class SlowWorkerFake(conftest.FakeLapProblem):
    def solve(self, conditions, warm_start=None, cold_fallback=True, any_power_limit=False):
        if type(self).calls:
            time.sleep(300)
        return super().solve(conditions, warm_start, cold_fallback, any_power_limit)
"""
SLOW_BATCH = """
import sys
sys.path[:0] = [{tests!r}, {fakes!r}]
import slow_worker_fake
import fe_strategy.study.runner as runner
runner.PROBLEM_FACTORY = slow_worker_fake.SlowWorkerFake
from fe_strategy.cli import main
main()
"""


def test_sigterm_stops_studies_side_by_side(paper_copy, tmp_path):
    """SIGTERM (or Ctrl-C) while the studies run side by side: every study's thread and every worker stop,
    the cases finished so far are stored, and the batch says so and exits 130, without a traceback."""
    from conftest import terminate_after_first_case

    fakes = tmp_path / "fakes"
    fakes.mkdir()
    (fakes / "slow_worker_fake.py").write_text(SLOW_WORKER_FAKE)
    folder = tmp_path / "two"
    folder.mkdir()
    for name in ("sec4.2_energy_sweep.toml", "sec4.3.3_resistance.toml"):
        shutil.copy(paper_copy / name, folder)
    out = tmp_path / "out"
    code, _, err, sent = terminate_after_first_case(
        SLOW_BATCH.format(tests=str(Path(__file__).resolve().parent), fakes=str(fakes)),
        ["batch", folder, "--out-dir", out, "--workers", "2", "--mesh-intervals", K, "--no-figures"], tmp_path,
        timeout_s=120.0)
    assert sent, err
    assert code == 130, (code, err)
    assert err.strip().splitlines()[-1].startswith(f"interrupted: the cases finished so far are stored in {out}")
    assert "Traceback" not in err
    stored = [s for f in out.glob("*.h5") for s in results.read_summaries(f)]
    assert 1 <= len(stored) <= 2 and all(s.ok for s in stored)


@pytest.mark.slow
def test_real_solver_one_case_per_section(paper_copy, tmp_path):
    """The real OCP on one case of every section's study (the studies' own marrakesh-fit, 40 intervals): each
    solves, the batch writes a report with every section: the studies and the batch keep working with the real
    solver (docs/testing.md: why not test_circuit)."""
    only = {"sec4.1_references": ["ref1"], "sec4.2_energy_sweep": ["e1"], "sec4.3.1_soc_cases": ["soc0.1_tb35"],
            "sec4.3.2_thermal_caps": ["dt0.48"], "sec4.3.3_resistance": ["r1.2"],
            "sec4.4_gen2_gen3": ["table7_gen3"]}
    t0 = time.perf_counter()
    batch = run_paper_batch(paper_copy, tmp_path / "out", mesh_intervals=40, only=only)
    elapsed = time.perf_counter() - t0
    assert not batch.failed, [(n, s.case_id, s.status, s.message) for n, s in batch.failed]
    report = batch.report_path.read_text()
    for key in SECTIONS:
        assert re.search(rf"^## {re.escape(key)} ", report, re.M), key
    # Gen3 regenerates through both MGUs: the two shares add up to the lap's regen (parts of the same power,
    # to rounding), the front's a real part of it; the stored figures are the lap's own.
    gens = tmp_path / "out" / "sec4.4_gen2_gen3_k40.h5"
    g3, stored = results.load_solution(gens, "table7_gen3"), results.read_summary(gens, "table7_gen3")
    assert g3.regen_front_kwh + g3.regen_rear_kwh == pytest.approx(g3.regen_kwh, rel=1e-12)
    assert 0.1 * g3.regen_kwh < g3.regen_front_kwh < g3.regen_kwh and g3.friction_brake_kwh > 0.0
    for key in ("regen_front_kwh", "regen_rear_kwh", "friction_brake_kwh"):
        assert getattr(stored, key) == pytest.approx(getattr(g3, key), rel=1e-12), key
    print(f"real batch, one case per section: {elapsed:.1f} s; table7_gen3 regen front {g3.regen_front_kwh:.3f}, "
          f"rear {g3.regen_rear_kwh:.3f}, friction brakes {g3.friction_brake_kwh:.3f} kWh")
