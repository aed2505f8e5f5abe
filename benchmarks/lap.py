"""Lap-solve benchmark (issue 4): Marrakesh, Gen2, 200 kW, 1.6 kWh cold, then 1.4 kWh warm-started.

Prints one line of JSON.  Run with ``make bench`` or ``python benchmarks/lap.py [--intervals K]``.
The first run on a machine also compiles the NLP functions (cached in ~/.cache/fe-strategy); pass
``--fresh-cache`` to time that compile as part of the build.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import tempfile
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--track", default="marrakesh")
    ap.add_argument("--car", default="gen2")
    ap.add_argument("--intervals", type=int, default=None, help="mesh intervals (default: the Mesh default)")
    ap.add_argument("--degree", type=int, default=3)
    ap.add_argument("--fresh-cache", action="store_true", help="compile into an empty cache")
    args = ap.parse_args()
    if args.fresh_cache:
        os.environ["FE_STRATEGY_CACHE"] = tempfile.mkdtemp(prefix="fe-bench-")

    from fe_strategy.data.cars import load_car
    from fe_strategy.data.track import load_track
    from fe_strategy.ocp.conditions import LapConditions
    from fe_strategy.ocp.mesh import Mesh
    from fe_strategy.ocp.problem import LapProblem

    mesh = Mesh(degree=args.degree) if args.intervals is None else Mesh(intervals=args.intervals, degree=args.degree)
    t0 = time.perf_counter()
    problem = LapProblem(load_track(args.track), load_car(args.car), mesh)
    # Build both NLPs of the cold chain before timing the solves.  A compile into an empty cache runs in the
    # background, so its time is split between build_s and the first solve's wait: compare solve_s.
    problem.transcription("quasi_static")
    problem.transcription("full")
    build_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    cold = problem.solve(LapConditions(power_limit_kw=200.0, energy_cap_kwh=1.6))
    cold_solve_s = time.perf_counter() - t1
    problem.transcription("full", "warm")
    t2 = time.perf_counter()
    warm = problem.solve(LapConditions(power_limit_kw=200.0, energy_cap_kwh=1.4), warm_start=cold)
    resolve_s = time.perf_counter() - t2
    out = {
        "track": args.track, "car": args.car,
        "n_intervals": mesh.intervals, "degree": mesh.degree, "n_variables": cold.stats.n_variables,
        "iterations": cold.stats.iterations, "build_s": round(build_s, 2),
        "solve_s": round(build_s + cold_solve_s, 2), "cold_solve_only_s": round(cold_solve_s, 2),
        "resolve_s": round(resolve_s, 2), "resolve_iterations": warm.stats.iterations,
        "lap_time_s": round(float(cold.channels["t"][-1]), 3),
        "energy_kwh": round(float(cold.channels["energy_j"][-1]) / 3.6e6, 4),
        "lap_time_1p4_s": round(float(warm.channels["t"][-1]), 3),
        "status": cold.stats.status, "status_warm": warm.stats.status,
        "time_in_functions_s": round(cold.stats.time_in_functions_s, 2),
        "time_in_solver_s": round(cold.stats.time_in_solver_s, 2),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
