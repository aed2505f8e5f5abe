"""IPOPT's options for each kind of solve, and what its return statuses mean.

Each option that departs from IPOPT's default has a one-line reason here; what was measured to choose
it, and when, is in docs/decisions.md under the heading named in the comment.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

USER_STOP = "User_Requested_Stop"
OK_STATUSES = ("optimal", "acceptable")


class _StopRequest:
    """Set by whoever handles Ctrl-C or SIGTERM (the study runner): every IPOPT run that ends while it is
    set counts as interrupted, whatever status CasADi reports (an interrupt inside IPOPT often comes back
    as NonIpopt_Exception_Thrown), so a solve stops at once instead of falling back to its next stage."""

    requested = False


STOP = _StopRequest()


def request_stop(requested: bool = True) -> None:
    STOP.requested = requested


@dataclass
class SolverOptions:
    """IPOPT settings of a LapProblem (one object for all its NLPs)."""

    max_iter: int = 1500
    tol: float = 1e-6
    acceptable_tol: float = 1e-4
    print_level: int = 0
    mu_init_cold: float = 0.1
    # The cost is lap time / 100 s: a warm start needs a small barrier and objective scaling to stay
    # near the solution (decisions.md, "Warm-start barrier and objective scaling").
    warm_mu_init: float = 1e-4
    warm_bound_push: float = 1e-4
    warm_objective_scaling: float = 100.0
    # A warm start begins close to the solution: its filter stays within 10 x the start's violation
    # (decisions.md, "Warm-start filter limit").
    warm_theta_max_fact: float = 10.0
    # The bilinear overlap penalty is negative curvature; a warm start begins overlap-free, where a small
    # weight keeps it so (decisions.md, "Warm-start overlap weight").
    warm_overlap_penalty: float = 1.0
    # A warm start that has not converged by then is abandoned for the cold homotopy
    # (decisions.md, "Warm-start iteration limit").
    warm_max_iter: int = 600
    # Cold solves run the homotopy from each of these lines and keep the fastest lap: the OCP has local
    # optima, and which one a start lands in is the largest error of a single cold solve
    # (decisions.md, "Multi-start cold solves").
    cold_starts: tuple[str, ...] = ("racing_line", "centreline")
    # With k >= 1 every start runs the guess stage (quasi-static wheels) and only the k fastest of those laps
    # go on to the 7-DOF stage; 0 runs both stages from every start.  Why 1: decisions.md, "Multi-start
    # ranked by the guess stage".
    full_stage_starts: int = 1
    # With a divisor d > 1 a cold solve runs its starts on a mesh of 1/d the intervals (at least
    # coarse_min_intervals) and refines the fastest; 0, the default, solves every start on the mesh itself
    # (off because it does not pay yet: decisions.md, "Coarse-to-fine cold solves").
    coarse_mesh_divisor: int = 0
    coarse_min_intervals: int = 20
    # The refinement starts at an interpolated optimum: a monotone barrier from a small value keeps it
    # near there (decisions.md, "Coarse-to-fine cold solves").
    refine_mu_init: float = 1e-3
    refine_bound_push: float = 1e-4
    # IPOPT's objective scaling in the guess stage (quasi-static wheels).  1: unscaled, the default, since
    # 100 cut the cold iterations on Marrakesh but not over the shipped circuits (decisions.md, "Cold guess
    # stage: objective scaling").
    guess_objective_scaling: float = 1.0
    codegen: bool = True          # compiled NLP functions (cached on disk); False: CasADi's VM
    extra: dict = field(default_factory=dict)


def base_options(options: SolverOptions) -> dict:
    """The options every NLP of the lap shares."""
    return {
        "ipopt.linear_solver": "mumps",
        "ipopt.mumps_pivot_order": 0,       # AMD (decisions.md, "MUMPS ordering")
        "ipopt.max_iter": options.max_iter,
        "ipopt.tol": options.tol,
        "ipopt.acceptable_tol": options.acceptable_tol,
        "ipopt.acceptable_iter": 10,
        "ipopt.print_level": options.print_level,
        "ipopt.sb": "yes",
        "print_time": False,
        # No multipliers of the parameters: their gradient function would be large and unused.
        "calc_lam_p": False,
        "ipopt.nlp_scaling_method": "gradient-based",
    }


def start_options(options: SolverOptions, start: str, variant: str = "full") -> dict:
    """The options of a cold (or primal) start, of a primal-dual warm start from a solution, or of a
    primal start from a coarser mesh's optimum (refine), for the NLP of model ``variant``."""
    if variant == "quasi_static" and start in ("cold", "refine"):
        return {**start_options(options, start), "ipopt.obj_scaling_factor": options.guess_objective_scaling}
    if start == "warm":
        return {"ipopt.warm_start_init_point": "yes", "ipopt.mu_init": options.warm_mu_init,
                "ipopt.warm_start_bound_push": options.warm_bound_push,
                "ipopt.warm_start_slack_bound_push": options.warm_bound_push,
                "ipopt.warm_start_mult_bound_push": options.warm_bound_push,
                "ipopt.obj_scaling_factor": options.warm_objective_scaling,
                "ipopt.theta_max_fact": options.warm_theta_max_fact,
                "ipopt.mu_strategy": "adaptive", "ipopt.max_iter": options.warm_max_iter}
    if start == "cold":
        return {"ipopt.mu_init": options.mu_init_cold, "ipopt.mu_strategy": "adaptive"}
    if start == "refine":
        return {"ipopt.mu_init": options.refine_mu_init, "ipopt.mu_strategy": "monotone",
                "ipopt.bound_push": options.refine_bound_push, "ipopt.bound_frac": options.refine_bound_push}
    raise ValueError(f"start {start!r}; allowed: cold, warm, refine")


def with_start(options: SolverOptions, start: str, variant: str = "full") -> SolverOptions:
    """A copy of ``options`` whose ``extra`` holds the start's options for ``variant``'s NLP (the user's
    extra win)."""
    return replace(options, extra={**start_options(options, start, variant), **options.extra})


_FAILED = {
    "Maximum_Iterations_Exceeded": "IPOPT stopped at its iteration limit without converging",
    "Restoration_Failed": "IPOPT's feasibility restoration failed (often an infeasible or badly started problem)",
    "Maximum_CpuTime_Exceeded": "IPOPT ran out of time",
    "Invalid_Number_Detected": "the model produced NaN or Inf at an iterate",
    "Search_Direction_Becomes_Too_Small": "IPOPT's steps became too small to progress",
    "Error_In_Step_Computation": "IPOPT could not compute a step (singular KKT system)",
    USER_STOP: "the solve was interrupted",
}


def status_of(return_status: str) -> tuple[str, str]:
    """(optimal / acceptable / infeasible / failed, a plain explanation) of IPOPT's return status."""
    if return_status == "Solve_Succeeded":
        return "optimal", "IPOPT converged to the requested tolerance"
    if return_status == "Solved_To_Acceptable_Level":
        return "acceptable", "IPOPT converged only to its acceptable tolerance"
    if return_status == "Infeasible_Problem_Detected":
        return "infeasible", ("IPOPT detected local infeasibility: the limits (energy, temperature, "
                              "speed, lap time, track) cannot all be met")
    return "failed", _FAILED.get(return_status, f"IPOPT stopped with status {return_status}")


def converged(return_status: str) -> bool:
    return status_of(return_status)[0] in OK_STATUSES
