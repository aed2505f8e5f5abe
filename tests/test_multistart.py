"""Multi-start cold solves: the homotopy runs from each start line and the fastest lap is kept.

On test_circuit at 40 intervals under a 0.6 kWh cap the racing-line and centreline starts have landed
0.03-0.2 % apart, depending on the machine: whether the two starts differ is a floating-point path, not
a property of the code (docs/testing.md, "Spread across environments").  So this test asserts only what
holds for any pair of optima: both starts are recorded with their own homotopy, the kept lap is the
fastest of them, the spread is theirs, and the kept lap is a true optimum (a warm re-solve from it
stays there).  Which lap is kept when they differ is tested apart from the solver in
tests/test_start_selection.py.
"""

from __future__ import annotations

import pytest

import fe_strategy as fe

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def lap():
    # Every start through both stages, so each start's own 7-DOF lap is recorded.
    return fe.Lap(fe.load_track("test_circuit"), fe.load_car("gen2"), mesh=fe.Mesh(intervals=40),
                  options=fe.SolverOptions(full_stage_starts=0))


@pytest.fixture(scope="module")
def free(lap):
    return lap.solve(power_mode="race", energy_cap_kwh=0.6)


def test_every_start_is_recorded_and_the_fastest_is_kept(free):
    st = free.stats
    assert st.status == "optimal"
    lines = [s["line"] for s in st.starts]
    assert lines == list(fe.SolverOptions().cold_starts) and len(lines) >= 2
    laps = [s["lap_time_s"] for s in st.starts]
    assert all(t is not None for t in laps)
    # The kept lap is the fastest start's (whether or not the starts found different optima).
    assert free.lap_time_s == pytest.approx(min(laps), rel=1e-9)
    assert st.start_spread_s == pytest.approx(max(laps) - min(laps))
    # Each start ran its own homotopy: a quasi-static stage and a full stage per line.
    assert [(s.stage, s.start) for s in st.stages if s.stage in ("quasi_static", "full")] == \
        [(stage, line) for line in lines for stage in ("quasi_static", "full")]


def test_the_kept_lap_is_a_local_optimum(lap, free):
    again = lap.solve(power_mode="race", energy_cap_kwh=0.6, warm_start=free)
    assert again.stats.warm_started and again.lap_time_s == pytest.approx(free.lap_time_s, rel=1e-5)


def test_ranked_starts_refine_one_start_and_keep_a_converged_local_optimum(free):
    """``full_stage_starts = 1``: both starts run the guess stage, one (the faster guess lap) the 7-DOF
    stage; that start's stages are the ones the all-starts solve ran for it, so its lap is that start's lap
    there (whichever optimum each start lands in on this machine), never faster than the all-starts lap."""
    ranked_lap = fe.Lap(fe.load_track("test_circuit"), fe.load_car("gen2"), mesh=fe.Mesh(intervals=40),
                        options=fe.SolverOptions(full_stage_starts=1))
    ranked = ranked_lap.solve(power_mode="race", energy_cap_kwh=0.6)
    st = ranked.stats
    assert st.status == "optimal"
    lines = list(fe.SolverOptions().cold_starts)
    assert [s.start for s in st.stages if s.stage == "quasi_static"] == lines
    full = [s.start for s in st.stages if s.stage == "full"]
    guess_laps = {s["line"]: s["guess_lap_time_s"] for s in st.starts}
    assert full == [min(guess_laps, key=guess_laps.get)]
    assert [s["refined"] for s in st.starts].count(True) == 1
    all_starts = {s["line"]: s["lap_time_s"] for s in free.stats.starts}
    assert ranked.lap_time_s == pytest.approx(all_starts[full[0]], rel=1e-9)
    assert ranked.lap_time_s >= free.lap_time_s * (1 - 1e-9)
