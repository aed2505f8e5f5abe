"""Carrying a solution from one mesh to another (fe_strategy.ocp.mesh_transfer), on stand-in layouts.

Primal values are interpolated in s: a state's linear profile carries exactly, and a rate's or an
algebraic's periodic profile to within linear interpolation, across the lap's start too.  Multipliers carry as
densities: a path-constraint multiplier field mu(s) w_k h gives the same integral of mu on either mesh,
and a collocation multiplier lambda(s) w_k keeps lambda(s) at every point.
"""

from __future__ import annotations

import types

import numpy as np
import pytest

from fe_strategy.data.track import load_track
from fe_strategy.ocp import mesh_transfer
from fe_strategy.ocp.collocation import radau_scheme
from fe_strategy.ocp.mesh import Mesh, node_grid

N_STATES, N_CONTROLS, N_ALG, N_PATH, N_PERIODIC = 3, 2, 2, 4, 3


def _layout(intervals: int):
    grid = node_grid(load_track("test_circuit"), Mesh(intervals=intervals))
    problem = types.SimpleNamespace(grid=grid, s_nodes=grid.s_m)
    kd = grid.n_collocation
    return types.SimpleNamespace(problem=problem, n_states=N_STATES, n_nodes=grid.n_nodes, n_controls=N_CONTROLS,
                                 n_colloc_points=kd, n_algebraic=N_ALG, n_path=N_PATH, n_colloc=N_STATES * kd)


def _pack(rows_nodes, rows_points_w, rows_points_z):
    return np.concatenate([np.asarray(b).flatten("F") for b in (rows_nodes, rows_points_w, rows_points_z)])


@pytest.fixture(scope="module")
def meshes():
    return _layout(16), _layout(40)


def test_states_carry_exactly_and_point_values_periodically(meshes):
    src, dst = meshes
    length = float(src.problem.s_nodes[-1])

    def vector(tr):
        s_n, s_p = tr.problem.s_nodes, tr.problem.s_nodes[1:]
        states = np.stack([a + 1e-3 * b * s_n for a, b in ((1, 2), (-3, 1), (0.5, -4))])
        periodic = np.stack([c + np.cos(2 * np.pi * s_p / length + c) for c in range(N_CONTROLS + N_ALG)])
        return _pack(states, periodic[:N_CONTROLS], periodic[N_CONTROLS:])

    got, want = mesh_transfer.transfer_primal(src, dst, vector(src)), vector(dst)
    n_x = N_STATES * dst.n_nodes
    np.testing.assert_allclose(got[:n_x], want[:n_x], rtol=1e-12, atol=1e-12)
    # Linear interpolation's bound, gap^2 / 8 max|f''|, over the widest gap between the source's points
    # (the one across the lap's start included).
    s_p = src.problem.s_nodes[1:]
    gap = max(np.max(np.diff(s_p)), s_p[0] + length - s_p[-1])
    np.testing.assert_allclose(got[n_x:], want[n_x:], rtol=0, atol=gap**2 / 8 * (2 * np.pi / length) ** 2)


def test_multipliers_carry_as_densities(meshes):
    src, dst = meshes
    length = float(src.problem.s_nodes[-1])

    def density(s):
        return 1.0 + 0.5 * np.sin(2 * np.pi * s / length)

    def multipliers(tr):
        grid = tr.problem.grid
        s_p = tr.problem.s_nodes[1:]
        radau = np.tile(radau_scheme(grid.degree).weights, grid.n_intervals)
        colloc = np.tile(density(s_p) * radau, (N_STATES, 1))
        path = np.tile(density(s_p) * grid.quadrature_weights_m, (N_PATH, 1))
        rest = np.arange(N_PERIODIC + 1, dtype=float)
        lam_g = np.concatenate([colloc.flatten("F"), path.flatten("F"), rest])
        node_w = np.concatenate([[grid.quadrature_weights_m[0]], grid.quadrature_weights_m])
        lam_x = _pack(np.tile(density(tr.problem.s_nodes) * node_w, (N_STATES, 1)),
                      np.tile(density(s_p) * grid.quadrature_weights_m, (N_CONTROLS, 1)),
                      np.tile(density(s_p) * grid.quadrature_weights_m, (N_ALG, 1)))
        return lam_x, lam_g

    lam_x, lam_g = mesh_transfer.transfer_duals(src, dst, *multipliers(src))
    want_x, want_g = multipliers(dst)
    # Linear interpolation of a smooth density between the coarse points: close, not exact.
    np.testing.assert_allclose(lam_g, want_g, rtol=2e-2, atol=1e-9)
    np.testing.assert_allclose(lam_x, want_x, rtol=2e-2, atol=1e-9)
    # The integral of the path multipliers' density is the same on both meshes (the weights moved, not it).
    kd_src, kd_dst = src.n_colloc_points, dst.n_colloc_points
    path_src = multipliers(src)[1][N_STATES * kd_src:N_STATES * kd_src + N_PATH * kd_src].sum()
    path_dst = lam_g[N_STATES * kd_dst:N_STATES * kd_dst + N_PATH * kd_dst].sum()
    assert path_dst == pytest.approx(path_src, rel=1e-2)
    # The periodicity and lap-time rows are copied.
    np.testing.assert_array_equal(lam_g[-(N_PERIODIC + 1):], np.arange(N_PERIODIC + 1))
