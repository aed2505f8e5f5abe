"""What the lap-time sensitivities cost (issue 14): Marrakesh, Gen2, 200 kW, 1.6 kWh, default mesh.

A cold solve, a warm re-solve at 1.4 kWh, then the sensitivities of the warm lap evaluated again from its
multipliers: the first evaluation builds the gradient function (once per NLP), the later ones are what each
solve pays.  One line of JSON: the times and their share of the warm re-solve.

    python benchmarks/sensitivity.py [--intervals K]
"""

from __future__ import annotations

import argparse
import json
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--intervals", type=int, default=None)
    args = ap.parse_args()
    from fe_strategy.data.cars import load_car
    from fe_strategy.data.track import load_track
    from fe_strategy.ocp.conditions import LapConditions
    from fe_strategy.ocp.mesh import Mesh
    from fe_strategy.ocp.problem import LapProblem
    from fe_strategy.ocp.sensitivity import lap_time_sensitivities

    mesh = Mesh() if args.intervals is None else Mesh(intervals=args.intervals)
    problem = LapProblem(load_track("marrakesh"), load_car("gen2"), mesh)
    cold = problem.solve(LapConditions(power_mode="race", energy_cap_kwh=1.6))
    cond = LapConditions(power_mode="race", energy_cap_kwh=1.4).resolve(problem.car)
    t0 = time.perf_counter()
    warm = problem.solve(cond, warm_start=cold)
    warm_s = time.perf_counter() - t0
    tr = problem.transcription("full", "warm")
    repeats = 10
    t1 = time.perf_counter()
    for _ in range(repeats):
        lap_time_sensitivities(tr, cond, warm.primal, *warm.duals)
    each_s = (time.perf_counter() - t1) / repeats
    print(json.dumps({"n_intervals": mesh.intervals, "warm_status": warm.stats.status, "warm_solve_s": round(warm_s, 3),
                      "sensitivities_s": round(each_s, 4), "share_of_warm_solve": round(each_s / warm_s, 5),
                      "energy_cap_s_per_kwh": round(warm.sensitivity["energy_cap_kwh"], 4)}))


if __name__ == "__main__":
    main()
