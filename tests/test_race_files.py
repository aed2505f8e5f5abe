"""Every shipped race file (studies/race/*.toml) gives a plan with the car it names (issue 22, item 6).

For each race file (the glob: a new race file is covered without editing this test) a coarse surrogate is built
with the real lap OCP (``surrogate build --coarse``: ``SurrogateSpec.coarse``, fewer energy caps, SOC and
temperature points, a coarse mesh) into tmp_path on two workers, and the race is planned through the command
(`race --json --no-refine`) on it.  So a car or track change that breaks a shipped race fails here, with the
command's one line saying which limit makes it infeasible, with numbers.

Asserted: a plan exists; it completes the race (its laps, eq. 54b's window of the rules); every lap keeps
SOC >= the floor and the battery temperature <= the limit; the energy used is at most the usable energy; and
what the plan says limits it follows from the plan's own numbers (tests/race_checks.py).  No lap time or energy
is compared with a stored number: the coarse surrogate is not the race's surrogate.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from race_checks import check_plan, check_verdict

from fe_strategy.data.cars import load_car
from fe_strategy.strategy.race_spec import load_race
from fe_strategy.strategy.surrogate_build import build_surrogate

RACE_DIR = Path(__file__).resolve().parents[1] / "studies" / "race"
RACE_FILES = sorted(RACE_DIR.glob("*.toml"))


def test_there_are_race_files():
    assert RACE_FILES, f"no race files in {RACE_DIR}"


def plan_race_file(race_file: Path, folder: Path, cli) -> tuple[dict, object]:
    """Build the coarse surrogate of ``race_file`` into ``folder`` and plan the race on it with the command
    (``cli``: the fixture of tests/conftest.py): (the plan's JSON, the race spec).  Fails with the command's error
    line when there is no plan."""
    spec = load_race(race_file)
    out = folder / f"{spec.name}_coarse.h5"
    built = build_surrogate(race_file, out, workers=2, coarse=True)
    assert not built.failed, built.failed
    assert built.surrogate.meta["car"] == load_car(spec.car).name        # the car the race file names
    code, text, err = cli("race", race_file, "--surrogate", out, "--json", "--no-refine")
    assert code == 0, f"{race_file.name} with car {spec.car}: {err.strip()}"
    return json.loads(text), spec


@pytest.mark.slow
@pytest.mark.parametrize("race_file", RACE_FILES, ids=lambda path: path.stem)
def test_shipped_race_file_plans_with_its_car(race_file, tmp_path, cli):
    d, spec = plan_race_file(race_file, tmp_path, cli)
    check_plan(d, spec)
    check_verdict(d, spec)
    assert any("coarse build" in note for note in d["notes"])
