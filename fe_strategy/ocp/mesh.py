"""Mesh intervals in s: a target count, denser where the curvature is high or changes.

The interval density follows a monitor function (equidistribution): a constant share (so straights
keep intervals) plus terms in |C| and |dC/ds|, smoothed along the lap so neighbouring intervals grow
gradually.  Phase boundaries are mesh points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fe_strategy.ocp.collocation import NodeGrid


@dataclass(frozen=True)
class Mesh:
    # The benchmark's accuracy at a fraction of a uniform mesh's cost (decisions.md, "Default mesh").
    intervals: int = 120
    degree: int = 3
    # Share of the intervals spread uniformly; the rest follow |C| and |dC/ds|.
    uniform_share: float = 0.35

    def __post_init__(self):
        if self.intervals < 8:
            raise ValueError(f"mesh intervals must be >= 8, got {self.intervals}")
        if not 1 <= self.degree <= 9:
            raise ValueError(f"mesh degree must be 1..9, got {self.degree}")


def _smooth_periodic(values: np.ndarray, ds_m: float, width_m: float) -> np.ndarray:
    n = len(values)
    half = max(1, int(round(3 * width_m / ds_m)))
    k = np.arange(-half, half + 1) * ds_m
    kern = np.exp(-0.5 * (k / width_m) ** 2)
    kern /= kern.sum()
    padded = np.concatenate([values[-half:], values, values[:half]])
    return np.convolve(padded, kern, mode="valid")[:n]


def interval_edges(track, mesh: Mesh, breakpoints_m: tuple[float, ...] = ()) -> np.ndarray:
    """K + 1 interval edges on [0, L] following the curvature monitor, with breakpoints included."""
    length = float(track.length_m)
    n_fine = max(4000, 20 * mesh.intervals)
    s = np.linspace(0.0, length, n_fine, endpoint=False)
    ds = length / n_fine
    curv = np.asarray(track.curvature(s), dtype=float)
    dcurv = np.gradient(curv, ds)
    c_ref = max(np.mean(np.abs(curv)), 1e-4)
    dc_ref = max(np.mean(np.abs(dcurv)), 1e-6)
    monitor = 0.5 * np.abs(curv) / c_ref + 0.5 * np.abs(dcurv) / dc_ref
    monitor = _smooth_periodic(monitor, ds, width_m=15.0)
    monitor = monitor / monitor.mean()
    monitor = mesh.uniform_share + (1.0 - mesh.uniform_share) * monitor
    cum = np.concatenate([[0.0], np.cumsum(monitor) * ds])
    cum /= cum[-1]
    s_edge = np.concatenate([s, [length]])
    edges = np.interp(np.linspace(0.0, 1.0, mesh.intervals + 1), cum, s_edge)
    edges[0], edges[-1] = 0.0, length
    # Snap the nearest interior edge to each phase breakpoint (keeps the interval count).
    for bp in sorted(b for b in breakpoints_m if 0.0 < b < length):
        k = int(np.argmin(np.abs(edges[1:-1] - bp))) + 1
        edges[k] = bp
    edges = np.sort(edges)
    if np.any(np.diff(edges) <= 1e-6 * length):
        raise ValueError("phase boundaries too close together for this mesh; use more intervals")
    return edges


def node_grid(track, mesh: Mesh, breakpoints_m: tuple[float, ...] = ()) -> NodeGrid:
    return NodeGrid(interval_edges(track, mesh, breakpoints_m), mesh.degree)
