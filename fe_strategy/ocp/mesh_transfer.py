"""A solution of one mesh carried to another: the primal point and, optionally, the multipliers.

The NLP vector is [X at the N nodes, rates W and algebraics Z at the K d collocation points], each
scaled; the constraints are [collocation defects, path constraints at the points, periodicity, lap
time].  Primal values are interpolated in s.  Multipliers are not values of a function of s: each is
a density times the weight its row carries in the discrete Lagrangian, and that weight changes with
the mesh, so they are divided by the source weight, interpolated, and multiplied by the target's:

- a collocation defect at point k is h (x' - f), and the Radau quadrature of lambda (x' - f) gives it
  the multiplier lambda(s_k) w_k (the Radau weight on [0, 1], without h);
- a path constraint or a bound at point k carries mu(s_k) w_k h (the quadrature weight in metres);
- a state's bound at node k the weight of the point it ends (node 0: the first point's);
- the periodicity rows and the lap-time row are mesh-independent and copied.
"""

from __future__ import annotations

import numpy as np

from fe_strategy.ocp.collocation import radau_scheme


def _interp_rows(values: np.ndarray, s_from: np.ndarray, s_to: np.ndarray, period: float | None = None) -> np.ndarray:
    """Each row of ``values`` (rows x len(s_from)) linearly interpolated onto ``s_to``; with ``period`` across
    the lap's start too (the collocation points' values: the first fine point may lie before the first
    coarse one, and the lap is periodic in every rate and algebraic)."""
    if not len(values):
        return np.zeros((0, len(s_to)))
    return np.stack([np.interp(s_to, s_from, row, period=period) for row in values])


def _radau_weights(grid) -> np.ndarray:
    return np.tile(radau_scheme(grid.degree).weights, grid.n_intervals)


def _node_weights(grid) -> np.ndarray:
    w = grid.quadrature_weights_m
    return np.concatenate([[w[0]], w])


class _Layout:
    """The blocks of one transcription's x and g vectors, and where they sit along s."""

    def __init__(self, tr):
        self.tr = tr
        pb = tr.problem
        self.s_nodes = pb.s_nodes
        self.s_points = pb.s_nodes[1:]
        self.n_x_blocks = (tr.n_states * tr.n_nodes, tr.n_controls * tr.n_colloc_points,
                           tr.n_algebraic * tr.n_colloc_points)
        self.grid = pb.grid

    def split_x(self, vec: np.ndarray):
        a, b, _ = self.n_x_blocks
        tr = self.tr
        return (vec[:a].reshape((tr.n_states, tr.n_nodes), order="F"),
                vec[a:a + b].reshape((tr.n_controls, tr.n_colloc_points), order="F"),
                vec[a + b:].reshape((tr.n_algebraic, tr.n_colloc_points), order="F"))

    def split_g(self, vec: np.ndarray):
        tr = self.tr
        nc, npth = tr.n_colloc, tr.n_path * tr.n_colloc_points
        colloc = vec[:nc].reshape((tr.n_states, tr.n_colloc_points), order="F")
        path = vec[nc:nc + npth].reshape((tr.n_path, tr.n_colloc_points), order="F")
        return colloc, path, vec[nc + npth:]


def _join(*blocks: np.ndarray) -> np.ndarray:
    return np.concatenate([b.flatten("F") for b in blocks])


def transfer_primal(src, dst, xopt: np.ndarray) -> np.ndarray:
    """The scaled NLP vector of transcription ``src`` interpolated onto ``dst`` (same variant)."""
    a, b = _Layout(src), _Layout(dst)
    X, W, Z = a.split_x(np.asarray(xopt, dtype=float))
    lap = a.s_nodes[-1]
    return _join(_interp_rows(X, a.s_nodes, b.s_nodes), _interp_rows(W, a.s_points, b.s_points, lap),
                 _interp_rows(Z, a.s_points, b.s_points, lap))


def transfer_duals(src, dst, lam_x: np.ndarray, lam_g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The multipliers (bounds, constraints) of ``src``'s solution carried to ``dst`` as densities."""
    a, b = _Layout(src), _Layout(dst)
    qa, qb = a.grid.quadrature_weights_m, b.grid.quadrature_weights_m
    na, nb = _node_weights(a.grid), _node_weights(b.grid)
    ra, rb = _radau_weights(a.grid), _radau_weights(b.grid)
    lap = a.s_nodes[-1]
    X, W, Z = a.split_x(np.asarray(lam_x, dtype=float))
    lam_x_new = _join(_interp_rows(X / na, a.s_nodes, b.s_nodes) * nb,
                      _interp_rows(W / qa, a.s_points, b.s_points, lap) * qb,
                      _interp_rows(Z / qa, a.s_points, b.s_points, lap) * qb)
    colloc, path, rest = a.split_g(np.asarray(lam_g, dtype=float))
    lam_g_new = np.concatenate([_join(_interp_rows(colloc / ra, a.s_points, b.s_points, lap) * rb,
                                      _interp_rows(path / qa, a.s_points, b.s_points, lap) * qb), rest])
    return lam_x_new, lam_g_new
