"""Write the synthetic logged laps of studies/calibration/synthetic_speed_trace.toml: laps of a car with known
changed parameters (the truth a calibration must recover), sampled as a logger would.

    .venv/bin/python tools/synthetic_speed_trace.py                      # default mesh, test_circuit, gen2
    .venv/bin/python tools/synthetic_speed_trace.py --intervals 30 --out-dir /tmp/logs

The truth: gen2 with mu_scale x0.92 (the friction peaks 8 % lower), C_l A +30 % and C_d A +5 % (issue 24).
One optimal lap per power mode (race, qualifying) at these values, on the calibration's circuit and mesh,
each sampled at 10 Hz in time with 0.3 m/s of speed noise and 1 m of GPS noise on x and y (seed 1 for the
race lap, 2 for the qualifying one: the files are the same on every run of the same solve) and written as
MoTeC i2 exports a CSV (``fe_strategy.study.calibration.synthetic_log``).  The car's own lap is solved
first (cold); each truth lap is then reached by continuation from the car's own lap of that power mode, the
parameters moved to the truth in four equal steps, each solve warm from the last (``continued_lap``: the lap
NLP has more than one local optimum near a braking point, and a calibration walks from the car's values in
small warm steps, so the truth it can recover is the lap such a walk reaches; docs/logged-laps.md).
Prints the truth and each lap's time: the calibration files' lap-time observations are those.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from fe_strategy.data.cars import load_car
from fe_strategy.data.track import load_track
from fe_strategy.model.parameters import base_values
from fe_strategy.ocp.conditions import LapConditions
from fe_strategy.ocp.mesh import Mesh
from fe_strategy.ocp.problem import LapProblem
from fe_strategy.study.calibration.synthetic_log import continued_lap, sample_lap, write_motec_csv

ROOT = Path(__file__).resolve().parents[1]
# The truth, as factors on the car's values (issue 24: friction x0.92, downforce +30 %, drag +5 %).
TRUTH_FACTORS = {"mu_scale": 0.92, "lift_area_m2": 1.30, "drag_area_m2": 1.05}
SEEDS = {"race": 1, "qualifying": 2}


def truth_values(car) -> dict[str, float]:
    base = base_values(car)
    return {name: factor * base[name] for name, factor in TRUTH_FACTORS.items()}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--track", default="test_circuit")
    ap.add_argument("--car", default="gen2")
    ap.add_argument("--intervals", type=int, default=Mesh().intervals)
    ap.add_argument("--out-dir", default=str(ROOT / "studies" / "examples"))
    args = ap.parse_args(argv)

    track, car = load_track(args.track), load_car(args.car)
    truth = truth_values(car)
    base = {name: base_values(car)[name] for name in truth}
    problem = LapProblem(track, car, Mesh(intervals=args.intervals))
    t0 = time.perf_counter()
    own = problem.solve(LapConditions(power_mode="race"))
    print(f"{car.name} on {track.name}, mesh {args.intervals}: its own race lap {own.lap_time_s:.4f} s "
          f"({own.stats.status}, {time.perf_counter() - t0:.0f} s, cold)")
    print("truth: " + ", ".join(f"{k} = {v:.6g}" for k, v in truth.items()))
    for mode, seed in SEEDS.items():
        t0 = time.perf_counter()
        start = own if mode == "race" else problem.solve(LapConditions(power_mode=mode), warm_start=own)
        print(f"{mode}: the car's own lap {start.lap_time_s:.4f} s")
        try:
            lap = continued_lap(problem, mode, start, base, truth)
        except RuntimeError as exc:
            raise SystemExit(str(exc)) from None
        path = Path(args.out_dir) / f"synthetic_speed_trace_{mode}.csv"
        note = (f"fe-strategy synthetic: {car.name} with " + ", ".join(f"{k} {v:.4g}" for k, v in truth.items())
                + f", {mode}, {track.name} mesh {args.intervals}; 10 Hz, speed noise 0.3 m/s, GPS noise 1 m, seed "
                f"{seed}")
        write_motec_csv(path, sample_lap(lap, track, seed=seed), venue=track.name, vehicle=car.name, comment=note)
        print(f"{mode}: the truth's lap {lap.lap_time_s:.4f} s, energy {lap.energy_kwh:.4f} kWh "
              f"({time.perf_counter() - t0:.0f} s) -> {path}")


if __name__ == "__main__":
    main()
