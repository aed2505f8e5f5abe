"""Re-integration check of the default-mesh Marrakesh lap (issue 16, item 2).

Solves the Gen2 lap on Marrakesh at the default mesh (``Mesh()``), 200 kW and 1.6 kWh, then
re-integrates the collocated lap interval by interval with scipy's Radau
(``fe_strategy.ocp.verify.integrate_intervals``: restarted at each interval's first node from the
collocated state, inputs from the collocation polynomial, loads re-solved from eq. 37-40) and reports,
per dynamic state, the distribution over the intervals of the end-of-interval error in the NLP's
scaled units (u in 50 m/s, n in 5 m, a wheel speed in 50 m/s / R, dT in 1 K, energy in 5 MJ, ...):
max, 95th percentile and median.  Prints a markdown table (the one in docs/testing.md) and, with
``--json FILE``, writes every number.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/verify_marrakesh.py [--intervals K] [--json out.json]

Takes a minute or two after the NLP is compiled (the first run on a machine compiles it too).
"""

from __future__ import annotations

import argparse
import datetime
import json
import time

import numpy as np


def error_table(checks: list[dict], scales: dict[str, float]) -> list[dict]:
    """Per state: max, 95th percentile and median of the end-of-interval errors (scaled units), the
    interval of the max and the state's scale (its unit's nominal value)."""
    states = list(checks[0]["errors"])
    rows = []
    for name in states:
        err = np.array([c["errors"][name] for c in checks])
        worst = int(np.argmax(err))
        rows.append({"state": name, "max": float(err.max()), "p95": float(np.percentile(err, 95)),
                     "median": float(np.median(err)), "worst_interval": int(checks[worst]["interval"]),
                     "worst_s_m": float(checks[worst]["s_start_m"]), "scale": float(scales[name])})
    return rows


def markdown(rows: list[dict], units: dict[str, str]) -> str:
    lines = ["| state | scale (1 unit) | max | 95th pct | median | worst interval (s start) |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| `{r['state']}` | {r['scale']:.4g} {units[r['state']]} | {r['max']:.2e} | {r['p95']:.2e} | "
                     f"{r['median']:.2e} | {r['worst_interval']} ({r['worst_s_m']:.0f} m) |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--track", default="marrakesh")
    ap.add_argument("--car", default="gen2")
    ap.add_argument("--intervals", type=int, default=None, help="mesh intervals (default: the Mesh default)")
    ap.add_argument("--power-kw", type=float, default=200.0)
    ap.add_argument("--energy-kwh", type=float, default=1.6)
    ap.add_argument("--json", default=None, help="write the numbers to this file")
    args = ap.parse_args()

    from fe_strategy.data.cars import load_car
    from fe_strategy.data.track import load_track
    from fe_strategy.ocp import variables
    from fe_strategy.ocp.conditions import LapConditions
    from fe_strategy.ocp.mesh import Mesh
    from fe_strategy.ocp.problem import LapProblem
    from fe_strategy.ocp.verify import integrate_intervals

    car = load_car(args.car)
    mesh = Mesh() if args.intervals is None else Mesh(intervals=args.intervals)
    t0 = time.perf_counter()
    problem = LapProblem(load_track(args.track), car, mesh)
    sol = problem.solve(LapConditions(power_limit_kw=args.power_kw, energy_cap_kwh=args.energy_kwh))
    solve_s = time.perf_counter() - t0
    if not sol.stats.ok:
        raise SystemExit(f"the lap did not solve: {sol.stats.status} ({sol.stats.message})")
    t1 = time.perf_counter()
    checks = integrate_intervals(problem, sol, list(range(problem.grid.n_intervals)))
    verify_s = time.perf_counter() - t1
    states = list(checks[0]["errors"])
    scales = dict(zip(states, variables.scale_vector(car, tuple(states)), strict=True))
    units = {n: variables.BY_NAME[n].unit for n in states}
    rows = error_table(checks, scales)
    head = {
        "date": datetime.date.today().isoformat(), "track": args.track, "car": args.car,
        "n_intervals": problem.grid.n_intervals, "degree": mesh.degree,
        "power_limit_kw": args.power_kw, "energy_cap_kwh": args.energy_kwh, "status": sol.stats.status,
        "lap_time_s": round(sol.lap_time_s, 3), "energy_kwh": round(sol.energy_kwh, 4),
        "solve_s": round(solve_s, 1), "verify_s": round(verify_s, 1),
        "integrations_failed": int(sum(not c["success"] for c in checks)),
    }
    print(json.dumps(head))
    print(markdown(rows, units))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({**head, "states": rows, "intervals": checks}, fh, indent=1)


if __name__ == "__main__":
    main()
