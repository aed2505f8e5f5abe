"""Benchmark of `fe-strategy sweep energy`: a 10-point energy sweep, serial and with 2 worker processes.

    python benchmarks/sweep.py                      # Marrakesh, Gen2, 200 kW, caps 1.2..2.1, default mesh
    python benchmarks/sweep.py --track test_circuit --intervals 40 --caps 0.8,0.9,1.0   # a quick smoke run
    make bench-sweep

Prints one JSON object: per run (workers 1, then 2) the total wall time and, per point, the wall time
between its start and finish events, the solver's own time, iterations, warm start and final lap time
(after the boundary polish); the polish re-solves with their times and verdicts; then the
targets of issue 6 (every warm-started point under 15 s, the whole sweep under 3 minutes on 2 cores)
and whether each run met them.  Every run solves from scratch into its own temporary file (nothing is
reused), with the real LapProblem; the compiled NLP functions are cached on disk, so run it twice
when the first run has to compile them.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")  # as the Makefile: MUMPS is faster single-threaded on 2 cores

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from fe_strategy.errors import UserError  # noqa: E402
from fe_strategy.strategy.curve_store import fit_sweep  # noqa: E402
from fe_strategy.study.runner import Reporter  # noqa: E402
from fe_strategy.study.sweep import build_sweep, parse_values, run_sweep, value_range  # noqa: E402

WARM_POINT_TARGET_S = 15.0
SWEEP_TARGET_S = 180.0
STUDY = """\
name = "bench_sweep"
track = "{track}"
car = "{car}"
{mesh}
[defaults]
power_mode = "{power_mode}"
t_ambient_c = 25.0
soc0 = 1.0
"""


class Timer(Reporter):
    """Wall time of every point, from its start event to its finish event."""

    def __init__(self):
        self.started: dict[str, float] = {}
        self.points: list[dict] = []
        self.polish: list[dict] = []

    def resolve_started(self, case_id, warm_start_from, kind) -> None:
        self.started[case_id] = time.perf_counter()
        self.polish.append({"case_id": case_id, "from": warm_start_from, "kind": kind})

    def case_resolved(self, case_id, lap_time_s, previous_lap_time_s, improved, kind, warm_start_from) -> None:
        entry = next(p for p in reversed(self.polish) if p["case_id"] == case_id)
        entry.update(wall_s=round(time.perf_counter() - self.started[case_id], 3),
                     lap_time_s=None if lap_time_s is None else round(lap_time_s, 4),
                     stored_lap_time_s=round(previous_lap_time_s, 4), replaced=improved)

    def case_started(self, case_id, warm_start_from) -> None:
        self.started[case_id] = time.perf_counter()

    def case_finished(self, summary) -> None:
        t0 = self.started.get(summary.case_id)
        self.points.append({
            "case_id": summary.case_id, "cap_kwh": summary.spec.get("energy_cap_kwh"), "status": summary.status,
            "wall_s": None if t0 is None else round(time.perf_counter() - t0, 3),
            "solve_s": round(summary.solve_time_s, 3), "iterations": summary.iterations,
            "warm_start_from": summary.warm_start_from or None,
            "lap_time_s": summary.lap_time_s if summary.ok else None,
            "energy_kwh": summary.energy_kwh if summary.ok else None})


def run_once(study_path: Path, caps, intervals, workers: int, folder: Path) -> dict:
    sweep = build_sweep(study_path, "energy", values=caps, mesh_intervals=intervals)
    timer = Timer()
    out = folder / f"sweep_w{workers}.h5"
    t0 = time.perf_counter()
    result = fit_sweep(run_sweep(sweep, out, force=True, workers=workers, reporter=timer))
    total = time.perf_counter() - t0
    final = {cid: s.lap_time_s for cid, s in result.summaries.items() if s.ok}
    for p in timer.points:
        p["final_lap_time_s"] = final.get(p["case_id"])
    warm = [p["solve_s"] for p in timer.points if p["warm_start_from"]]
    cold = [p["solve_s"] for p in timer.points if not p["warm_start_from"]]
    mesh = sweep.study.mesh
    return {
        "workers": workers, "mesh": f"{mesh.intervals} x {mesh.degree}", "total_s": round(total, 2),
        "points": timer.points, "cold_solve_s": cold,
        "warm_solve_mean_s": round(statistics.fmean(warm), 3) if warm else None,
        "warm_solve_max_s": max(warm) if warm else None,
        "polish": timer.polish, "polished": result.run.polished,
        "failed": [s.case_id for s in result.failed],
        "fit": result.fit.curve.format() if result.fit is not None else None,
        "fit_error": result.fit_error,
        "meets_targets": bool(warm) and max(warm) < WARM_POINT_TARGET_S and total < SWEEP_TARGET_S
        and not result.failed,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--track", default="marrakesh")
    ap.add_argument("--car", default="gen2")
    ap.add_argument("--power-mode", default="race", help="race: 200 kW for the gen2 car")
    ap.add_argument("--intervals", type=int, default=None, help="mesh intervals (default: the OCP's default mesh)")
    ap.add_argument("--caps", default=None, help="energy caps, kWh (default 1.2,1.3,...,2.1: 10 points)")
    ap.add_argument("--workers", default="1,2", help="runs to time, by number of worker processes")
    ap.add_argument("--keep", type=Path, default=None, help="keep the results files in this folder")
    args = ap.parse_args(argv)
    try:
        caps = parse_values(args.caps, "--caps") if args.caps else value_range("1.2", "2.1", "0.1")
        workers = [int(w) for w in args.workers.split(",")]
        with tempfile.TemporaryDirectory(prefix="fe-bench-sweep-") as tmp:
            folder = args.keep or Path(tmp)
            folder.mkdir(parents=True, exist_ok=True)
            study = folder / "bench_sweep.toml"
            mesh = "" if args.intervals is None else f"[mesh]\nintervals = {args.intervals}\n"
            study.write_text(STUDY.format(track=args.track, car=args.car, mesh=mesh, power_mode=args.power_mode))
            runs = [run_once(study, caps, args.intervals, w, folder) for w in workers]
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    report = {
        "benchmark": "energy sweep", "track": args.track, "car": args.car, "power_mode": args.power_mode,
        "caps_kwh": caps, "n_points": len(caps), "cpus": os.cpu_count(), "python": platform.python_version(),
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "targets": {"warm_point_s": WARM_POINT_TARGET_S, "sweep_total_s": SWEEP_TARGET_S},
        "runs": runs,
    }
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
