"""The curated API: README's example runs as shown, and the API behaves as documented."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import fe_strategy as fe

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_example() -> str:
    section = README.read_text().split("## Python API", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


@pytest.mark.slow
def test_the_readme_example_runs_and_its_laps_behave(capsys):
    namespace: dict = {}
    exec(compile(readme_example(), "README.md:Python API", "exec"), namespace)
    sol, curve = namespace["sol"], namespace["curve"]
    assert sol.stats.status == "optimal"
    assert sol.energy_kwh == pytest.approx(1.6, abs=1e-4)        # the cap binds
    times = curve.lap_time_s
    assert set(times) == {2.0, 1.8, 1.6}
    # Less energy, a slower lap; and the sweep's 1.6 kWh lap is the same problem as the direct solve, from
    # another start: the same lap up to the spread of local optima (0.04 % measured; 0.5 % allowed).
    assert times[1.6] > times[1.8] > times[2.0]
    assert times[1.6] == pytest.approx(sol.lap_time_s, rel=5e-3)
    assert "t_lap =" in capsys.readouterr().out


def test_every_public_name_resolves_and_a_typo_is_an_attribute_error():
    for name in fe.__all__:
        assert getattr(fe, name) is not None, name
    assert fe.Conditions is fe.LapConditions
    with pytest.raises(AttributeError):
        fe.load_trak  # noqa: B018


def test_a_power_mode_is_resolved_with_the_car_and_a_bad_condition_is_a_value_error():
    car = fe.load_car("gen2")
    c = fe.Conditions(power_mode="qualifying", t_ambient_c=30.0).resolve(car)
    assert c.power_limit_kw == car.power_limit_kw("qualifying") and c.t_batt0_c == 30.0
    assert c.cooling_scale == car.cooling.cooling_scale
    assert fe.Conditions(power_limit_kw=150.0).resolve(car).power_limit_kw == 150.0
    with pytest.raises(ValueError, match="soc0"):
        fe.Conditions(soc0=1.5)
    with pytest.raises(fe.ConditionsError, match="power_mode"):
        fe.Conditions(power_mode="sprint")


def test_a_lap_takes_the_track_and_car_by_shipped_name_or_path_as_a_study_file_does():
    track, car = fe.load_track("test_circuit"), fe.load_car("gen2")
    circuits = Path(fe.__file__).resolve().parent / "data" / "circuits"
    cars = Path(fe.__file__).resolve().parent / "data" / "cars"
    for track_arg, car_arg in (("test_circuit", "gen2"), (circuits / "test_circuit.toml", cars / "gen2.toml"),
                               (str(circuits / "test_circuit.toml"), str(cars / "gen2.toml")), (track, car)):
        lap = fe.Lap(track_arg, car_arg, mesh=fe.Mesh(intervals=20))
        assert lap.track == track and isinstance(lap.track, fe.Track)
        assert isinstance(lap.car, fe.Car) and lap.car.model_dump(exclude={"path"}) == car.model_dump(exclude={"path"})
        assert lap._problem is None                      # naming them loads them; nothing is built or solved
    assert fe.Lap(track, car).car is car                 # an object passes through as it is
    problem = fe.LapProblem("test_circuit", "gen2", fe.Mesh(intervals=8))   # the same for the NLP's class
    assert problem.track == track and problem.car == car and problem.builds == 0


@pytest.mark.parametrize(("track", "car", "argument", "says"), [
    ("marakesh", "gen2", "track", r"track: 'marakesh' is not a shipped circuit \(fe-strategy track list\) or a "
                                  r"track file; did you mean 'marrakesh'\?"),
    ("test_circuit", "gen9x", "car", r"car: 'gen9x' is not a shipped car \(fe-strategy car list\) or a car .toml"),
    ("no_such_dir/circuit.csv", "gen2", "track", r"track: no_such_dir/circuit.csv: file not found"),
    ("test_circuit", Path("no_such_car.toml"), "car", r"car: no_such_car.toml: car file not found"),
    (3010.1, "gen2", "track", r"track: 3010.1 is not a track; give a shipped circuit name .* or a Track "
                              r"\(fe.load_track\)"),
    ("test_circuit", None, "car", r"car: None is not a car; give a shipped car name"),
    ("gen2", "test_circuit", "track", r"track: 'gen2' is not a shipped circuit"),
], ids=["misspelt-track", "unknown-car", "missing-track-file", "missing-car-file", "number", "none", "swapped"])
def test_a_bad_track_or_car_is_one_line_naming_the_argument_not_a_failure_in_the_solve(track, car, argument, says):
    for cls in (fe.Lap, fe.LapProblem):
        with pytest.raises(fe.OptionError, match=f"^{says}") as info:
            cls(track, car)
        assert info.value.name == argument and "\n" not in str(info.value)
    swapped = fe.load_car("gen2")
    with pytest.raises(fe.OptionError, match=r"^track: a Car \('gen2'\) is not a track"):
        fe.Lap(swapped, "gen2")


def test_an_unknown_channel_is_a_key_error_naming_the_channels(fake_problem):
    track, car = fe.load_track("test_circuit"), fe.load_car("gen2")
    lap = fe.Lap(track, car, mesh=fe.Mesh(intervals=20))
    lap._problem = fake_problem(track, car, lap.mesh, [])
    sol = lap.solve(energy_cap_kwh=0.6)
    assert sol["u"] is sol.channels["u"] and sol.unit("u") == "m/s"
    with pytest.raises(KeyError, match="no channel 'speed'.*u"):
        sol["speed"]
    with pytest.raises(AttributeError):
        sol.u  # noqa: B018  (channels are not attributes: a typo must not pass)
    with pytest.raises(fe.OptionError, match="energy_cap"):
        lap.solve(energy_cap=0.6)


def test_the_readme_names_the_codes_default_mesh():
    # README says the default once; it must be what Mesh() is.
    found = re.search(r"the default \((\d+) LGR-(\d) intervals\)", README.read_text())
    assert found, "README no longer states the default mesh"
    assert (int(found.group(1)), int(found.group(2))) == (fe.Mesh().intervals, fe.Mesh().degree)
