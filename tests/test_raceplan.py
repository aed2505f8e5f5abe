"""Eq. 54b / 55: race planning on the lap-time curve, its paper numbers, properties and CLI."""

import json
import subprocess
import sys

import h5py
import numpy as np
import pytest

import fe_strategy.cli.raceplan  # noqa: F401  (registers race-plan until the lead adds it to _register)
from fe_strategy.cli import main
from fe_strategy.errors import UserError
from fe_strategy.strategy.energy_curve import EnergyCurve, write_fit
from fe_strategy.strategy.stint_plan import (
    STRICT_MARGIN_S,
    crossing_time_s,
    lap_time_window_s,
    plan_race,
    plan_race_with_stop,
    race_window_ok,
)

GEN2 = (2.717, -20.53, 64.13, -97.43, 139.6)  # eq. 54a
GEN3 = (3.063, -22.32, 67.24, -100.1, 138.3)  # sec. 4.4
DOMAIN = (1.0, 2.0)  # the paper does not print the fitted range
T_S = 45 * 60.0


@pytest.fixture(scope="module")
def gen3():
    return EnergyCurve(GEN3, DOMAIN)


@pytest.fixture(scope="module")
def gen2():
    return EnergyCurve(GEN2, DOMAIN)


@pytest.fixture(scope="module")
def gen3_stop(gen3):
    return plan_race_with_stop(gen3, 51.0)


# -- the paper's numbers ------------------------------------------------------------------------------


def test_gen3_no_stop_matches_the_paper(gen3):
    plan = plan_race(gen3, 51.0)
    assert plan.laps == 34
    assert round(plan.lap_time_s, 2) == 79.62
    assert plan.energy_per_lap_kwh == pytest.approx(51.0 / 34)
    assert plan.race_time_s == pytest.approx(34 * np.polyval(GEN3, 1.5))
    assert plan.note is None


def test_gen3_fast_charge_stop_matches_the_paper(gen3_stop):
    plan = gen3_stop
    assert plan.laps == 34
    assert round(plan.lap_time_s, 2) == 78.82
    # Same curve both sides and a convex curve: the energy is split evenly, 55 kWh over 34 laps.
    for stint in plan.stints:
        assert stint.energy_per_lap_kwh == pytest.approx(55.0 / 34, abs=1e-9)
        assert stint.lap_time_s == pytest.approx(78.8188, abs=1e-4)
    assert sum(s.laps for s in plan.stints) == 34
    assert plan.stints[0].laps * plan.stints[0].energy_per_lap_kwh <= 51.0 + 1e-9
    # The paper's "2.8 s longer" is 2.88 s on its printed curve (ERRATA.md).
    assert round(plan.delta_vs_no_stop_s, 2) == 2.88
    assert plan.race_time_s == pytest.approx(plan.no_stop.race_time_s + plan.delta_vs_no_stop_s)
    assert plan.pit_time_s == 30.0 and plan.pit_energy_kwh == 4.0


def test_gen2_plan_slows_down_to_fill_the_window(gen2):
    # By hand: 33 laps on all 52 kWh (1.576 kWh/lap, 81.73 s) end at 2697 s, before T, so the race
    # would run a 34th lap, which 52 kWh cannot pay for at a pace that ends lap 33 by T
    # (34 laps at 1.529 kWh/lap take 82.02 s each: lap 33 ends at 2706.6 s, after T).  The best
    # plan is 33 laps just slower than T / 33, leaving some energy unused.
    plan = plan_race(gen2, 52.0)
    assert plan.laps == 33
    assert plan.lap_time_s == pytest.approx((T_S + STRICT_MARGIN_S) / 33, abs=1e-9)
    assert plan.race_time_s == pytest.approx(T_S + STRICT_MARGIN_S, abs=1e-8)
    assert plan.laps * plan.energy_per_lap_kwh <= 52.0
    assert plan.energy_used_kwh == pytest.approx(33 * plan.energy_per_lap_kwh)
    assert plan.energy_used_kwh < 52.0 - 0.4
    assert T_S < plan.laps * plan.lap_time_s < T_S + plan.lap_time_s
    assert plan.lap_time_s == pytest.approx(np.polyval(GEN2, plan.energy_per_lap_kwh), abs=1e-9)
    assert DOMAIN[0] <= plan.energy_per_lap_kwh <= DOMAIN[1]


def test_extra_lap_rule(gen3):
    # "45 minutes plus one lap": one more lap after the first crossing after T.
    plan = plan_race(gen3, 51.0, extra_laps=1)
    assert plan.laps == 35
    t = plan.lap_time_s
    assert 33 * t <= T_S < 34 * t
    assert plan.energy_per_lap_kwh == pytest.approx(51.0 / 35)


# -- window and energy as equations ---------------------------------------------------------------------


def test_window_functions():
    lo, hi = lap_time_window_s(34, T_S, 0)
    assert lo == pytest.approx((T_S + STRICT_MARGIN_S) / 34) and hi == pytest.approx(T_S / 33)
    assert lap_time_window_s(1, 30.0, 0)[1] == np.inf
    # With a stop, its time counts from lap n1 on.
    assert crossing_time_s(3, 3, 80.0, 79.0, 30.0) == 270.0
    assert crossing_time_s(2, 3, 80.0, 79.0, 30.0) == 160.0
    assert race_window_ok([1000.0, 2000.0, 2701.0], T_S, 0)
    assert not race_window_ok([1000.0, 2000.0, 2700.0], T_S, 0)  # T < race is strict
    assert not race_window_ok([1000.0, 2700.5, 2800.0], T_S, 0)
    assert race_window_ok([1000.0, 2700.5, 2800.0], T_S, 1)


# -- properties --------------------------------------------------------------------------------------


def test_more_energy_never_gives_fewer_laps(gen3, gen2):
    for curve in (gen3, gen2):
        for extra in (0, 1):
            laps = [plan_race(curve, e, extra_laps=extra).laps for e in np.arange(36.0, 90.0, 0.25)]
            assert all(b >= a for a, b in zip(laps, laps[1:], strict=False))
            assert laps[-1] > laps[0]


def test_every_plan_is_self_consistent(gen3, gen2):
    for curve in (gen3, gen2):
        for energy in (40.0, 51.0, 52.0, 60.0, 75.0):
            plan = plan_race(curve, energy)
            assert plan.laps * plan.energy_per_lap_kwh <= energy + 1e-9
            assert T_S < plan.race_time_s <= T_S + plan.lap_time_s
            assert plan.lap_time_s == pytest.approx(curve.lap_time_s(plan.energy_per_lap_kwh), abs=1e-9)


def test_a_slower_stop_never_helps(gen3):
    previous = None
    for pit_time_s in (0.0, 10.0, 20.0, 25.0, 30.0, 45.0, 100.0):
        plan = plan_race_with_stop(gen3, 51.0, pit_time_s=pit_time_s)
        if previous is not None:
            assert plan.laps <= previous.laps
            if plan.laps == previous.laps:
                assert plan.race_time_s >= previous.race_time_s - 1e-9
        previous = plan


def test_a_stop_without_energy_never_beats_no_stop(gen3, gen2):
    for curve, energy in ((gen3, 51.0), (gen2, 52.0), (gen3, 40.0)):
        for pit_time_s in (0.0, 30.0):
            plan = plan_race_with_stop(curve, energy, pit_energy_kwh=0.0, pit_time_s=pit_time_s)
            assert plan.laps <= plan.no_stop.laps
            if plan.laps == plan.no_stop.laps:
                assert plan.delta_vs_no_stop_s >= -1e-9


def test_stop_plan_against_brute_force():
    """A 2-D grid over both stints' energies never finds a better plan than the planner."""
    before = EnergyCurve(GEN3, DOMAIN)
    after = EnergyCurve(GEN2, DOMAIN)  # a different curve after the stop
    energy, pit_energy, pit_time = 48.0, 4.0, 25.0
    plan = plan_race_with_stop(
        before, energy, pit_energy_kwh=pit_energy, pit_time_s=pit_time, curve_after=after
    )
    e = np.linspace(*DOMAIN, 301)
    e1, e2 = np.meshgrid(e, e, indexing="ij")
    t1, t2 = np.polyval(GEN3, e1), np.polyval(GEN2, e2)
    best = (0, np.inf)
    for laps in range(plan.laps, plan.laps + 2):
        for n1 in range(1, laps):
            n2 = laps - n1
            race = n1 * t1 + pit_time + n2 * t2
            ok = (n1 * e1 <= energy) & (n1 * e1 + n2 * e2 <= energy + pit_energy)
            ok &= (race > T_S) & (race - t2 <= T_S)
            if ok.any():
                candidate = (laps, -float(race[ok].min()))
                best = max(best, candidate)
    assert best[0] <= plan.laps
    if best[0] == plan.laps:
        assert plan.race_time_s <= -best[1] + 1e-9


def test_curve_with_a_minimum_inside_the_domain():
    # Past about 2.07 kWh the printed Gen3 quartic rises: a plan never pays for that.
    wide = EnergyCurve(GEN3, (1.0, 2.5))
    plan = plan_race(wide, 90.0)
    assert plan.energy_per_lap_kwh == pytest.approx(2.068047, abs=1e-6)
    assert plan.note is None
    stop = plan_race_with_stop(wide, 80.0)
    assert all(s.energy_per_lap_kwh <= 2.0681 for s in stop.stints)


def test_domain_top_is_reported_not_exceeded(gen3):
    plan = plan_race(gen3, 80.0)
    assert plan.energy_per_lap_kwh == 2.0
    assert "top of the fitted domain" in plan.note
    # With the unconstrained lap known, energy above the domain buys that lap and no note.
    known = EnergyCurve(GEN3, DOMAIN, unconstrained_lap_s=77.4, unconstrained_energy_kwh=2.07)
    plan = plan_race(known, 80.0)
    assert plan.lap_time_s == 77.4 and plan.energy_per_lap_kwh == 2.07 and plan.note is None


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(energy_kwh=-1.0), "--energy-kwh -1"),
        (dict(energy_kwh=0.0), "--energy-kwh 0"),
        (dict(energy_kwh=20.0), "too little"),
        (dict(energy_kwh=51.0, duration_min=0.0), "--duration-min 0"),
        (dict(energy_kwh=51.0, duration_min=0.75), "shorter than the fastest lap"),
        (dict(energy_kwh=51.0, extra_laps=-1), "--extra-laps"),
    ],
)
def test_bad_plan_inputs(gen3, kwargs, match):
    with pytest.raises(UserError, match=match):
        plan_race(gen3, **kwargs)


def test_bad_stop_inputs(gen3):
    with pytest.raises(UserError, match="--pit-time-s -5"):
        plan_race_with_stop(gen3, 51.0, pit_time_s=-5.0)
    with pytest.raises(UserError, match="--pit-energy-kwh"):
        plan_race_with_stop(gen3, 51.0, pit_energy_kwh=-4.0)


# -- CLI --------------------------------------------------------------------------------------------

GEN3_ARGS = ["race-plan", "--coeffs", ",".join(map(str, GEN3)), "--domain", "1.0,2.0", "--energy-kwh", "51"]


def _run(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    out, err = capsys.readouterr()
    return exc.value.code or 0, out, err


def test_cli_json_no_stop(capsys):
    code, out, _ = _run([*GEN3_ARGS, "--json"], capsys)
    assert code == 0
    data = json.loads(out)
    assert {"laps", "energy_per_lap_kwh", "lap_time_s", "race_time_s"} <= data.keys()
    assert data["laps"] == 34 and round(data["lap_time_s"], 2) == 79.62


def test_cli_json_with_stop(capsys):
    code, out, _ = _run([*GEN3_ARGS, "--pitstop", "--json"], capsys)
    assert code == 0
    data = json.loads(out)
    assert {"laps", "energy_per_lap_kwh", "lap_time_s", "race_time_s", "stints", "pit_time_s"} <= data.keys()
    assert round(data["delta_vs_no_stop_s"], 2) == 2.88
    assert [set(s) for s in data["stints"]] == [{"laps", "energy_per_lap_kwh", "lap_time_s"}] * 2
    assert data["no_stop"]["laps"] == 34


def test_cli_table(capsys):
    code, out, _ = _run([*GEN3_ARGS, "--pitstop"], capsys)
    assert code == 0
    assert "fast-charge stop" in out and "no stop" in out and "+2.879" in out


def test_cli_reads_a_results_file(tmp_path, capsys):
    path = tmp_path / "gen3.h5"
    with h5py.File(path, "w") as f:
        write_fit(f, EnergyCurve(GEN3, DOMAIN))
    code, out, _ = _run(["race-plan", "--curve", str(path), "--energy-kwh", "51", "--json"], capsys)
    assert code == 0 and json.loads(out)["laps"] == 34


def _gen3_argv(**values):
    """GEN3_ARGS with some option values replaced (option name without dashes, _ for -) or added."""
    argv = list(GEN3_ARGS)
    for name, value in values.items():
        flag = "--" + name.replace("_", "-")
        if value is True:
            argv.append(flag)
        elif flag in argv:
            argv[argv.index(flag) + 1] = value
        else:
            argv += [flag, value]
    return argv


@pytest.mark.parametrize(
    "values, match",
    [
        (dict(domain="2.0,1.0"), "empty or reversed"),
        (dict(domain="1.0,1.0"), "empty or reversed"),
        (dict(domain="1.0"), "--domain"),
        (dict(energy_kwh="-5"), "--energy-kwh -5"),
        (dict(energy_kwh="abc"), "--energy-kwh 'abc'"),
        (dict(duration_min="0.5"), "no lap count fills it"),
        (dict(energy_kwh="10"), "too little"),
        (dict(pit_time_s="20"), "only applies with --pitstop"),
        (dict(pitstop=True, pit_time_s="-1"), "--pit-time-s -1"),
        (dict(coeffs="1,x"), "--coeffs"),
    ],
)
def test_cli_bad_input_is_one_line_exit_2(values, match, capsys):
    code, _, err = _run(_gen3_argv(**values), capsys)
    assert code == 2
    assert err.startswith("error: ") and match in err
    assert len(err.strip().splitlines()) == 1
    assert "Traceback" not in err


def test_cli_file_without_fit(tmp_path, capsys):
    path = tmp_path / "no_fit.h5"
    with h5py.File(path, "w") as f:
        f.create_group("runs")
    code, _, err = _run(["race-plan", "--curve", str(path), "--energy-kwh", "51"], capsys)
    assert code == 2 and "no_fit.h5" in err and len(err.strip().splitlines()) == 1


def test_cli_end_to_end_exit_code():
    # The real entry point in a fresh interpreter: exit 2, one line, no traceback.
    code = "import fe_strategy.cli.raceplan; from fe_strategy.cli import main; main()"
    args = ["race-plan", "--coeffs", "1,2,3", "--domain", "2,1", "--energy-kwh", "51"]
    proc = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.startswith("error: ") and len(proc.stderr.strip().splitlines()) == 1


def test_a_stop_that_costs_a_lap_says_so(capsys):
    """Our Marrakesh Gen2 curve at 52 kWh: without a stop the plan fills 37 laps; with a 4 kWh / 30 s stop
    the faster laps cannot make up the 30 s and 36 laps end the race, shorter but a lap down.  The plan
    must report the lost lap, not the shorter race as a gain."""
    args = ["race-plan", "--coeffs", "17.79,-126.3,335.9,-398.2,252.2", "--domain", "1.2,2.1",
            "--energy-kwh", "52", "--pitstop"]
    code, out, _ = _run([*args, "--json"], capsys)
    assert code == 0
    data = json.loads(out)
    assert data["laps"] < data["no_stop"]["laps"]
    assert data["laps_vs_no_stop"] == data["laps"] - data["no_stop"]["laps"] < 0
    assert data["delta_vs_no_stop_s"] < 0 and "do not stop" in data["note"]
    code, out, _ = _run(args, capsys)
    assert code == 0 and "-1 lap" in out and "do not stop" in out
    # The paper's Gen3 case keeps its lap count: no lap row, no verdict note.
    code, out, _ = _run([*GEN3_ARGS, "--pitstop", "--json"], capsys)
    assert json.loads(out)["laps_vs_no_stop"] == 0


def test_the_paper_report_plans_the_stop_over_the_same_45_minute_race(gen3):
    """The batch report's with-stop plan (eq. 55) is the same race as its no-stop plan: 45 minutes, a
    4 kWh / 30 s stop.  (Passed positionally, the pit energy and time once became a 4-minute race plus 30
    laps, which still gave the paper's numbers on its printed curve.)"""
    from fe_strategy.report.paper import _plans

    no_stop, stop = _plans(gen3)
    assert stop.duration_min == no_stop.duration_min == 45.0 and stop.extra_laps == no_stop.extra_laps == 0
    assert (stop.pit_energy_kwh, stop.pit_time_s) == (4.0, 30.0)
    assert stop.race_time_s > 45 * 60.0 and stop.no_stop.laps == no_stop.laps
