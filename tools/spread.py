"""How far two evaluation environments move the solved numbers the real-solver tests compare.

A nonconvex NLP solved in another floating-point order (another CPU, library or compiler) follows
another path and lands a little elsewhere.  This script solves the cases behind the tests that compare
solved numbers to stored ones, or that need two starts to differ, once with the compiled NLP functions
and once with CasADi's virtual machine (``FE_STRATEGY_CODEGEN=0``), each in a fresh process, and prints
the spread per quantity as a markdown table (docs/testing.md, "Spread across environments").

    python tools/spread.py                   # both environments, then the table
    python tools/spread.py --emit out.json   # this process's environment only (used by the above)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ENVIRONMENTS = {"compiled": "1", "vm": "0"}
STUDY = """\
name = "spread"
track = "test_circuit"
car = "gen2"
[mesh]
intervals = 40
[defaults]
power_mode = "race"
t_ambient_c = 25.0
"""


def _quantities() -> dict[str, float]:
    """The solved numbers, by name (each a float)."""
    import fe_strategy as fe
    from fe_strategy.cli import main
    from fe_strategy.study import store

    out: dict[str, float] = {}
    # tests/test_sweep.py::test_real_sweep_on_the_test_circuit_gives_a_falling_curve (its snapshot)
    with tempfile.TemporaryDirectory() as tmp:
        study = Path(tmp) / "spread.toml"
        study.write_text(STUDY)
        h5 = Path(tmp) / "spread.h5"
        try:
            main(["sweep", "energy", str(study), "--caps", "0.8,0.9,1.0", "--degree", "2", "--out", str(h5)])
        except SystemExit as exc:
            if exc.code not in (0, None):
                raise
        car = fe.load_car("gen2")
        for s in store.read_summaries(h5):
            for key in ("lap_time_s", "energy_kwh", "delta_t_k"):
                out[f"sweep {s.case_id} {key}"] = float(getattr(s, key))
            # What a small real defect moves: a 1 % error of drag area or mass, relative to the lap time.
            for name, base in (("drag_area_m2", car.aero.drag_coefficient * car.aero.frontal_area_m2),
                               ("mass_kg", car.body.mass_kg)):
                if name in s.sensitivity:
                    out[f"defect {s.case_id} 1% {name} (rel. lap)"] = abs(s.sensitivity[name] * 0.01 * base
                                                                          / s.lap_time_s)
    # tests/test_multistart.py: both starts of a capped cold solve
    lap = fe.Lap(fe.load_track("test_circuit"), fe.load_car("gen2"), mesh=fe.Mesh(intervals=40))
    sol = lap.solve(power_mode="race", energy_cap_kwh=0.6)
    for start in sol.stats.starts:
        out[f"multistart {start['line']} lap_time_s"] = float(start["lap_time_s"])
    for key in ("lap_time_s", "energy_kwh", "delta_t_k", "regen_kwh"):
        out[f"multistart kept {key}"] = float(getattr(sol, key))
    # A free lap at 30 intervals (tests/test_sensitivity.py's mesh) and its lap-time sensitivities
    lap30 = fe.Lap(fe.load_track("test_circuit"), fe.load_car("gen2"), mesh=fe.Mesh(intervals=30))
    free = lap30.solve(power_mode="race")
    for key in ("lap_time_s", "energy_kwh", "delta_t_k", "peak_heat_kw"):
        out[f"free30 {key}"] = float(getattr(free, key))
    return out


def _emit(path: Path) -> None:
    path.write_text(json.dumps(_quantities(), indent=1) + "\n")


def _run_both(workdir: Path) -> dict[str, dict[str, float]]:
    got = {}
    for name, flag in ENVIRONMENTS.items():
        target = workdir / f"{name}.json"
        env = {**os.environ, "FE_STRATEGY_CODEGEN": flag, "OMP_NUM_THREADS": "1"}
        subprocess.run([sys.executable, __file__, "--emit", str(target)], env=env, check=True,
                       stdout=subprocess.DEVNULL)
        got[name] = json.loads(target.read_text())
    return got


def table(got: dict[str, dict[str, float]]) -> str:
    a, b = got["compiled"], got["vm"]
    rows = ["| quantity | compiled | VM | relative spread |", "|---|---:|---:|---:|"]
    for key in a:
        if key in b:
            rel = abs(a[key] - b[key]) / max(abs(a[key]), 1e-12)
            rows.append(f"| {key} | {a[key]:.9g} | {b[key]:.9g} | {rel:.2e} |")
    return "\n".join(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--emit", type=Path, help="solve in this process's environment and write JSON here")
    parser.add_argument("--keep", type=Path, help="keep both environments' JSON in this folder")
    args = parser.parse_args()
    if args.emit:
        _emit(args.emit)
        return
    workdir = args.keep or Path(tempfile.mkdtemp(prefix="fe_spread_"))
    workdir.mkdir(parents=True, exist_ok=True)
    print(table(_run_both(workdir)))


if __name__ == "__main__":
    main()
