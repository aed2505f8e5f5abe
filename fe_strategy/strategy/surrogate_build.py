"""Building the lap surrogate (``fe-strategy surrogate build``): solve the lap grid, integrate, fit, store.

    result = build_surrogate("studies/race/marrakesh_2020.toml")  # results/marrakesh_2020_surrogate.h5

The steps (``fe_strategy.strategy.surrogate`` describes the method):

1. ``_uncapped_cases``: one lap per power mode and energy cap (and one with no cap), solved by the study runner
   into the surrogate file (resumable: solved laps are reused, so a rebuild only refits);
2. ``_integrate_laps``: the battery model integrated along every solved lap for each (SOC0, T0) of the grid;
3. ``_capped_cases``: full OCPs with a delta-T cap where the predicted rise exceeds a cap;
4. ``_fit_uncapped`` and ``_fit_capped``: the fits per mode, stored with their points under ``/surrogate``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fe_strategy.errors import UserError
from fe_strategy.strategy.battery_integrator import BatteryIntegrator
from fe_strategy.strategy.surrogate import (
    Surrogate,
    default_surrogate_path,
    fit_mode,
    store_surrogate,
    surrogate_fingerprint,
)
from fe_strategy.strategy.surrogate_fit import TensorPoly

__all__ = ["BuildResult", "build_surrogate"]

#: Two uncapped solves whose energies differ by less than this are one point of the energy fit, kWh.
SAME_POINT_KWH = 1e-4
#: Fewest delta-T-capped solves of a mode for which the capped models are fitted.
MIN_CAPPED_POINTS = 8


@dataclass
class BuildResult:
    """The built surrogate, its file, and how many laps were solved, reused, failed and delta-T-capped."""

    surrogate: Surrogate
    path: Path
    solved: int
    reused: int
    failed: list[tuple[str, str]]
    capped_cases: int


@dataclass
class _LapPoints:
    """The solved uncapped laps of one power mode, with the battery integrated along each."""

    cap_kwh: list[float]                 # the energy cap (inf: none)
    energy_kwh: list[float]              # the energy the lap used
    lap_time_s: list[float]
    delta_t_k: list[np.ndarray]          # (SOC0, T0) grid of the temperature rise
    delta_soc: list[np.ndarray]          # and of the SOC drop
    case_id: list[str]


def _value_id(v: float) -> str:
    """A number as it appears in a case id."""
    return f"{float(v):.10g}"


def _study(spec, race_path: Path | None, cases: list[dict], mesh_intervals: int | None):
    """A study of ``cases`` on the race's track and car, on the surrogate's mesh (or ``mesh_intervals``)."""
    from fe_strategy.study.spec import parse_study, resolve_study

    data: dict[str, Any] = {"name": f"{spec.name}_surrogate", "track": spec.track, "car": spec.car, "cases": cases}
    k = mesh_intervals or spec.surrogate.mesh_intervals
    study = resolve_study(parse_study(data, race_path or "<race>"), race_path, None)
    if k is not None:
        from fe_strategy.ocp.mesh import Mesh

        study.mesh = Mesh(intervals=k, degree=study.mesh.degree)
        study.mesh_intervals_override = k
    return study


def _power_kw(spec, car, mode: str) -> float:
    """The RESS power limit of a mode: the race file's attack power, else the car's, kW."""
    if mode == "attack" and spec.attack is not None and spec.attack.power_kw is not None:
        return float(spec.attack.power_kw)
    return float(car.power_limit_kw(mode))


def _uncapped_cases(spec, car, base: dict) -> list[dict]:
    """Step 1: a lap per power mode and energy cap, no thermal cap (and one lap with no energy cap per mode)."""
    cases = []
    for mode in spec.surrogate.modes:
        power = _power_kw(spec, car, mode)
        for cap in [None, *sorted(spec.surrogate.energy_caps_kwh, reverse=True)]:
            case_id = f"{mode}_e{'none' if cap is None else _value_id(cap)}"
            cases.append({"id": case_id, "power_limit_kw": power,
                          "energy_cap_kwh": "none" if cap is None else float(cap), **base})
    return cases


def _integrate_laps(spec, run, out: Path, battery: BatteryIntegrator, soc_grid: np.ndarray,
                    t_grid: np.ndarray) -> tuple[dict[str, _LapPoints], list[float]]:
    """Step 2: per mode, the solved laps with the battery integrated along each for every (SOC0, T0) of the grid;
    and, per lap, the integration's temperature rise from the lap's own start minus the OCP's (a consistency
    check, K)."""
    from fe_strategy.study import store as results

    soc_mesh, t_mesh = np.meshgrid(soc_grid, t_grid, indexing="ij")
    soc_ref, t_ref = spec.race.soc_start, spec.t_batt_start_c
    per_mode: dict[str, _LapPoints] = {}
    consistency = []
    for mode in spec.surrogate.modes:
        points = _LapPoints([], [], [], [], [], [])
        for summary in run.summaries:
            if not summary.ok or not summary.case_id.startswith(f"{mode}_e"):
                continue
            solution = results.load_solution(out, summary.case_id)
            channels = solution.channels
            trace = (channels["t"], channels["power_ress"], channels["u"])
            delta_t, delta_soc = battery.integrate(*trace, soc_mesh, t_mesh)
            own_delta_t, _ = battery.integrate(*trace, np.array(soc_ref), np.array(t_ref))
            consistency.append(float(own_delta_t) - float(solution.delta_t_k))
            cap = summary.spec.get("energy_cap_kwh")
            points.cap_kwh.append(math.inf if cap is None else float(cap))
            points.energy_kwh.append(float(summary.energy_kwh))
            points.lap_time_s.append(float(summary.lap_time_s))
            points.delta_t_k.append(delta_t)
            points.delta_soc.append(delta_soc)
            points.case_id.append(summary.case_id)
        per_mode[mode] = points
    return per_mode, consistency


def _capped_cases(spec, car, per_mode: dict[str, _LapPoints], soc_grid: np.ndarray, t_grid: np.ndarray,
                  race_path: Path) -> list[dict]:
    """Step 3: a delta-T-capped lap at every (energy cap, SOC0, T0) where the predicted rise exceeds a cap."""
    grid_spec = spec.surrogate
    cases = []
    for mode, points in per_mode.items():
        power = _power_kw(spec, car, mode)
        for i, cap in enumerate(points.cap_kwh):
            if not math.isfinite(cap):
                continue
            for dt_cap in sorted(grid_spec.delta_t_caps_k):
                for a, b in zip(*np.nonzero(points.delta_t_k[i] > dt_cap), strict=True):
                    cases.append({"id": f"{mode}_e{_value_id(cap)}_dt{_value_id(dt_cap)}_soc{_value_id(soc_grid[a])}"
                                        f"_tb{_value_id(t_grid[b])}", "power_limit_kw": power,
                                  "energy_cap_kwh": cap, "delta_t_cap_k": float(dt_cap),
                                  "t_ambient_c": spec.race.t_ambient_c, "soc0": float(soc_grid[a]),
                                  "t_batt0_c": float(t_grid[b])})
    if len(cases) > grid_spec.max_capped_solves:
        raise UserError(f"{race_path}: surrogate: the predicted temperature rise exceeds the delta-T caps at "
                        f"{len(cases)} grid points, more than max_capped_solves = {grid_spec.max_capped_solves}; "
                        "raise it, or use fewer / higher delta_t_caps_k")
    return cases


def _fit_uncapped(spec, per_mode: dict[str, _LapPoints], soc_grid, t_grid, battery: BatteryIntegrator, out: Path,
                  failed: list) -> tuple[dict, dict]:
    """Step 4: the four models of each mode from its uncapped laps (non-binding caps are the uncapped lap: one
    point), and the points they were fitted on."""
    models: dict[str, dict[str, TensorPoly]] = {}
    point_data: dict[str, dict[str, np.ndarray]] = {}
    for mode, points in per_mode.items():
        if len(points.energy_kwh) < 2:
            raise UserError(f"{out}: surrogate: fewer than two solved laps in {mode} mode "
                            f"({', '.join(f'{c} {w}' for c, w in failed[:3]) or 'none solved'}); cannot fit")
        order = np.argsort(points.energy_kwh)
        keep: list[int] = []
        for i in order:
            if keep and abs(points.energy_kwh[i] - points.energy_kwh[keep[-1]]) < SAME_POINT_KWH:
                continue
            keep.append(int(i))
        if len(keep) < 2:
            raise UserError(f"{out}: surrogate: the {mode}-mode laps all use the same energy; give lower energy caps")
        e = np.array([points.energy_kwh[i] for i in keep])
        lap_time = [points.lap_time_s[i] for i in keep]
        delta_t = np.array([points.delta_t_k[i] for i in keep])
        delta_soc = np.array([points.delta_soc[i] for i in keep])
        models[mode] = fit_mode(mode, e, lap_time, e, soc_grid, t_grid, delta_t, delta_soc,
                                spec.surrogate.degree_energy, battery)
        point_data[mode] = {"energy_kwh": e, "lap_time_s": np.array(lap_time), "delta_t_k": delta_t,
                            "delta_soc": delta_soc}
    return models, point_data


def _fit_capped(run, modes, models: dict, point_data: dict) -> int:
    """Step 4, capped laps: lap time and energy against (E_cap, dT_cap, SOC0, T0) where there are enough of them;
    returns the number of capped solves used."""
    n_capped = 0
    for mode in modes:
        rows = [summary for summary in run.summaries if summary.ok and summary.case_id.startswith(f"{mode}_e")]
        if not rows:
            continue
        x = np.array([[row.spec["energy_cap_kwh"], row.spec["delta_t_cap_k"], row.spec["soc0"], row.spec["t_batt0_c"]]
                      for row in rows], dtype=float)
        n_capped += len(rows)
        inputs = ("energy_cap_kwh", "delta_t_cap_k", "soc0", "t_batt0_c")
        if len(rows) >= MIN_CAPPED_POINTS:
            models[mode]["capped.lap_time_s"] = TensorPoly.fit(f"{mode}.capped.lap_time_s", inputs, x,
                                                               [row.lap_time_s for row in rows], (2, 1, 1, 1))
            models[mode]["capped.energy_kwh"] = TensorPoly.fit(f"{mode}.capped.energy_kwh", inputs, x,
                                                               [row.energy_kwh for row in rows], (2, 1, 1, 1))
        point_data[mode]["capped_x"] = x
        point_data[mode]["capped_lap_time_s"] = np.array([row.lap_time_s for row in rows])
    return n_capped


def _meta(spec, car, study, modes, consistency: list[float], n_capped: int, failed: list, fingerprint: str,
          coarse: bool) -> dict:
    """What the surrogate was built from, stored with it; ``fingerprint``: the race file's (a coarse build's too,
    so that ``race`` accepts it), ``coarse``: the coarse grid it was built on instead."""
    track = study.track
    grid = spec.surrogate
    return {"race": spec.name, "fingerprint": fingerprint, "car": car.name, "car_hash":
            car.content_hash(), "track": track.name, "lap_length_m": float(track.length_m),
            "t_ambient_c": spec.race.t_ambient_c, "mesh_intervals": study.mesh.intervals,
            "mesh_degree": study.mesh.degree, "power_kw": {m: _power_kw(spec, car, m) for m in modes},
            "battery_consistency_max_k": float(np.max(np.abs(consistency))) if consistency else None,
            "built_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "capped_solves": n_capped,
            "failed": [list(f) for f in failed],
            "coarse": {"energy_caps_kwh": grid.energy_caps_kwh, "soc0": grid.soc0, "t_batt0_c": grid.t_batt0_c,
                       "mesh_intervals": study.mesh.intervals} if coarse else None}


def build_surrogate(race_path: str | Path, out: str | Path | None = None, *, workers: int = 1,
                    scheduler: str | None = None, mesh_intervals: int | None = None, problem_factory=None,
                    reporter=None, backend=None, force: bool = False, coarse: bool = False) -> BuildResult:
    """Solve the lap grid (resumable), integrate the battery along it, fit, store under /surrogate.

    ``coarse``: on the race file's coarse grid (``SurrogateSpec.coarse``: fewer energy caps, SOC and temperature
    points, a coarser mesh unless ``mesh_intervals`` is given), by default into results/<race>_surrogate_coarse.h5;
    for tests and quick looks.
    """
    from fe_strategy.strategy.race_spec import load_race
    from fe_strategy.study import store as results
    from fe_strategy.study.runner import run_study

    race_path = Path(race_path)
    spec = load_race(race_path)
    fingerprint = surrogate_fingerprint(spec)
    out = Path(out) if out is not None else default_surrogate_path(spec, mesh_intervals, coarse)
    if coarse:
        spec = spec.model_copy(update={"surrogate": spec.surrogate.coarse()})
    grid_spec = spec.surrogate
    results.check_results_file(out, must_exist=False)
    owned = None
    if scheduler is not None and backend is None:
        from fe_strategy.study.parallel import DaskBackend

        backend = owned = DaskBackend(scheduler)
        backend.connect()
        workers = backend.workers
    elif backend is None and workers > 1:
        from fe_strategy.study.parallel import ProcessBackend

        # One pool for both grids: its workers keep the NLPs the uncapped laps built for the capped ones.
        backend = owned = ProcessBackend(workers)
    t_amb = spec.race.t_ambient_c
    base = {"t_ambient_c": t_amb, "soc0": spec.race.soc_start, "t_batt0_c": spec.t_batt_start_c}
    run_options = {"force": force, "workers": workers, "problem_factory": problem_factory, "reporter": reporter,
                   "backend": backend}
    car = _study(spec, race_path, [{"id": "probe", **base}], mesh_intervals).cases[0].car
    try:
        study1 = _study(spec, race_path, _uncapped_cases(spec, car, base), mesh_intervals)
        run1 = run_study(study1, out, **run_options)
        battery = BatteryIntegrator(car, t_amb)
        soc_grid = np.asarray(sorted(grid_spec.soc0), float)
        t_grid = np.asarray(sorted(grid_spec.t_batt0_c), float)
        failed = [(row.case_id, f"{row.status}: {row.message}") for row in run1.summaries if not row.ok]
        per_mode, consistency = _integrate_laps(spec, run1, out, battery, soc_grid, t_grid)
        cases2 = _capped_cases(spec, car, per_mode, soc_grid, t_grid, race_path)
        run2 = None
        if cases2:
            run2 = run_study(_study(spec, race_path, cases2, mesh_intervals), out, **run_options)
            failed += [(row.case_id, f"{row.status}: {row.message}") for row in run2.summaries if not row.ok]
    finally:
        if owned is not None:
            owned.close()

    models, point_data = _fit_uncapped(spec, per_mode, soc_grid, t_grid, battery, out, failed)
    n_capped = _fit_capped(run2, per_mode, models, point_data) if run2 is not None else 0
    meta = _meta(spec, car, study1, per_mode, consistency, n_capped, failed, fingerprint, coarse)
    sur = Surrogate(models, meta, str(out))
    store_surrogate(out, sur, point_data)
    return BuildResult(sur, out, len(run1.solved) + (len(run2.solved) if run2 else 0),
                       len(run1.reused) + (len(run2.reused) if run2 else 0), failed, n_capped)
