"""How a lap is solved: the presolve, the cold homotopy, the warm start and their fallbacks.

- Presolve: bounds that need no solve prove some conditions infeasible (``provably_infeasible``).
- Cold: the same car with quasi-static wheels from a quasi-steady guess, then the 7-DOF car from that
  solution with wheel spins rebuilt from its slips (a simpler model only as a start, never the answer).
- Warm: a primal-dual start from a solution of the same mesh at the warm overlap weight; a lap that
  overlaps the pedals is re-solved from itself at the full weight; a solution of another mesh is a
  primal start.  A warm start that fails falls back to the cold homotopy.
- Every converged lap that still overlaps the pedals is re-solved at ten times the weight, and
  reported failed if the overlap remains (eq. 32-33 forbid it).
"""

from __future__ import annotations

import time
from dataclasses import asdict

import numpy as np

from fe_strategy.model.powertrain import motor_wheel_speed_limit_rads
from fe_strategy.ocp import mesh_transfer, variables
from fe_strategy.ocp.conditions import KWH_J, LapConditions
from fe_strategy.ocp.guess import quasi_static_guess
from fe_strategy.ocp.ipopt import USER_STOP, converged, status_of
from fe_strategy.ocp.sensitivity import lap_time_sensitivities
from fe_strategy.ocp.solution import LapSolution, SolveStage, SolveStats, Stage
from fe_strategy.ocp.solution_builder import build_solution, node_outputs
from fe_strategy.ocp.transcription import OVERLAP_PENALTY, Transcription

# The top speed bound of the presolve allows this much wheel slip over the motor's speed limit.
TOP_SPEED_SLIP = 1.2


def solve(problem, conditions: LapConditions, warm_start: LapSolution | None = None, *,
          cold_fallback: bool = True, any_power_limit: bool = False) -> LapSolution:
    """Solve the lap for ``conditions`` (resolved); see the module docstring for the policy.
    ``any_power_limit``: warm-start from a solution of another power limit too (one that is feasible
    here, e.g. of a lower limit)."""
    stages: list[SolveStage] = []
    t_start = time.perf_counter()
    reason = provably_infeasible(problem, conditions)
    if reason is not None:
        return _no_result(problem, conditions, "infeasible", "Not_Solved", reason, stages, t_start)
    result = None
    usable = warm_start is not None and warm_start.stats.ok
    if usable and (any_power_limit or _same_power_limit(warm_start, conditions)):
        result = _warm(problem, conditions, warm_start, stages)
    if result is None and not cold_fallback:
        message = ("the warm start was declined (another power limit)" if not stages else
                   f"the warm start ended with {stages[-1].ipopt_status}"
                   + (f" ({stages[-1].rejected})" if stages[-1].rejected else ""))
        return _no_result(problem, conditions, "failed", stages[-1].ipopt_status if stages else "Not_Solved",
                          message, stages, t_start)
    starts: list[dict] = []
    if result is None:
        result = _cold(problem, conditions, stages, starts)
    tr, xopt, duals, final = result
    if tr.variant == "full" and converged(final.ipopt_status) and not tr.overlap_free(xopt):
        xopt, final, duals = _without_overlap(problem, conditions, xopt, stages, final.start)
        tr = problem.transcription("full")
    status, message = status_of(final.ipopt_status)
    if status in ("optimal", "acceptable") and tr.variant == "full" and not tr.overlap_free(xopt):
        status, message = "failed", ("IPOPT converged to a local optimum with pedal overlap (drive and brake "
                                     "torque together), which eq. 32-33 forbid")
    stats = _stats(status, final.ipopt_status, message, stages, t_start, tr)
    stats.starts = starts
    solved = status in ("optimal", "acceptable") and tr.variant == "full"
    sensitivity = lap_time_sensitivities(tr, conditions, xopt, *duals) if solved else {}
    return build_solution(problem, tr, xopt, duals, conditions, stats, sensitivity)


def _without_overlap(problem, conditions: LapConditions, xopt, stages: list[SolveStage], start: str):
    """A local optimum that overlaps the pedals, re-solved from itself with a ten times larger penalty."""
    tr = problem.transcription("full")
    xopt, record, duals = tr.run(conditions, xopt, Stage.OVERLAP_PENALTY, warm=False,
                                 overlap_penalty=10.0 * OVERLAP_PENALTY)
    record.start = start
    stages.append(record)
    return xopt, record, duals


def _stats(status: str, ipopt_status: str, message: str, stages: list[SolveStage], t_start: float,
           tr: Transcription | None = None) -> SolveStats:
    """Solve statistics summed over the stages run since ``t_start`` (sizes from ``tr``, 0 without an NLP)."""
    return SolveStats(status=status, ipopt_status=ipopt_status, message=message,
                      iterations=sum(st.iterations for st in stages), solve_time_s=time.perf_counter() - t_start,
                      time_in_functions_s=sum(st.functions_s for st in stages),
                      time_in_solver_s=sum(st.solver_s for st in stages),
                      n_variables=tr.n_x if tr is not None else 0, n_constraints=tr.n_g if tr is not None else 0,
                      stages=stages)


def _final(record: SolveStage) -> bool:
    """A stage to return as it is: converged, or interrupted by the user (no fallback then)."""
    return record.ipopt_status == USER_STOP or converged(record.ipopt_status)


def _no_result(problem, conditions: LapConditions, status: str, ipopt_status: str, message: str,
               stages: list[SolveStage], t_start: float) -> LapSolution:
    """A solve that ends without a trajectory (presolve infeasible, or a declined or failed warm start
    without the cold fallback): its statistics and no channels."""
    return LapSolution(stats=_stats(status, ipopt_status, message, stages, t_start), channels={},
                       conditions=asdict(conditions), quadrature_weights_m=problem.grid.quadrature_weights_m)


def provably_infeasible(problem, cond: LapConditions) -> str | None:
    """Why ``cond`` cannot be met, when bounds that need no solve prove it; None otherwise.

    IPOPT wanders for thousands of iterations on a grossly infeasible lap before it gives up, so two
    certain bounds are checked first.  Both use a lower bound on the car's path length,
    ds_path >= (1 - w |C|) ds with w the larger half-width (the car cannot cut a corner by more).
    - Energy: on a closed lap the kinetic energy returns to its start, so the net RESS energy is at
      least the rolling-resistance and drag work at the lowest speed the problem allows.
    - Time: no lap is shorter than the path length over the top speed the motor speed limit allows
      (with 20 % wheel slip), or over a phase's speed cap in that phase.
    """
    car = cond.car(problem.car)
    body, aero = car.body, car.aero
    w = np.maximum(problem.w_left_nodes, problem.w_right_nodes) + max(cond.width_offset_m, 0.0)
    stretch = np.clip(1.0 - w * np.abs(problem.curvature_nodes), 0.0, None)
    path_m = problem.grid.quadrature_weights_m * stretch[1:]
    if cond.energy_cap_kwh is not None:
        speed = variables.MIN_SPEED_MS
        force_n = (aero.rolling_resistance_coeff * body.mass_kg * body.gravity_ms2
                   + 0.5 * aero.drag_coefficient * aero.air_density_kgm3 * aero.frontal_area_m2 * speed**2)
        e_min_kwh = float(np.sum(path_m) * force_n / KWH_J)
        if cond.energy_cap_kwh < e_min_kwh:
            return (f"the energy cap {cond.energy_cap_kwh:g} kWh is below the rolling-resistance and drag work "
                    f"of a lap at the lowest allowed speed ({speed:g} m/s): {e_min_kwh:.4f} kWh")
    if cond.lap_time_max_s is not None:
        dl = car.driveline
        v_top = TOP_SPEED_SLIP * car.wheels.wheel_radius_m * motor_wheel_speed_limit_rads(
            dl.gear_ratio_rear, dl.motor_rear_max_speed_rpm)
        v_max = np.minimum(np.full(len(problem.s_nodes) - 1, v_top), problem.speed_cap_nodes_ms()[1:])
        t_min = float(np.sum(path_m / v_max))
        if cond.lap_time_max_s < t_min:
            return (f"the lap-time requirement {cond.lap_time_max_s:g} s is below the shortest possible lap "
                    f"{t_min:.2f} s (path length over the top speed and the speed caps)")
    return None


def _same_power_limit(sol: LapSolution, conditions: LapConditions) -> bool:
    """A warm start pays only when the RESS power limit is the same: the power-limited arcs of every
    straight change with it (decisions.md, "Warm starts across power limits")."""
    before = sol.conditions.get("power_limit_kw") if isinstance(sol.conditions, dict) else None
    return before is None or abs(float(before) - conditions.power_limit_kw) < 1e-9


def _warm(problem, conditions: LapConditions, sol: LapSolution, stages: list[SolveStage]):
    same_mesh = (sol.primal is not None and sol.duals is not None
                 and np.array_equal(sol.channels["s"], problem.s_nodes))
    if same_mesh:
        tr = problem.transcription("full", "warm")
        if len(sol.primal) == tr.n_x:
            x0, duals0 = sol.primal, sol.duals
            # The low warm weight first; if its lap overlaps the pedals, once more from that lap at the
            # full weight (the weight, not the start, may be what let the pedals overlap).
            weights = dict.fromkeys((problem.options.warm_overlap_penalty, OVERLAP_PENALTY))
            for weight, stage in zip(weights, (Stage.WARM, Stage.WARM_PENALTY), strict=False):
                xopt, record, duals = tr.run(conditions, x0, stage, warm=True, duals=duals0, overlap_penalty=weight)
                stages.append(record)
                if record.ipopt_status == USER_STOP:
                    return tr, xopt, duals, record
                if not _final(record):
                    return None     # the primal-dual start failed: the cold homotopy
                if tr.overlap_free(xopt):
                    return tr, xopt, duals, record
                record.rejected = "pedal overlap"
                x0, duals0 = xopt, duals
            # A local optimum with pedal overlap at the full weight too (seen after large condition
            # steps): the cold homotopy finds the physical lap.
            return None
    # Another mesh: a primal start from the interpolated solution.
    tr = problem.transcription("full", "cold")
    xopt, record, duals = tr.run(conditions, _guess_from_solution(problem, tr, sol), Stage.PRIMAL, warm=False)
    stages.append(record)
    return (tr, xopt, duals, record) if _final(record) else None


def _cold(problem, conditions: LapConditions, stages: list[SolveStage], starts: list[dict]):
    """The cold solve: every start on the coarse mesh and the fastest refined onto this one; on a mesh
    too coarse for that (``LapProblem.coarse_problem``), every start on the mesh itself.  A refinement
    that fails falls back to the homotopy from that start on this mesh.  ``starts`` gets each start's
    outcome (lap times on the mesh the starts ran on, whose intervals it records)."""
    coarse = problem.coarse_problem()
    if coarse is None:
        return _multistart(problem, conditions, stages, starts)
    best = _multistart(coarse, conditions, stages, starts)
    tr, xopt, duals, record = best
    if record.ipopt_status == USER_STOP:
        return _carried(problem, tr, xopt, record)
    line = record.start
    if tr.variant == "full" and converged(record.ipopt_status) and tr.overlap_free(xopt):
        refined = _refine(problem, coarse, tr, xopt, conditions, stages, line)
        if refined[3].ipopt_status == USER_STOP or (converged(refined[3].ipopt_status)
                                                     and refined[0].overlap_free(refined[1])):
            return refined
    # The coarse starts or the refinement failed: the homotopy on this mesh from the best start.
    return _homotopy(problem, conditions, stages, line or problem.options.cold_starts[0])


def _multistart(problem, conditions: LapConditions, stages: list[SolveStage], starts: list[dict]):
    """The homotopy from each start line of ``SolverOptions.cold_starts``; the fastest converged lap
    without pedal overlap wins (else the last start's result).  ``starts`` gets each start's outcome.
    With ``SolverOptions.full_stage_starts`` k >= 1 the starts are ranked by their guess-stage laps and
    only the k fastest run the 7-DOF stage (``_ranked_multistart``)."""
    if problem.options.full_stage_starts > 0:
        return _ranked_multistart(problem, conditions, stages, starts, problem.options.full_stage_starts)
    best = last = None
    for line in problem.options.cold_starts:
        last = _homotopy(problem, conditions, stages, line)
        if _stops(last[3]):
            return last     # Ctrl-C, or a lap that cannot be driven from any start
        last, lap = _overlap_free_lap(problem, conditions, stages, line, last)
        starts.append({"line": line, "status": status_of(last[3].ipopt_status)[0], "lap_time_s": lap,
                       "intervals": problem.mesh.intervals})
        if lap is not None and (best is None or lap < best[0]):
            best = (lap, last)
    return best[1] if best is not None else last


def _ranked_multistart(problem, conditions: LapConditions, stages: list[SolveStage], starts: list[dict], k: int):
    """Every start's guess stage, then the 7-DOF stage from the k fastest guess-stage laps (converged ones
    first; a start whose 7-DOF lap fails hands its place to the next).  The fastest converged 7-DOF lap
    without pedal overlap wins, else the last one run.  ``starts`` gets each start's outcome, with its
    guess-stage lap (``guess_lap_time_s``) and whether it ran the 7-DOF stage (``refined``)."""
    guessed = []
    qs = problem.transcription("quasi_static")
    for line in problem.options.cold_starts:
        x_qs, record, duals_qs = _guess_stage(problem, conditions, stages, line, qs)
        if _stops(record):
            return qs, x_qs, duals_qs, record
        lap_qs = lap_time_s(problem, qs, x_qs, conditions) if converged(record.ipopt_status) else None
        guessed.append((lap_qs, line, x_qs, record))
    ranked = sorted(guessed, key=lambda g: (g[0] is None, g[0] or 0.0))
    best = last = None
    refined = 0
    outcome = {}
    for lap_qs, line, x_qs, record in ranked:
        if refined >= k and best is not None:
            outcome[line] = (status_of(record.ipopt_status)[0], None, lap_qs, False)
            continue
        last = _full_stage(problem, conditions, stages, line, qs, x_qs)
        if _stops(last[3]):
            return last
        refined += 1
        last, lap = _overlap_free_lap(problem, conditions, stages, line, last)
        outcome[line] = (status_of(last[3].ipopt_status)[0], lap, lap_qs, True)
        if lap is not None and (best is None or lap < best[0]):
            best = (lap, last)
    for line in problem.options.cold_starts:
        status, lap, lap_qs, ran = outcome[line]
        starts.append({"line": line, "status": status, "lap_time_s": lap, "guess_lap_time_s": lap_qs,
                       "refined": ran, "intervals": problem.mesh.intervals})
    return best[1] if best is not None else last


def _stops(record: SolveStage) -> bool:
    """Ctrl-C, or a lap that cannot be driven from any start: the multi-start ends there."""
    return record.ipopt_status == USER_STOP or status_of(record.ipopt_status)[0] == "infeasible"


def _overlap_free_lap(problem, conditions: LapConditions, stages: list[SolveStage], line: str, result):
    """A start's result with a converged lap that overlaps the pedals re-solved at the full weight, and its lap
    time (None unless converged and overlap-free)."""
    tr, xopt, _, record = result
    if tr.variant != "full" or not converged(record.ipopt_status):
        return result, None
    if not tr.overlap_free(xopt):
        xopt, record, duals = _without_overlap(problem, conditions, xopt, stages, line)
        result = (tr, xopt, duals, record)
    ok = converged(record.ipopt_status) and tr.overlap_free(xopt)
    return result, (lap_time_s(problem, tr, xopt, conditions) if ok else None)


def _refine(problem, coarse, coarse_tr: Transcription, coarse_x: np.ndarray, conditions: LapConditions,
            stages: list[SolveStage], line: str):
    """The coarse mesh's 7-DOF lap carried onto this mesh: the quasi-static-wheel car from it (its slips
    for the wheel speeds), then the 7-DOF car from that, as in the homotopy (decisions.md, "Coarse-to-fine
    cold solves": the interpolated 7-DOF lap is a worse start for the fine 7-DOF NLP)."""
    values = coarse_tr.unpack(coarse_x)
    kappa = np.asarray(node_outputs(coarse, coarse_tr, values, conditions)["kappa"])
    for i in range(4):
        values[f"kappa{i + 1}"] = kappa[i]
    qs = problem.transcription("quasi_static", "refine")
    nf = qs.node_functions
    s_from, s_to = coarse.s_nodes, problem.s_nodes
    guess = {n: np.interp(s_to, s_from, values[n]) for n in (*nf.state_names, *nf.alg_names)}
    guess.update({n: np.interp(s_to[1:], s_from[1:], values[n]) for n in variables.CONTROLS})
    full, xopt, duals, record = _two_stages(problem, conditions, stages, line, qs, qs.pack(guess),
                                            (Stage.REFINE_GUESS, Stage.REFINE), go_on=converged)
    if full.variant == "full" and converged(record.ipopt_status) and not full.overlap_free(xopt):
        xopt, record, duals = _without_overlap(problem, conditions, xopt, stages, line)
    return full, xopt, duals, record


def _carried(problem, coarse_tr: Transcription, coarse_x: np.ndarray, record: SolveStage):
    """An interrupted coarse stage's point on this mesh (same variant), to be reported as interrupted."""
    tr = problem.transcription(coarse_tr.variant)
    x = mesh_transfer.transfer_primal(coarse_tr, tr, coarse_x)
    return tr, x, (np.zeros(tr.n_x), np.zeros(tr.n_g)), record


def _homotopy(problem, conditions: LapConditions, stages: list[SolveStage], line: str):
    """Quasi-static wheels from the quasi-steady guess along ``line``, then the 7-DOF car."""
    qs = problem.transcription("quasi_static")
    x_qs, record, duals_qs = _guess_stage(problem, conditions, stages, line, qs)
    if _stops(record):
        return qs, x_qs, duals_qs, record
    return _full_stage(problem, conditions, stages, line, qs, x_qs)


def _two_stages(problem, conditions: LapConditions, stages: list[SolveStage], line: str, qs: Transcription,
                x0: np.ndarray, names: tuple[Stage, Stage], go_on):
    """The quasi-static-wheel NLP ``qs`` from ``x0``, then, if ``go_on(its status)``, the 7-DOF car from it
    with wheel speeds rebuilt from its slips; each stage recorded under ``names`` and ``line``."""
    x_qs, record, duals_qs = qs.run(conditions, x0, names[0], warm=False)
    record.start = line
    stages.append(record)
    if not go_on(record.ipopt_status):
        return qs, x_qs, duals_qs, record
    return _full_stage(problem, conditions, stages, line, qs, x_qs, names[1])


def _guess_stage(problem, conditions: LapConditions, stages: list[SolveStage], line: str, qs: Transcription):
    """The homotopy's first stage: the quasi-static-wheel NLP from the quasi-steady guess along ``line``."""
    problem.transcription("full")   # built now: a first compile of it runs while this stage solves
    guess = quasi_static_guess(problem.track, conditions.car(problem.car), problem.s_nodes,
                               conditions.power_limit_kw, line_name=line)
    x_qs, record, duals_qs = qs.run(conditions, qs.pack(guess), Stage.QUASI_STATIC, warm=False)
    record.start = line
    stages.append(record)
    return x_qs, record, duals_qs


def _full_stage(problem, conditions: LapConditions, stages: list[SolveStage], line: str, qs: Transcription,
                x_qs: np.ndarray, name: Stage = Stage.FULL):
    """The 7-DOF car from a quasi-static-wheel lap, wheel speeds rebuilt from its slips; recorded under
    ``name`` and ``line``."""
    full = problem.transcription("full")
    full_guess = _full_from_quasi_static(problem, qs, qs.unpack(x_qs), conditions)
    xopt, record, duals = full.run(conditions, full.pack(full_guess), name, warm=False)
    record.start = line
    stages.append(record)
    return full, xopt, duals, record


def lap_time_s(problem, tr: Transcription, xopt, conditions: LapConditions) -> float:
    """The lap time of an NLP solution: the Radau quadrature of S_f (as the cost has it)."""
    sf = node_outputs(problem, tr, tr.unpack(xopt), conditions)["sf"].ravel()
    return float(np.dot(problem.grid.quadrature_weights_m, sf[1:]))


def _full_from_quasi_static(problem, qs: Transcription, values: dict, conditions: LapConditions) -> dict:
    """Wheel speeds rebuilt from the quasi-static slips: R omega = (1 + kappa) v_wheel."""
    omega = node_outputs(problem, qs, values, conditions)["omega"]
    guess = dict(values)
    for i in range(4):
        guess[f"omega{i + 1}"] = omega[i]
    return guess


def _guess_from_solution(problem, tr: Transcription, sol: LapSolution) -> np.ndarray:
    """A primal start from a solution's channels, interpolated onto this problem's nodes."""
    nf = tr.node_functions
    wanted = (*nf.state_names, *variables.CONTROLS, *nf.alg_names)
    values = variables.from_channels(sol.channels, wanted)
    s = sol.channels["s"]
    return tr.pack({k: np.interp(problem.s_nodes, s, v) for k, v in values.items()})
