"""Calibration on speed traces (issue 24, items 3 and 4): a logged lap's speeds at chosen points as residuals.

The fast tests use the study runner's quasi-steady fake lap (conftest ``FakeLapProblem``: corner speeds from
the friction circle with downforce, power-limited acceleration, braking with drag) and check the plumbing:
a synthetic log of a lap with known parameters is recovered, every point is a residual ``<id>@<s_m>`` in the
fit, the record, the report (figure and RMS table) and the held-out table, and bad input is one line.

The slow test solves the real OCP (test_circuit, 30 intervals): a lap of gen2 with friction x0.92, C_l A
+30 % and C_d A +5 % (reached by continuation from the car's lap, ``continued_lap``), logged at 10 Hz with
0.3 m/s speed noise and 1 m GPS noise.  Its lap time alone cannot
identify the three (the priors set them); its speed trace every 20 m recovers each within two standard
errors, every correlation below 0.95 in magnitude (docs/logged-laps.md, "Calibration on speed traces").
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_one_line_exit_2

from fe_strategy.data.cars import load_car
from fe_strategy.data.logged_lap import read_logged_lap
from fe_strategy.data.track import load_track
from fe_strategy.model.parameters import base_values
from fe_strategy.ocp.conditions import LapConditions
from fe_strategy.ocp.mesh import Mesh
from fe_strategy.study.calibration import read_record, run_calibration
from fe_strategy.study.calibration.speed_trace import LOCATE_SAMPLES, corner_points, model_speed_ms
from fe_strategy.study.calibration.synthetic_log import continued_lap, sample_lap, write_motec_csv

ROOT = Path(__file__).resolve().parents[1]
CAR = load_car("gen2")
BASE = base_values(CAR)
# Issue 24's truth: friction 8 % lower, downforce 30 % higher, drag 5 % higher than the car's.
TRUTH = {"mu_scale": 0.92 * BASE["mu_scale"], "lift_area_m2": 1.30 * BASE["lift_area_m2"],
         "drag_area_m2": 1.05 * BASE["drag_area_m2"]}
# The three free with the priors of studies/calibration/paper_table5.toml (its bounds too).
FREE = (("mu_scale", 0.6, 1.2, 0.1), ("lift_area_m2", 0.3, 4.0, 0.6), ("drag_area_m2", 0.5, 1.6, 0.2))
SPEED_SD_MS = 0.3           # the logger's speed noise, per point
RECOVERY_SE = 2.0           # each fitted value within this many standard errors of the truth
# The fake lap's mesh: its profile is linear between nodes, and at 12 intervals (40 m between nodes) its kinks
# are sharp enough that 1 m of GPS noise doubles the residuals; at 60 they scatter by the speed noise.
FAKE_INTERVALS = 60


def free_tables(priors: bool = True) -> str:
    out = ""
    for name, low, high, prior_sd in FREE:
        out += f'[[free]]\nname = "{name}"\nlow = {low}\nhigh = {high}\nstart = {BASE[name]!r}\n'
        out += f"prior_sd = {prior_sd}\n" if priors else ""
    return out


def trace_table(obs_id: str, log: str, points, table: str = "observations", sd: float = SPEED_SD_MS,
                **fields) -> str:
    if isinstance(points, str):
        shown = f'"{points}"'
    else:
        shown = str(points).lower() if isinstance(points, bool) else repr(points)
    lines = [f"[[{table}]]", f'id = "{obs_id}"', 'quantity = "speed_trace"', f'log = "{log}"', f"points = {shown}",
             f"sd = {sd!r}"]
    lines += [f'{k} = "{v}"' if isinstance(v, str) else f"{k} = {v!r}" for k, v in fields.items()]
    return "\n".join(lines) + "\n"


def write_file(path: Path, body: str, intervals: int = FAKE_INTERVALS, track: str = "test_circuit") -> Path:
    path.write_text(f'name = "{path.stem}"\ntrack = "{track}"\ncar = "gen2"\n[mesh]\nintervals = {intervals}\n'
                    + body)
    return path


# ---------------------------------------------------------------------------------------------------------
# The synthetic log and the points


def fake_lap(fake_problem, intervals: int = FAKE_INTERVALS, **values):
    return fake_problem(load_track("test_circuit"), CAR, Mesh(intervals=intervals)).solve(
        LapConditions(power_mode="race", **values))


def test_the_synthetic_log_reads_back_as_the_lap_it_was_sampled_from(fake_problem, tmp_path):
    """Sampled in time, written as MoTeC does, read onto the centreline by the reader: without noise the log's
    speed is the lap's; with noise its scatter is the noise asked for."""
    track = load_track("test_circuit")
    lap = fake_lap(fake_problem, **TRUTH)
    exact = sample_lap(lap, track, speed_noise_ms=0.0, gps_noise_m=0.0)
    assert np.allclose(np.diff(exact.time_s), 0.1) and exact.time_s[-1] < lap.lap_time_s
    text = write_motec_csv(tmp_path / "exact.csv", exact, venue="test_circuit").read_text().splitlines()
    assert text[0].startswith('"Format","MoTeC CSV File"')
    names = text.index('"Time","Ground Speed","GPS X","GPS Y"')
    assert text[names + 1] == '"s","km/h","m","m"' and text[names - 1] == text[names + 2] == ""
    log = read_logged_lap(tmp_path / "exact.csv", track)
    assert log.channels["s_m"].startswith("GPS")         # placed by the GPS points, not by a distance channel
    # The projection of a point on the racing line lands on its own s (written to 1 mm); the speed there is the
    # lap's (written to 1e-3 km/h).
    true_s = np.interp(log.time_s, exact.time_s, exact.true_s_m)
    assert np.max(np.abs(log.s_m - true_s)) < 0.01
    assert np.max(np.abs(log.speed_ms - model_speed_ms(lap, true_s))) < 1e-3
    noisy = sample_lap(lap, track, seed=5)
    n = len(noisy.speed_ms)
    x, y = track.to_xy(noisy.true_s_m, np.interp(noisy.true_s_m, lap["s"], lap["n"]))
    # Each noise's sample sd within three of its standard errors (sd / sqrt(2 n)) of what was asked.
    for noise, asked in ((noisy.speed_ms - noisy.true_speed_ms, 0.3), (noisy.x_m - x, 1.0), (noisy.y_m - y, 1.0)):
        assert abs(float(np.std(noise)) - asked) < 3 * asked / math.sqrt(2 * n)


def test_corner_points_are_each_corners_minimum_and_the_top_speeds_between(fake_problem):
    """On a lap's own speed profile (no noise) the corner points are the minima inside each corner of the
    circuit's list and the maxima strictly between consecutive minima."""
    track = load_track("test_circuit")
    lap = fake_lap(fake_problem, intervals=60)
    s = np.linspace(0.0, track.length_m, 3001)[:-1]
    v = model_speed_ms(lap, s)
    points = corner_points(s, v, track.corners())
    minima = [p for p in points if p.kind == "corner minimum"]
    assert [p.label for p in minima] == [f"T{c.number}" for c in track.corners()]
    step = float(s[1] - s[0])
    for p, c in zip(minima, track.corners(), strict=True):
        inside = (s >= c.s_start_m) & (s <= c.s_end_m)
        assert c.s_start_m <= p.s_m <= c.s_end_m
        # Located on the profile smoothed over LOCATE_SAMPLES: within half that window of the raw minimum.
        assert abs(p.s_m - s[inside][np.argmin(v[inside])]) <= 0.5 * LOCATE_SAMPLES * step
    tops = [p for p in points if p.kind == "top speed"]
    assert tops, "no top-speed point on a circuit with a 600 m straight"
    order = sorted(minima, key=lambda p: p.s_m)
    for p in tops:
        a, b = p.label.split("-")
        s_a = next(m.s_m for m in order if m.label == a)
        s_b = next(m.s_m for m in order if m.label == b)
        between = (s > s_a) & (s < s_b) if s_a < s_b else (s > s_a) | (s < s_b)
        assert between[int(round(p.s_m / step)) % len(s)]
        assert abs(p.s_m - s[between][np.argmax(v[between])]) <= 0.5 * LOCATE_SAMPLES * step
    # The back straight (600 m from T3 to the hairpin T4) has its top speed inside it.
    back = next(p for p in tops if p.label == "T3-T4")
    t3, t4 = track.corners()[2], track.corners()[3]
    assert t3.s_end_m < back.s_m < t4.s_start_m


# ---------------------------------------------------------------------------------------------------------
# The fit on the fake lap


@pytest.fixture
def fake_logs(fake_problem, tmp_path):
    """The fake's race and qualifying laps at the truth, logged with noise (seeded), in tmp_path/logs."""
    track = load_track("test_circuit")
    out = {}
    for mode, seed in (("race", 1), ("qualifying", 2)):
        lap = fake_problem(track, CAR, Mesh(intervals=FAKE_INTERVALS)).solve(LapConditions(power_mode=mode, **TRUTH))
        out[mode] = (write_motec_csv(tmp_path / "logs" / f"{mode}.csv", sample_lap(lap, track, seed=seed)), lap)
    fake_problem.calls.clear()
    return out


def test_a_speed_trace_recovers_known_parameters_and_is_a_residual_per_point(fake_problem, fake_logs, tmp_path, cli):
    body = free_tables(priors=False) + trace_table("race_trace", "logs/race.csv", 20.0, power_mode="race")
    body += trace_table("quali_trace", "logs/qualifying.csv", "corners", table="held_out", power_mode="qualifying")
    body += ('[[held_out]]\nid = "quali_lap"\npower_mode = "qualifying"\nquantity = "lap_time_s"\n'
             f"value = {fake_logs['qualifying'][1].lap_time_s!r}\nsd = 0.05\n")
    out = tmp_path / "res" / "cal.h5"
    code, stdout, stderr = cli("calibrate", write_file(tmp_path / "cal.toml", body), "--out", out)
    assert code == 0, stderr
    record = read_record(out)
    result = record["result"]
    for p in result["parameters"]:
        truth = TRUTH[p["name"]]
        assert abs(p["value"] - truth) <= RECOVERY_SE * p["se"], (p["name"], p["value"], truth, p["se"])
        # ... and the trace resolves the change asked (the fake's own friction-downforce correlation, -0.95,
        # is no claim about the model's: the slow test below is).
        assert 0 < p["se"] < abs(truth - p["start"]), (p["name"], p["se"], truth, p["start"])
    # Every 20 m of the lap is one residual, id <trace id>@<s_m>, in the fit, the stats and the record.
    length = load_track("test_circuit").length_m
    fitted = result["fitted"]
    assert [r["id"] for r in fitted] == [f"race_trace@{s:.1f}" for s in np.arange(0.0, length, 20.0)]
    assert all(r["trace"] == "race_trace" and r["unit"] == "m/s" for r in fitted)
    assert record["observations"][: len(fitted)] == [r["id"] for r in fitted]
    at_fit = [i for i, k in enumerate(record["kind"]) if k == "point"
              and list(record["values"][i]) == [p["value"] for p in result["parameters"]]]
    assert at_fit and np.allclose(record["model"][at_fit[0]][: len(fitted)], [r["model"] for r in fitted])
    # The Jacobian of a speed is a finite difference of warm re-solves: one per free parameter and iteration.
    assert {"fd:mu_scale", "fd:lift_area_m2", "fd:drag_area_m2"} <= set(record["kind"])
    # Each fitted speed is the model's at that point: the fake's lap at the fitted values.
    values = {p["name"]: p["value"] for p in result["parameters"]}
    lap = fake_lap(fake_problem, **values)
    s = np.array([r["s_m"] for r in fitted])
    assert np.allclose([r["model"] for r in fitted], model_speed_ms(lap, s), rtol=0, atol=1e-9)
    # ... and the observed is the log's there.
    log = read_logged_lap(fake_logs["race"][0], load_track("test_circuit"))
    assert np.allclose([r["observed"] for r in fitted], log.speed_at(s), rtol=0, atol=1e-12)
    # The held-out trace (corner points, another log and power mode) is solved at the fit, never fitted.
    held = [r for r in result["held_out"] if r.get("trace") == "quali_trace"]
    kinds = {r["point_kind"] for r in held}
    assert held and kinds == {"corner minimum", "top speed"}
    assert {r["case_id"] for r in result["held_out"]} == {"quali_trace"}   # the lap time shares its lap
    rms = math.sqrt(np.mean([(r["model"] - r["observed"]) ** 2 for r in held]))
    assert rms < 3 * SPEED_SD_MS
    # The command line folds each trace into one row.
    assert stdout.count("race_trace@") == 0 and f"speed_trace ({len(fitted)} points)" in stdout, stdout
    # The report: the figure beside it, a table of the residuals' RMS per trace and by kind of point.
    report = (tmp_path / "res" / "cal.md").read_text()
    assert "## Speed traces" in report and "race_trace@" not in report.split("## Speed traces")[0]
    for trace_id in ("race_trace", "quali_trace"):
        figure = tmp_path / "res" / f"cal-{trace_id}-speed.png"
        assert figure.stat().st_size > 10_000 and f"]({figure.name})" in report
    section = report.split("### `quali_trace`")[1]
    assert "| corner minimum |" in section and "| top speed |" in section and "T4 corner minimum" in section
    summary = next(t for t in result["speed_traces"] if t["id"] == "race_trace")
    assert summary["n_points"] == len(fitted)
    assert summary["rms_ms"] == pytest.approx(math.sqrt(np.mean([(r["model"] - r["observed"]) ** 2
                                                                 for r in fitted])), rel=1e-12)
    assert f"RMS {summary['rms_ms']:.3g} m/s" in report


def test_the_lap_time_alone_does_not_identify_what_the_speed_trace_does(fake_problem, fake_logs, tmp_path):
    """The same three free parameters: one lap time leaves every one to its prior."""
    lap_s = fake_logs["race"][1].lap_time_s
    body = free_tables() + f'[[observations]]\nid = "lap"\npower_mode = "race"\nquantity = "lap_time_s"\n' \
        f"value = {lap_s!r}\nsd = 0.05\n"
    result = run_calibration(write_file(tmp_path / "lap.toml", body), tmp_path / "lap.h5")
    for p in result.parameters:
        assert not p.identifiable and not math.isfinite(p.se_data), (p.name, p.verdict)
        assert "the prior sets it" in p.verdict


def test_a_point_starts_from_the_lap_it_names_and_a_rejected_point_does_not_move_it(fake_problem):
    """The fit's start rule (evaluate.py): a tagged point's lap is kept under its tag; a task naming a tag starts
    from that lap (the best point so far, or a finite difference's own point), one without from the latest."""
    from fe_strategy.study.calibration.evaluate import CaseSolver, SolveTask

    solver = CaseSolver(load_track("test_circuit"), {"": CAR}, Mesh(intervals=FAKE_INTERVALS), fake_problem)

    def at(mu: float) -> LapConditions:
        return LapConditions(power_mode="race", mu_scale=mu)

    solver.solve(SolveTask("race", "", at(1.0), tag=0))                      # the start: cold
    solver.solve(SolveTask("race", "", at(0.8), tag=1, start_tag=0))         # a trial point (rejected)
    solver.solve(SolveTask("race", "", at(0.95), tag=2, start_tag=0))        # the next from the best, point 0
    solver.solve(SolveTask("race", "", at(0.96), keep=False, start_tag=2))   # a finite difference at point 2
    solver.solve(SolveTask("race", "", at(0.9)))                             # no tag: the latest kept lap
    starts = [None if w is None else w["mu_scale"] for _, w in fake_problem.calls]
    assert starts == [None, 1.0, 1.0, 0.95, 0.95]


# ---------------------------------------------------------------------------------------------------------
# Bad input: one line naming the file and the field, exit 2, nothing solved

GOOD_FREE = '[[free]]\nname = "mu_scale"\nlow = 0.6\nhigh = 1.2\n'


def _bad_log(tmp_path: Path) -> str:
    path = tmp_path / "logs" / "no_speed.csv"
    path.parent.mkdir(exist_ok=True)
    path.write_text("Time [s],Throttle [%]\n" + "".join(f"{0.1 * i:.1f},50\n" for i in range(30)))
    return "logs/no_speed.csv"


BAD = {
    "missing log file": (lambda tmp: trace_table("tr", "logs/nowhere.csv", 50.0), "log = 'logs/nowhere.csv'"),
    "a log the reader refuses": (lambda tmp: trace_table("tr", _bad_log(tmp), 50.0), "log = 'logs/no_speed.csv'"),
    "speed trace without log": (lambda tmp: '[[observations]]\nid = "tr"\nquantity = "speed_trace"\n'
                                'points = 50.0\nsd = 0.3\n', "observations[0] (id 'tr'): log: required"),
    "speed trace without points": (lambda tmp: '[[observations]]\nid = "tr"\nquantity = "speed_trace"\n'
                                   'log = "x.csv"\nsd = 0.3\n', "observations[0] (id 'tr'): points: required"),
    "points a word": (lambda tmp: trace_table("tr", "x.csv", "corner"), "observations[0] (id 'tr'): points = 'corner'"),
    "points zero": (lambda tmp: trace_table("tr", "x.csv", 0.0), "observations[0] (id 'tr'): points = 0.0"),
    "points negative": (lambda tmp: trace_table("tr", "x.csv", -20), "observations[0] (id 'tr'): points = -20"),
    "points a boolean": (lambda tmp: trace_table("tr", "x.csv", True), "observations[0] (id 'tr'): points = True"),
    "points beyond the lap": (lambda tmp: trace_table("tr", "x.csv", 5000.0),
                              "observations[0] (id 'tr'): points = 5000.0: a spacing longer than the lap"),
    "a value on a speed trace": (lambda tmp: trace_table("tr", "x.csv", 50.0, value=70.0),
                                 "observations[0] (id 'tr'): value: not for quantity speed_trace"),
    "a log on a lap time": (lambda tmp: '[[observations]]\nid = "lap"\nquantity = "lap_time_s"\nvalue = 70.0\n'
                            'sd = 0.05\nlog = "x.csv"\n', "observations[0] (id 'lap'): log: only for quantity "
                            "speed_trace"),
    "a lap time without value": (lambda tmp: '[[observations]]\nid = "lap"\nquantity = "lap_time_s"\nsd = 0.05\n',
                                 "observations[0] (id 'lap'): value: required"),
    "a held-out trace identical to a fitted one": (
        lambda tmp: trace_table("tr", "logs/race.csv", 50.0) + trace_table("again", "logs/race.csv", "corners",
                                                                            table="held_out"),
        "held_out[0] (id 'again')"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_speed_trace_input_is_one_line_exit_2_and_nothing_solved(case, fake_problem, fake_logs, cli, tmp_path):
    make, field = BAD[case]
    path = write_file(tmp_path / "cal.toml", GOOD_FREE + make(tmp_path))
    out = tmp_path / "never.h5"
    code, _, stderr = cli("calibrate", path, "--out", out)
    assert_one_line_exit_2(code, stderr, str(path), field)
    assert fake_problem.calls == [] and not out.exists()


# ---------------------------------------------------------------------------------------------------------
# The real solver: the truth recovered from a speed trace, not from a lap time (issue 24, item 4)

# A coarse mesh on which the recovery holds with margin (2026-12-22: friction-downforce correlation -0.916,
# each value within 0.8 se of the truth; docs/logged-laps.md).
REAL_INTERVALS = 30
REAL_POINTS_M = 20.0        # a point every 20 m: 74 residuals, 3-4 samples of a 10 Hz log apart at top speed (58 m/s)
LOG_SEED = 1


class _SharedLap:
    """LapProblem's interface over one module-wide LapProblem: each calibration's first solve of a case
    starts warm from the car's own lap instead of a 30-40 s cold homotopy (the fit still starts at the car's
    values; only the NLP's first iterate is shared)."""

    problem = None
    start = None

    def __init__(self, track, car, mesh, phases=None, options=None):
        assert mesh.intervals == REAL_INTERVALS and car.name == CAR.name

    def solve(self, conditions, warm_start=None, **kw):
        cls = type(self)
        return cls.problem.solve(conditions, warm_start=warm_start if warm_start is not None else cls.start, **kw)


@pytest.fixture(scope="module")
def real_truth(tmp_path_factory):
    from fe_strategy.ocp.problem import LapProblem

    track = load_track("test_circuit")
    problem = LapProblem(track, CAR, Mesh(intervals=REAL_INTERVALS))
    own = problem.solve(LapConditions(power_mode="race"))
    assert own.stats.ok, own.stats.message
    # The truth by continuation from the car's lap, as tools/synthetic_speed_trace.py makes it: solved in one
    # jump from the car's lap it lands in another local optimum of the NLP (39.3078 s against 39.2750 s here;
    # the two differ by up to 0.93 m/s in the braking into T4, s = 910-1060 m). The log is of the lap that a
    # calibration's small warm steps from the car's values reach.
    lap = continued_lap(problem, "race", own, {name: BASE[name] for name in TRUTH}, TRUTH)
    assert lap.stats.ok, lap.stats.message
    folder = tmp_path_factory.mktemp("speed_trace")
    log = write_motec_csv(folder / "truth.csv", sample_lap(lap, track, seed=LOG_SEED), venue=track.name)
    _SharedLap.problem, _SharedLap.start = problem, own
    return folder, log, lap


def _real_fit(folder: Path, name: str, observation: str):
    path = write_file(folder / f"{name}.toml", free_tables() + observation, intervals=REAL_INTERVALS)
    return run_calibration(path, folder / f"{name}.h5", problem_factory=_SharedLap, write_files=False)


@pytest.mark.slow
def test_the_real_lap_time_alone_leaves_friction_downforce_and_drag_to_their_priors(real_truth):
    folder, _, lap = real_truth
    result = _real_fit(folder, "lap_time", f'[[observations]]\nid = "lap"\npower_mode = "race"\n'
                       f'quantity = "lap_time_s"\nvalue = {lap.lap_time_s!r}\nsd = 0.05\n')
    for p in result.parameters:
        assert not p.identifiable and not math.isfinite(p.se_data), (p.name, p.verdict)


@pytest.mark.slow
def test_the_real_speed_trace_recovers_friction_downforce_and_drag(real_truth):
    folder, log, _ = real_truth
    result = _real_fit(folder, "trace", trace_table("trace", log.name, REAL_POINTS_M, power_mode="race"))
    for p in result.parameters:
        truth = TRUTH[p.name]
        assert abs(p.value - truth) <= RECOVERY_SE * p.se, (p.name, p.value, truth, p.se)
        # Pinned down by the trace, not by the prior, and not on a bound.
        assert p.identifiable and p.se_data < p.prior_sd and p.bound is None, (p.name, p.verdict)
        # The truth moves each by more than its standard error: the trace resolves the change asked.
        assert abs(truth - p.start) > p.se, (p.name, truth, p.start, p.se)
    corr = np.asarray(result.correlation)
    off = corr[~np.eye(len(corr), dtype=bool)]
    assert np.all(np.abs(off) < 0.95), corr
    # The sd given is the log's noise: the fitted residuals scatter by about one sd.
    rms_sd = math.sqrt(np.mean([r.residual_sd**2 for r in result.fitted]))
    assert 0.6 < rms_sd < 1.4, rms_sd
