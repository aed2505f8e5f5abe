"""The minimum-lap-time optimal control problem (paper sec. 3), built once and re-solved.

``LapProblem(track, car, mesh, phases)`` (track and car: the objects, or shipped names or paths) holds the
lap's node grid and the track and phase data at its nodes, and builds each NLP it needs once
(``transcription``: one per model variant and start); ``solve(conditions, warm_start)`` re-solves them
for new conditions, which enter as NLP parameters or bounds, so nothing is rebuilt.  How a solve
proceeds (presolve, cold homotopy, warm start, fallbacks) is ``fe_strategy.ocp.policy``; the NLP itself
is ``fe_strategy.ocp.transcription``.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from fe_strategy.data.arguments import as_car, as_track
from fe_strategy.data.cars import Car
from fe_strategy.data.track import Track
from fe_strategy.ocp import policy
from fe_strategy.ocp.collocation import NodeGrid
from fe_strategy.ocp.conditions import LapConditions, Phase
from fe_strategy.ocp.ipopt import SolverOptions, with_start
from fe_strategy.ocp.mesh import Mesh, node_grid
from fe_strategy.ocp.solution import LapSolution
from fe_strategy.ocp.transcription import Transcription
from fe_strategy.ocp.variables import BoundContext

__all__ = ["LapConditions", "LapProblem", "Phase", "SolverOptions"]


class LapProblem:
    """The lap OCP for one (track, car, mesh, phase layout), built once and re-solved."""

    def __init__(self, track: Track | str | Path, car: Car | str | Path, mesh: Mesh | None = None,
                 phases: list[Phase] | None = None, options: SolverOptions | None = None):
        self.track = track = as_track(track)
        self.car = as_car(car)
        self.mesh = mesh or Mesh()
        self.phases = list(phases or [])
        self.options = options or SolverOptions()
        length = float(track.length_m)
        for ph in self.phases:
            if not 0.0 <= ph.s_start_m < ph.s_end_m <= length:
                raise ValueError(f"phase {ph.name or ph}: needs 0 <= s_start_m < s_end_m <= {length:.1f}")
        breaks = tuple(sorted({b for ph in self.phases for b in (ph.s_start_m, ph.s_end_m)}))
        self.grid: NodeGrid = node_grid(track, self.mesh, breaks)
        self.s_nodes = self.grid.s_m
        self.curvature_nodes = np.asarray(track.curvature(self.s_nodes), dtype=float)
        self.w_left_nodes = np.asarray(track.w_left(self.s_nodes), dtype=float)
        self.w_right_nodes = np.asarray(track.w_right(self.s_nodes), dtype=float)
        self.diff_matrix = self.grid.differentiation_matrix()
        # A node belongs to a phase by the interval it lies in (node 0 with the first interval).
        edges = self.grid.interval_edges_m
        interval = self.grid.interval_of_node()
        mid = 0.5 * (edges[interval] + edges[interval + 1])
        self.phase_node_masks = [(mid >= ph.s_start_m) & (mid < ph.s_end_m) for ph in self.phases]
        self._transcriptions: dict[tuple[str, str], Transcription] = {}
        self.builds = 0
        self._coarse: LapProblem | None | bool = False     # False: not made yet

    # ---- what the bounds depend on --------------------------------------------------------------
    def speed_cap_nodes_ms(self) -> np.ndarray:
        """The phases' speed caps at the nodes (inf outside every capped phase)."""
        cap = np.full(len(self.s_nodes), np.inf)
        for ph, mask in zip(self.phases, self.phase_node_masks, strict=True):
            if ph.speed_cap_kmh is not None:
                cap[mask] = np.minimum(cap[mask], ph.speed_cap_kmh / 3.6)
        return cap

    def bound_context(self, cond: LapConditions) -> BoundContext:
        """The car, the conditions and the usable lateral range and speed caps at the nodes."""
        half_car = 0.5 * self.car.body.car_width_m
        n_lo = -(self.w_right_nodes + cond.width_offset_m) + half_car
        n_hi = self.w_left_nodes + cond.width_offset_m - half_car
        for ph, mask in zip(self.phases, self.phase_node_masks, strict=True):
            if ph.n_min_m is not None:
                n_lo[mask] = np.maximum(n_lo[mask], ph.n_min_m)
            if ph.n_max_m is not None:
                n_hi[mask] = np.minimum(n_hi[mask], ph.n_max_m)
        return BoundContext(self.car, cond, n_lo, n_hi, self.speed_cap_nodes_ms())

    def power_limit_at_points_kw(self, cond: LapConditions) -> np.ndarray:
        """The RESS power limit at each collocation point: the case's, or its phase's."""
        limit = np.full(self.grid.n_collocation, cond.power_limit_kw)
        for ph, mask in zip(self.phases, self.phase_node_masks, strict=True):
            if ph.power_limit_kw is not None:
                limit[mask[1:]] = ph.power_limit_kw
        return limit

    # ---- the NLPs -------------------------------------------------------------------------------
    def transcription(self, variant: str, start: str = "cold") -> Transcription:
        """The NLP of a model variant with IPOPT options for a cold (or primal) or a warm (primal-dual)
        start, built once per (variant, start) and reused for every later solve."""
        key = (variant, start)
        if key not in self._transcriptions:
            self._transcriptions[key] = Transcription(self, variant, with_start(self.options, start, variant))
            self.builds += 1
        return self._transcriptions[key]

    def coarse_problem(self) -> LapProblem | None:
        """The same lap on 1/``coarse_mesh_divisor`` of the intervals, where the cold solve runs its starts
        (made once and kept); None when that would have fewer than ``coarse_min_intervals``, or when the
        phases' boundaries do not fit it."""
        if self._coarse is False:
            self._coarse = None
            divisor, floor = self.options.coarse_mesh_divisor, self.options.coarse_min_intervals
            if divisor > 1 and self.mesh.intervals // divisor >= floor:
                mesh = replace(self.mesh, intervals=self.mesh.intervals // divisor)
                try:
                    self._coarse = LapProblem(self.track, self.car, mesh, self.phases, self.options)
                except ValueError:      # phase boundaries closer than the coarse intervals
                    self._coarse = None
        return self._coarse

    @property
    def build_s(self) -> float:
        """Seconds spent building this problem's NLPs (and its coarse problem's)."""
        coarse = self._coarse.build_s if isinstance(self._coarse, LapProblem) else 0.0
        return sum(t.build_s for t in self._transcriptions.values()) + coarse

    # ---- solving --------------------------------------------------------------------------------
    def solve(self, conditions: LapConditions, warm_start: LapSolution | None = None, *,
              cold_fallback: bool = True, any_power_limit: bool = False) -> LapSolution:
        """Solve the lap for ``conditions`` (a power mode or limit left unset is the car's); from
        ``warm_start`` (a solution of this or another mesh) when given, else by the cold homotopy.  A
        failed or declined warm start falls back to the cold chain, unless ``cold_fallback`` is False:
        then it is returned as it ended.  ``any_power_limit``: accept a warm start of another power limit
        (by default one is declined: decisions.md, "Warm starts across power limits")."""
        conditions.check_track(self.car, self.w_left_nodes, self.w_right_nodes)
        return policy.solve(self, conditions.resolve(self.car), warm_start, cold_fallback=cold_fallback,
                            any_power_limit=any_power_limit)

    def provably_infeasible(self, conditions: LapConditions) -> str | None:
        """Why ``conditions`` cannot be met, when bounds that need no solve prove it; None otherwise."""
        return policy.provably_infeasible(self, conditions.resolve(self.car))
