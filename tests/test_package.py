"""The installed package carries its data: a wheel built from this tree holds the circuits (with their
licences and sources), the cars and the report's paper values, and a non-editable install of it lists
and solves a shipped circuit without the source tree."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from fe_strategy.data.cars import shipped_cars
from fe_strategy.data.track import TRACKS_DIR, shipped_tracks

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    # Built from a copy of the tree, so the build leaves nothing in the work tree.
    out, source = tmp_path_factory.mktemp("wheel"), tmp_path_factory.mktemp("source") / "fe-strategy"
    shutil.copytree(REPO, source, ignore=shutil.ignore_patterns(".venv", ".git", "results", "build", "*.egg-info",
                                                                 "__pycache__", ".pytest_cache", ".ruff_cache"))
    res = subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "-w", str(out), str(source)],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    (path,) = out.glob("fe_strategy-*.whl")
    return path


def test_the_wheel_holds_every_shipped_circuit_car_licence_and_source(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for circuit in shipped_tracks():
        assert f"fe_strategy/data/circuits/{circuit}.toml" in names
    for data in (p.name for p in TRACKS_DIR.iterdir() if p.is_file()):  # traces, licences, SOURCES.md
        assert f"fe_strategy/data/circuits/{data}" in names, data
    assert any(n.startswith("fe_strategy/data/circuits/LICENSE_") for n in names)
    for car in shipped_cars():
        assert f"fe_strategy/data/cars/{car}.toml" in names
    assert "fe_strategy/data/cars/battery_curves.csv" in names
    assert "fe_strategy/report/paper_values.toml" in names
    meta = next(n for n in names if n.endswith(".dist-info/METADATA"))
    text = zipfile.ZipFile(wheel).read(meta).decode()
    assert "License-Expression: MIT" in text


@pytest.mark.slow
def test_a_non_editable_install_lists_and_solves_a_shipped_circuit(wheel, tmp_path):
    # The wheel alone (no source tree on the path), with the dependencies of this environment.
    target = tmp_path / "site"
    res = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(target),
                          str(wheel)], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    env = {**os.environ, "PYTHONPATH": str(target)}
    work = tmp_path / "elsewhere"
    work.mkdir()

    def cli(*args):
        code = "import sys, fe_strategy; from fe_strategy.cli import main; print(fe_strategy.__file__); main()"
        return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, cwd=work, env=env,
                              timeout=600)

    tracks = cli("track", "list")
    assert tracks.returncode == 0, tracks.stderr
    assert tracks.stdout.splitlines()[0].startswith(str(target))   # the installed copy, not this tree
    for name in shipped_tracks():
        assert name in tracks.stdout
    cars = cli("car", "list")
    assert cars.returncode == 0 and all(name in cars.stdout for name in shipped_cars()), cars.stderr
    (work / "s.toml").write_text('name = "s"\ntrack = "test_circuit"\ncar = "gen2"\n[mesh]\nintervals = 20\n'
                                 '[[cases]]\nid = "race"\npower_mode = "race"\n')
    solved = cli("solve", "s.toml")
    assert solved.returncode == 0, solved.stderr[-2000:]
    assert (work / "results" / "s.h5").exists() and "optimal" in solved.stdout
