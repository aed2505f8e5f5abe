"""Analytic circuits: straights and constant-radius corners joined by smooth curvature ramps.

A corner of turning angle theta and radius R is an entry ramp (curvature 0 -> +/-1/R over
``transition_m``), an arc, and an exit ramp back to 0.  The ramp is the quintic "smootherstep"
S(u) = 10u^3 - 15u^4 + 6u^5, so curvature, its slope and its second derivative are continuous (a
linear clothoid ramp would leave kinks in dC/ds).  Because int_0^1 S = 1/2, a ramp turns by
(C0 + C1) L / 2, exactly like a clothoid, and the arc length follows from theta = (transition +
arc) / R.  The loop is closed by construction: heading depends only on the corners, so the end
point is linear in the straight lengths, and the two straights marked ``close = true`` are solved
for exactly.

A corner may have ``transition_m = 0`` (no ramps) where its neighbours have the same curvature, so
that C stays continuous; a loop that closes by itself needs no ``close = true`` straights.  A single
corner of 360 deg with no ramps is a circle of constant curvature (the steady-cornering reference of
``tests/test_references.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fe_strategy.errors import UserError, where

GENERATORS = ("clothoid_loop",)


@dataclass
class _Piece:
    length_m: float
    c0: float  # curvature at the start, 1/m
    c1: float  # curvature at the end, 1/m (equal to c0 except on ramps)
    close: bool = False  # a straight whose length is solved to close the loop


def _smootherstep_integral(u):
    return u**6 - 3 * u**5 + 2.5 * u**4


def _pieces(path: Path, params: dict) -> list[_Piece]:
    segs = params.get("segments")
    if not isinstance(segs, list) or not segs:
        raise UserError(f"{where(path, 'analytic.segments')}: need a list of [[analytic.segments]] tables")
    pieces: list[_Piece] = []
    for i, seg in enumerate(segs):
        label = f"analytic.segments[{i}]"
        if not isinstance(seg, dict):
            raise UserError(f"{where(path, label)}: must be a table")
        kind = seg.get("kind")

        def num(key: str, positive: bool = True, seg=seg, label=label) -> float:
            v = seg.get(key)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise UserError(f"{where(path, f'{label}.{key}')}: missing or not a number")
            if positive and v <= 0:
                raise UserError(f"{where(path, f'{label}.{key}')}: must be > 0, got {v}")
            return float(v)

        if kind == "straight":
            close = bool(seg.get("close", False))
            pieces.append(_Piece(0.0 if close else num("length_m"), 0.0, 0.0, close))
        elif kind == "corner":
            theta = math.radians(num("angle_deg", positive=False))
            radius = num("radius_m")
            ramp = num("transition_m", positive=False)
            if ramp < 0:
                raise UserError(f"{where(path, f'{label}.transition_m')}: must be >= 0, got {ramp}")
            arc = abs(theta) * radius - ramp
            if arc < 0 or theta == 0:
                raise UserError(f"{where(path, label)}: transition_m {ramp} is longer than the corner allows "
                                f"(|angle| x radius = {abs(theta) * radius:.1f} m); shorten it")
            c = math.copysign(1.0 / radius, theta)
            if ramp > 0:
                pieces += [_Piece(ramp, 0.0, c), _Piece(arc, c, c), _Piece(ramp, c, 0.0)]
            else:
                pieces.append(_Piece(arc, c, c))
        else:
            raise UserError(f"{where(path, f'{label}.kind')}: '{kind}' is not allowed; use 'straight' or "
                            "'corner'")
    pieces = [p for p in pieces if p.length_m > 0 or p.close]
    for i, p in enumerate(pieces):  # C continuous around the loop (a corner without ramps needs it)
        nxt = pieces[(i + 1) % len(pieces)]
        if abs(p.c1 - nxt.c0) > 1e-12:
            raise UserError(f"{where(path, 'analytic.segments')}: the curvature jumps from {p.c1:.6g} to "
                            f"{nxt.c0:.6g} 1/m; give transition_m > 0 on a corner next to a straight or a "
                            "corner of another radius")
    return pieces


def _heading_in(p: _Piece, psi0: float, ds: np.ndarray) -> np.ndarray:
    if p.c0 == p.c1:
        return psi0 + p.c0 * ds
    u = ds / p.length_m
    return psi0 + p.length_m * (p.c0 * u + (p.c1 - p.c0) * _smootherstep_integral(u))


def _displacement(p: _Piece, psi0: float) -> np.ndarray:
    if p.c0 == 0.0 and p.c1 == 0.0:
        return p.length_m * np.array([math.cos(psi0), math.sin(psi0)])
    n = max(int(math.ceil(p.length_m / 2.0)), 1)
    xg, wg = np.polynomial.legendre.leggauss(10)
    edges = np.linspace(0.0, p.length_m, n + 1)
    half = 0.5 * (edges[1] - edges[0])
    sq = (0.5 * (edges[1:] + edges[:-1]))[:, None] + half * xg[None, :]
    psi = _heading_in(p, psi0, sq)
    return half * np.array([np.sum(wg * np.cos(psi)), np.sum(wg * np.sin(psi))])


def clothoid_loop(path: Path, params: dict, grid_step_m: float):
    """Build the circuit; returns (length_m, x, y, psi) sampled at n uniform arc-length points."""
    pieces = _pieces(path, params)
    closers = [i for i, p in enumerate(pieces) if p.close]
    if len(closers) not in (0, 2):
        raise UserError(f"{where(path, 'analytic.segments')}: mark exactly two straights with close = true "
                        f"(their lengths are solved to close the loop); found {len(closers)}")
    turning = sum(0.5 * (p.c0 + p.c1) * p.length_m for p in pieces)
    if abs(abs(turning) - 2 * math.pi) > 1e-9:
        raise UserError(f"{where(path, 'analytic.segments')}: corner angles sum to "
                        f"{math.degrees(turning):.6g} deg; a simple closed circuit needs +360 "
                        "(anticlockwise) or -360 (clockwise)")
    headings, psi = [], 0.0
    for p in pieces:
        headings.append(psi)
        psi += 0.5 * (p.c0 + p.c1) * p.length_m
    fixed = sum(_displacement(p, h) for p, h in zip(pieces, headings, strict=True))
    if not closers:
        gap = float(np.hypot(*fixed))
        if gap > 1e-6:
            raise UserError(f"{where(path, 'analytic.segments')}: the segments end {gap:.3g} m from the start; "
                            "mark two straights with close = true (their lengths are solved to close the loop)")
        return _sample(pieces, headings, grid_step_m)
    A = np.column_stack([[math.cos(headings[i]), math.sin(headings[i])] for i in closers])
    if abs(np.linalg.det(A)) < 1e-6:
        raise UserError(f"{where(path, 'analytic.segments')}: the two close = true straights are parallel; "
                        "pick two that are not")
    lengths = np.linalg.solve(A, -fixed)
    if np.any(lengths <= 0):
        raise UserError(f"{where(path, 'analytic.segments')}: closing the loop needs straight lengths "
                        f"{lengths[0]:.1f} m and {lengths[1]:.1f} m; both must be > 0: change the fixed "
                        "segments")
    for i, length in zip(closers, lengths, strict=True):
        pieces[i].length_m = float(length)
    return _sample(pieces, headings, grid_step_m)


def _sample(pieces: list[_Piece], headings: list[float], grid_step_m: float):
    """(length_m, x, y, psi) of the closed loop of ``pieces`` at uniform arc-length points."""
    starts = np.concatenate([[0.0], np.cumsum([p.length_m for p in pieces])])
    total = float(starts[-1])
    n = int(math.ceil(total / grid_step_m))
    h = total / n

    def heading(s: np.ndarray) -> np.ndarray:
        k = np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(pieces) - 1)
        out = np.empty_like(s)
        for i in np.unique(k):
            sel = k == i
            out[sel] = _heading_in(pieces[i], headings[i], s[sel] - starts[i])
        return out

    s = np.arange(n) * h
    xg, wg = np.polynomial.legendre.leggauss(6)
    sq = (s + 0.5 * h)[:, None] + 0.5 * h * xg[None, :]
    pq = heading(sq.ravel()).reshape(sq.shape)
    dx = 0.5 * h * (np.cos(pq) * wg).sum(axis=1)
    dy = 0.5 * h * (np.sin(pq) * wg).sum(axis=1)
    x = np.concatenate([[0.0], np.cumsum(dx)])
    y = np.concatenate([[0.0], np.cumsum(dy)])
    gap = math.hypot(x[-1], y[-1])
    if gap > 1e-6:  # the construction is exact; a gap means a bug, not bad input
        raise RuntimeError(f"analytic circuit does not close: gap {gap:.3g} m")
    return total, x[:-1], y[:-1], heading(s)
