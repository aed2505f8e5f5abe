"""Fast guards of the results file (issue 16; docs/testing.md, "Mutation check").

- The spec hash decides whether a stored case is reused: it must change with every condition declared in
  ``fe_strategy.ocp.conditions.CONDITION_FIELDS`` (and not with the case id alone).
- A crash in the middle of a write (an exception, or the process killed outright) leaves the results file
  as it was before the write, never half written.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import fe_strategy
from fe_strategy.data.cars import load_car
from fe_strategy.data.track import load_track
from fe_strategy.ocp.conditions import CONDITION_FIELDS, CONDITION_INFO, LapConditions
from fe_strategy.ocp.mesh import Mesh
from fe_strategy.study import store
from fe_strategy.study.spec import parse_study, resolve_study

TESTS = Path(__file__).resolve().parent


def _changed_value(name: str, base):
    """A value of condition ``name`` inside its allowed range and different from ``base``."""
    info = CONDITION_INFO[name]
    for frac in (0.5, 0.75):
        value = info.low + frac * (info.high - info.low)
        if value != base:
            return value
    raise AssertionError(name)


def test_the_spec_hash_changes_with_every_condition():
    car = load_car("gen2")
    base = LapConditions(energy_cap_kwh=1.4, delta_t_cap_k=5.0, lap_time_max_s=90.0).resolve(car)
    base_fields = {k: v for k, v in base.case_fields().items() if k in CONDITION_FIELDS}
    cases = [{"id": "base", **base_fields}, {"id": "base-renamed", **base_fields}]
    for name in CONDITION_FIELDS:
        cases.append({"id": f"c-{name}", **base_fields, name: _changed_value(name, base_fields[name])})
    # power_mode resolves into power_limit_kw: another mode is another case
    cases.append({"id": "mode", **{k: v for k, v in base_fields.items() if k != "power_limit_kw"},
                  "power_mode": "qualifying"})
    study = resolve_study(parse_study({"name": "hash", "track": "test_circuit", "car": "gen2",
                                       "mesh": {"intervals": 10}, "cases": cases}))
    track_fp = store.track_fingerprint(study.track, study.track_ref)
    hashes = {c.case_id: store.spec_hash(c, study, track_fp) for c in study.cases}
    assert hashes["base"] == store.spec_hash(study.case("base"), study, track_fp)   # deterministic
    assert hashes["base-renamed"] == hashes["base"]          # the id alone does not make another solve
    for name in CONDITION_FIELDS:
        case = study.case(f"c-{name}")
        assert case.fields[name] != base_fields[name]        # the study did change it
        assert hashes[f"c-{name}"] != hashes["base"], f"the spec hash ignores {name}"
    assert study.case("mode").fields["power_limit_kw"] != base_fields["power_limit_kw"]
    assert hashes["mode"] != hashes["base"]
    assert len(set(hashes.values())) == len(hashes) - 1      # all different but the renamed copy


@pytest.fixture(scope="module")
def solutions():
    """Two synthetic laps (the test suite's FakeLapProblem) of test_circuit: race and qualifying power."""
    from conftest import FakeLapProblem

    car = load_car("gen2")
    pb = FakeLapProblem(load_track("test_circuit"), car, Mesh(intervals=10))
    return (pb.solve(LapConditions(power_mode="race").resolve(car)),
            pb.solve(LapConditions(power_mode="qualifying").resolve(car)))


def _contents(path: Path) -> dict:
    """Every case of the file: its summary attributes and its channels."""
    out = {}
    for s in store.read_summaries(path):
        sol = store.load_solution(path, s.case_id)
        out[s.case_id] = (s.status, s.spec_hash, s.lap_time_s, {k: np.asarray(v) for k, v in sol.channels.items()})
    return out


def _same(a: dict, b: dict) -> bool:
    if a.keys() != b.keys():
        return False
    for k in a:
        if a[k][:3] != b[k][:3] or a[k][3].keys() != b[k][3].keys():
            return False
        if not all(np.array_equal(a[k][3][c], b[k][3][c]) for c in a[k][3]):
            return False
    return True


def _write(path, case_id, solution, tag):
    store.write_case(path, case_id, spec={"case_id": case_id, "tag": tag}, spec_hash=f"hash-{tag}",
                     solution=solution, study_name="crash")


@pytest.mark.parametrize("target", ["new-case", "replaced-case"])
def test_an_exception_in_the_middle_of_a_write_leaves_the_old_file(solutions, tmp_path, monkeypatch, target):
    race, quali = solutions
    out = tmp_path / "crash.h5"
    _write(out, "a", race, "old")
    before = _contents(out)
    real_units = store.channel_units
    calls = {"n": 0}

    def units_then_crash(name):
        calls["n"] += 1
        if calls["n"] > 5:           # five channels of the case are written, then Ctrl-C
            raise KeyboardInterrupt
        return real_units(name)

    monkeypatch.setattr(store, "channel_units", units_then_crash)
    with pytest.raises(KeyboardInterrupt):
        _write(out, "b" if target == "new-case" else "a", quali, "new")
    monkeypatch.setattr(store, "channel_units", real_units)
    assert calls["n"] > 5                                    # the crash did come mid-write
    assert _same(_contents(out), before)                     # the old file, whole
    _write(out, "b", quali, "new")                           # and the next write works
    after = _contents(out)
    assert set(after) == {"a", "b"} and after["b"][1] == "hash-new"


_KILLED_WRITER = """
import os, sys
sys.path.insert(0, {tests!r})
from conftest import FakeLapProblem
import fe_strategy
from fe_strategy.data.cars import load_car
from fe_strategy.data.track import load_track
from fe_strategy.ocp.conditions import LapConditions
from fe_strategy.ocp.mesh import Mesh
from fe_strategy.study import store
assert fe_strategy.__file__ == {package!r}, fe_strategy.__file__
car = load_car("gen2")
sol = FakeLapProblem(load_track("test_circuit"), car, Mesh(intervals=10)).solve(
    LapConditions(power_mode="qualifying").resolve(car))
real_units, calls = store.channel_units, [0]
def units_then_die(name):
    calls[0] += 1
    if calls[0] > 5:
        os._exit(9)              # killed: no cleanup, no close, no flush
    return real_units(name)
store.channel_units = units_then_die
store.write_case({path!r}, {case_id!r}, spec={{"case_id": {case_id!r}}}, spec_hash="hash-new", solution=sol)
"""


@pytest.mark.parametrize("case_id", ["b", "a"])
def test_a_process_killed_in_the_middle_of_a_write_leaves_the_old_file(solutions, tmp_path, case_id):
    race, _ = solutions
    out = tmp_path / "killed.h5"
    _write(out, "a", race, "old")
    before = _contents(out)
    package = fe_strategy.__file__
    code = _KILLED_WRITER.format(tests=str(TESTS), package=package, path=str(out), case_id=case_id)
    # The child imports this same package (a mutation run puts its copy on PYTHONPATH).
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(Path(package).resolve().parents[1]), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=env, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 9, proc.stderr
    store.check_results_file(out)                            # still our file, readable
    assert _same(_contents(out), before)
