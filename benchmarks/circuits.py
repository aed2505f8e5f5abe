"""Cold and warm solves on every shipped circuit (issue 17): one JSON line per circuit.

For each circuit (or the paths given): build the problem (with a warm compile cache a new circuit
compiles nothing), a cold solve at race power with no energy cap (every stage's iterations and time),
then a warm re-solve with the energy cap at 90 % of the cold lap's energy.  Each circuit runs in its own
process, so its peak memory is its own.

    python benchmarks/circuits.py                       # every shipped circuit, JSON lines on stdout
    python benchmarks/circuits.py berlin_2018 my.toml   # some circuits (a name or a path)
    python benchmarks/circuits.py --table results.jsonl # README's markdown table from saved lines
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

WARM_CAP_SHARE = 0.9     # the warm re-solve's energy cap, as a share of the cold lap's energy


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              check=True, cwd=os.path.dirname(os.path.abspath(__file__))).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def one(track_ref: str, car_name: str, intervals: int | None) -> dict:
    from fe_strategy.data.cars import load_car
    from fe_strategy.data.track import load_track
    from fe_strategy.ocp import codegen
    from fe_strategy.ocp.conditions import LapConditions
    from fe_strategy.ocp.mesh import Mesh
    from fe_strategy.ocp.problem import LapProblem

    mesh = Mesh() if intervals is None else Mesh(intervals=intervals)
    t0 = time.perf_counter()
    problem = LapProblem(load_track(track_ref), load_car(car_name), mesh)
    problem.transcription("quasi_static")
    problem.transcription("full")
    build_s = time.perf_counter() - t0
    cold = problem.solve(LapConditions(power_mode="race"))
    problem.transcription("full", "warm")
    cap = round(WARM_CAP_SHARE * cold.energy_kwh, 3) if cold.stats.ok else None
    t1 = time.perf_counter()
    warm = problem.solve(LapConditions(power_mode="race", energy_cap_kwh=cap), warm_start=cold) if cap else None
    warm_s = time.perf_counter() - t1
    return {
        "track": problem.track.name, "car": car_name, "length_m": round(float(problem.track.length_m), 1),
        "n_intervals": mesh.intervals, "degree": mesh.degree, "n_variables": cold.stats.n_variables,
        "build_s": round(build_s, 2), "compiled": len(codegen.COMPILED),
        "cold_status": cold.stats.status, "cold_iterations": cold.stats.iterations,
        "cold_s": round(cold.stats.solve_time_s, 2),
        "cold_stages": [{"stage": str(st.stage), "start": st.start, "iterations": st.iterations,
                         "wall_s": round(st.wall_s, 2), "ipopt_status": st.ipopt_status} for st in cold.stats.stages],
        "lap_time_s": round(cold.lap_time_s, 3) if cold.stats.ok else None,
        "energy_kwh": round(cold.energy_kwh, 4) if cold.stats.ok else None,
        "warm_cap_kwh": cap, "warm_status": warm.stats.status if warm else None,
        "warm_iterations": warm.stats.iterations if warm else None, "warm_s": round(warm_s, 2) if warm else None,
        "warm_lap_time_s": round(warm.lap_time_s, 3) if warm and warm.stats.ok else None,
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1),
        "commit": _commit(), "date": time.strftime("%Y-%m-%d"),
    }


def table(lines: list[dict]) -> str:
    head = ("| circuit | length [km] | cold: iterations (per start: guess stage + full) | cold [s] | "
            "warm at 90 % energy: iterations | "
            "warm [s] | lap [s] | peak memory [MB] |\n|---|---|---|---|---|---|---|---|")
    rows = []
    for r in lines:
        by_start: dict[str, list[str]] = {}
        for st in r["cold_stages"]:
            by_start.setdefault(st["start"] or "-", []).append(str(st["iterations"]))
        stages = "; ".join(f"{start} {' + '.join(its)}" for start, its in by_start.items())
        rows.append(f"| {r['track']} | {r['length_m'] / 1000:.3f} | {r['cold_iterations']} ({stages}) | "
                    f"{r['cold_s']} | {r['warm_iterations']} | {r['warm_s']} | {r['lap_time_s']} | "
                    f"{r['peak_rss_mb']:.0f} |")
    first = lines[0] if lines else {}
    return head + "\n" + "\n".join(rows) + f"\n\nMeasured {first.get('date', '?')} at {first.get('commit', '?')}."


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("tracks", nargs="*", help="circuit names or paths (default: every shipped circuit)")
    ap.add_argument("--car", default="gen2")
    ap.add_argument("--intervals", type=int, default=None, help="mesh intervals (default: the Mesh default)")
    ap.add_argument("--one", action="store_true", help=argparse.SUPPRESS)   # the child process of one circuit
    ap.add_argument("--table", metavar="JSONL", help="print README's table from saved JSON lines and stop")
    args = ap.parse_args()
    if args.table:
        with open(args.table) as fh:
            print(table([json.loads(line) for line in fh if line.strip()]))
        return
    if args.one:
        print(json.dumps(one(args.tracks[0], args.car, args.intervals)), flush=True)
        return
    from fe_strategy.data.track import shipped_tracks

    for ref in args.tracks or shipped_tracks():
        cmd = [sys.executable, os.path.abspath(__file__), "--one", ref, "--car", args.car]
        if args.intervals is not None:
            cmd += ["--intervals", str(args.intervals)]
        done = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
        line = done.stdout.strip().splitlines()[-1] if done.stdout.strip() else ""
        print(line if done.returncode == 0 and line else json.dumps(
            {"track": ref, "error": (done.stderr.strip().splitlines() or ["no output"])[-1]}), flush=True)


if __name__ == "__main__":
    main()
