"""The ``Track`` object: a closed, smooth, arc-length parametrised centreline with usable half-widths.

Representation (built once, then only evaluated):

* heading psi(s) = psi_p(s) + dpsi * s / L, where psi_p is a periodic quintic interpolating spline
  on a uniform grid of ``GRID_STEP_M`` and dpsi = +/- 2 pi exactly;
* curvature C(s) = psi_p'(s) + dpsi / L.  The integral of C over a lap is therefore exactly dpsi,
  the heading change, and C is periodic and C^3 in s;
* x(s), y(s): periodic quintic interpolating splines of the same samples, exactly closed;
* w_left(s), w_right(s): periodic monotone (PCHIP) interpolants of the usable half-widths at the
  raw points (raw half-width shifted by the raw point's lateral offset from the smooth line).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import PchipInterpolator, make_interp_spline
from scipy.spatial import cKDTree

from fe_strategy.errors import UserError

# Spacing of the tables the splines interpolate, m: four samples per knot of the 1 m smoothing
# spline, so interpolation adds nothing visible to the curvature or the deviations.
GRID_STEP_M = 0.25
# A corner is where |C| exceeds this, 1/m (R < 150 m; the project's definition, issue 2).
CORNER_CURVATURE_PER_M = 1.0 / 150.0
# Same-direction corner regions closer than this along s are one corner (a double apex, or a long
# sweeper whose |C| wanders about the threshold) unless the road turns the other way between
# them, m.
CORNER_MERGE_GAP_M = 40.0
# "Turns the other way": curvature of the opposite sign beyond this, 1/m (R < 1 km).
CORNER_MERGE_REVERSE_PER_M = 1.0 / 1000.0
# Regions turning less than this are a threshold graze on a nearly straight section, not a corner, rad.
CORNER_MIN_TURN_RAD = np.radians(5.0)
# Points within this fraction of a corner's largest |C| are its apex plateau.
APEX_PLATEAU = 1e-3
# Parts of the smooth centreline closer than this along s are neighbours, not a crossing, m.
CROSSING_MIN_SEPARATION_M = 5.0


@dataclass(frozen=True)
class Corner:
    """A region where |C| > CORNER_CURVATURE_PER_M; s values in [0, L) (s_end < s_start if it wraps)."""

    number: int
    s_start_m: float
    s_apex_m: float  # where |C| is largest
    s_end_m: float
    direction: str  # 'left' (C > 0) or 'right'
    min_radius_m: float
    turning_rad: float  # signed heading change over the corner

    # The optimal-control brief names these without units; same values.
    @property
    def s_start(self) -> float:
        return self.s_start_m

    @property
    def s_apex(self) -> float:
        return self.s_apex_m

    @property
    def s_end(self) -> float:
        return self.s_end_m

    @property
    def min_radius(self) -> float:
        return self.min_radius_m


class Track:
    """A closed circuit in curvilinear coordinates (paper sec. 2.1): C > 0 for left turns, n > 0 to the left.

    All functions of s accept any real s (array or scalar) and wrap it modulo the lap length,
    except ``heading``, which is continuous (unwrapped) along s.
    """

    def __init__(self, *, name: str, title: str, source: str, length_m: float, x: np.ndarray, y: np.ndarray,
                 psi: np.ndarray, raw_xy: np.ndarray | None, raw_w_left_m: np.ndarray,
                 raw_w_right_m: np.ndarray, n_points: int, fit_info: dict | None = None,
                 origin: str | None = None):
        """Build from samples at s_k = k L / n (k = 0..n-1) of a closed smooth curve; see ``load_track``.

        ``origin`` (the file it came from) starts error messages.
        """
        self.name = name
        self._origin = origin or name
        self.title = title
        self.source = source
        self.length_m = float(length_m)
        self.n_points = int(n_points)
        self.fit_info = dict(fit_info or {})
        n = len(x)
        L = self.length_m
        s = np.arange(n + 1) * (L / n)
        psi_u = np.unwrap(np.concatenate([psi, psi[:1]]))
        turns = (psi_u[-1] - psi_u[0]) / (2 * np.pi)
        if abs(round(turns)) != 1 or abs(turns - round(turns)) > 1e-6:
            raise UserError(f"{self._origin}: the smooth centreline turns {turns:.3f} times around; a simple "
                            "closed circuit turns exactly once (figure-eight or looped traces are not "
                            "supported)")
        self.turning_rad = 2 * np.pi * round(turns)
        periodic_part = psi_u - self.turning_rad * s / L
        periodic_part[-1] = periodic_part[0]
        self._psi_p = make_interp_spline(s, periodic_part, k=5, bc_type="periodic")
        self._dpsi_p = self._psi_p.derivative()
        self._x = make_interp_spline(s, np.concatenate([x, x[:1]]), k=5, bc_type="periodic")
        self._y = make_interp_spline(s, np.concatenate([y, y[:1]]), k=5, bc_type="periodic")
        self._s_grid = s[:-1]
        self._check_no_crossing()

        # Lateral offset e of each raw point from the smooth line (positive: raw point to the left).
        self.raw_xy = np.zeros((0, 2)) if raw_xy is None else np.asarray(raw_xy, dtype=float)
        if len(self.raw_xy):
            self.raw_s, self.raw_e = self.project(self.raw_xy)
            w_s, e = self.raw_s, self.raw_e
        else:  # analytic: the widths are functions of s already
            self.raw_s = self.raw_e = np.zeros(0)
            w_s, e = self._s_grid[:: max(len(self._s_grid) // 64, 1)], 0.0
        self.smoothing_max_dev_m = float(np.max(np.abs(self.raw_e), initial=0.0))
        self.smoothing_rms_dev_m = float(np.sqrt(np.mean(self.raw_e**2))) if len(self.raw_e) else 0.0
        # The raw edges lie at e + w_left and e - w_right from the smooth line: keep them there.
        wl = np.broadcast_to(raw_w_left_m, w_s.shape) + e
        wr = np.broadcast_to(raw_w_right_m, w_s.shape) - e
        self._w_left = _periodic_pchip(w_s, wl, L)
        self._w_right = _periodic_pchip(w_s, wr, L)
        self._check_widths()

    # ------------------------------------------------------------------ evaluation

    def _wrap(self, s) -> np.ndarray:
        return np.mod(np.asarray(s, dtype=float), self.length_m)

    def curvature(self, s) -> np.ndarray:
        """Centreline curvature C(s), 1/m, positive for left turns."""
        return self._dpsi_p(self._wrap(s)) + self.turning_rad / self.length_m

    def curvature_rate(self, s) -> np.ndarray:
        """dC/ds, 1/m^2."""
        return self._psi_p(self._wrap(s), 2)

    def heading(self, s) -> np.ndarray:
        """Tangent direction psi(s), rad from the x axis, unwrapped: psi(s + L) = psi(s) +/- 2 pi."""
        s = np.asarray(s, dtype=float)
        return self._psi_p(self._wrap(s)) + self.turning_rad * s / self.length_m

    def xy(self, s) -> tuple[np.ndarray, np.ndarray]:
        """Centreline position (x(s), y(s)), m."""
        s = self._wrap(s)
        return self._x(s), self._y(s)

    def w_left(self, s) -> np.ndarray:
        """Usable half-width from the smooth centreline to the left edge, m (> 0)."""
        return self._w_left(self._wrap(s))

    def w_right(self, s) -> np.ndarray:
        """Usable half-width from the smooth centreline to the right edge, m (> 0)."""
        return self._w_right(self._wrap(s))

    def to_xy(self, s, n) -> tuple[np.ndarray, np.ndarray]:
        """Global position of the point at lateral offset n (m, > 0 to the left) from the centreline at s."""
        x, y = self.xy(s)
        psi = self.heading(s)
        n = np.asarray(n, dtype=float)
        return x - n * np.sin(psi), y + n * np.cos(psi)

    def s_grid(self, step_m: float = 1.0) -> np.ndarray:
        """A uniform grid on [0, L) with spacing close to step_m."""
        n = max(int(np.ceil(self.length_m / step_m)), 1)
        return np.arange(n) * (self.length_m / n)

    def project(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Foot points of (x, y) points on the centreline: (s, signed lateral offset n > 0 to the left), m."""
        pts = np.atleast_2d(np.asarray(pts, dtype=float))
        gx, gy = self.xy(self._s_grid)
        _, idx = cKDTree(np.column_stack([gx, gy])).query(pts)
        s, n = self.foot_points(pts, self._s_grid[idx])
        return self._wrap(s), n

    def foot_points(self, pts: np.ndarray, s_start: np.ndarray, max_step_m: float = 1.0,
                    tol_m: float = 1e-11) -> tuple[np.ndarray, np.ndarray]:
        """Newton on the foot-point condition (r(s) - p).T(s) = 0 from s_start, each step at most max_step_m so
        it stays on the branch it starts on: (s, not wrapped into [0, L); lateral offset n > 0 to the left), m."""
        pts = np.atleast_2d(np.asarray(pts, dtype=float))
        s = np.asarray(s_start, dtype=float).copy()
        for _ in range(20):
            x, y = self.xy(s)
            psi, c = self.heading(s), self.curvature(s)
            rx, ry = x - pts[:, 0], y - pts[:, 1]
            tx, ty = np.cos(psi), np.sin(psi)
            f = rx * tx + ry * ty
            fp = 1.0 + c * (-rx * ty + ry * tx)  # d/ds of (r - p).T = 1 + C (r - p).N
            step = np.clip(f / np.where(fp > 0.1, fp, 1.0), -max_step_m, max_step_m)
            s = s - step
            if np.max(np.abs(step)) < tol_m:
                break
        x, y = self.xy(s)
        psi = self.heading(s)
        return s, -(pts[:, 0] - x) * np.sin(psi) + (pts[:, 1] - y) * np.cos(psi)

    # ------------------------------------------------------------------ derived quantities

    def corners(self) -> list[Corner]:
        """Corners: regions where |C| > 1/150 1/m, merged and numbered 1.. by apex position from s = 0."""
        if not hasattr(self, "_corners"):
            self._corners = _find_corners(self)
        return list(self._corners)

    def summary(self) -> dict:
        """The numbers of ``fe-strategy track info --json`` (exactly these keys)."""
        s = self.s_grid(GRID_STEP_M)
        h = self.length_m / len(s)
        c = self.curvature(s)
        width = self.w_left(s) + self.w_right(s)
        return {
            "length_m": round(self.length_m, 3),
            # Rectangle rule on a periodic smooth function: spectrally accurate, an independent check
            # of the construction (it must equal the heading change, +/- 2 pi).
            "total_turning_rad": round(float(np.sum(c) * h), 9),
            "min_radius_m": round(float(1.0 / np.max(np.abs(c))), 3),
            "corners": len(self.corners()),
            "width_min_m": round(float(width.min()), 3),
            "width_mean_m": round(float(width.mean()), 3),
            "width_max_m": round(float(width.max()), 3),
            "smoothing_max_dev_m": round(self.smoothing_max_dev_m, 4),
            "smoothing_rms_dev_m": round(self.smoothing_rms_dev_m, 4),
            "n_points": self.n_points,
        }

    @property
    def direction(self) -> str:
        return "anticlockwise" if self.turning_rad > 0 else "clockwise"

    def __repr__(self) -> str:
        return f"Track({self.name!r}, length_m={self.length_m:.1f}, {self.direction})"

    # ------------------------------------------------------------------ checks

    def _check_no_crossing(self) -> None:
        s = self.s_grid(1.0)
        x, y = self.xy(s)
        hit = find_crossing(np.column_stack([x, y]), s, self.length_m, CROSSING_MIN_SEPARATION_M)
        if hit is not None:
            raise UserError(f"{self._origin}: the smoothed centreline crosses itself near s = {hit[0]:.0f} m "
                            f"and s = {hit[1]:.0f} m; a circuit must not intersect itself")

    def _check_widths(self) -> None:
        s = self.s_grid(GRID_STEP_M)
        wl, wr, c = self.w_left(s), self.w_right(s), self.curvature(s)
        for side, w in (("left", wl), ("right", wr)):
            k = int(np.argmin(w))
            if w[k] <= 0:
                raise UserError(f"{self._origin}: usable {side} half-width is {w[k]:.2f} m at s = {s[k]:.0f} "
                                f"m; it must be > 0 (the smooth centreline lies {abs(w[k]):.2f} m outside "
                                f"the {side} edge: the widths are too small for the deviation of the raw "
                                "points)")
        # Curvilinear coordinates need 1 - n C > 0 everywhere on the track (paper eq. 3).
        inner = np.where(c > 0, wl * c, -wr * c)
        k = int(np.argmax(inner))
        if inner[k] >= 1.0:
            inner_w = wl[k] if c[k] > 0 else wr[k]
            raise UserError(f"{self._origin}: at s = {s[k]:.0f} m the inner edge ({inner_w:.1f} m away) lies "
                            f"beyond the centre of curvature (R = {1 / abs(c[k]):.1f} m); the curvilinear "
                            "coordinates need half-width < radius: reduce the width")


def _periodic_pchip(s: np.ndarray, v: np.ndarray, period: float) -> PchipInterpolator:
    """Monotone (no overshoot) C^1 interpolant, periodic: the data are padded by 3 points each side."""
    order = np.argsort(s, kind="stable")
    s, v = s[order], v[order]
    keep = np.concatenate([[True], np.diff(s) > 1e-6])
    s, v = s[keep], v[keep]
    if len(s) > 1 and s[-1] - s[0] > period - 1e-6:
        s, v = s[:-1], v[:-1]
    pad = min(3, len(s))
    ss = np.concatenate([s[-pad:] - period, s, s[:pad] + period])
    vv = np.concatenate([v[-pad:], v, v[:pad]])
    return PchipInterpolator(ss, vv, extrapolate=True)


def find_crossing(pts: np.ndarray, s: np.ndarray, period: float, min_sep: float):
    """First crossing (or touch) of two segments of the closed polyline ``pts`` that are more than
    ``min_sep`` apart along the path; returns (s_i, s_j) or None."""
    m = len(pts)
    a, b = pts, np.roll(pts, -1, axis=0)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    for i0 in range(0, m, 256):
        i = np.arange(i0, min(i0 + 256, m))
        # bounding boxes first (cheap), then orientation tests on the survivors
        overlap = ((lo[i, None, 0] <= hi[None, :, 0]) & (lo[None, :, 0] <= hi[i, None, 0])
                   & (lo[i, None, 1] <= hi[None, :, 1]) & (lo[None, :, 1] <= hi[i, None, 1]))
        ds = np.abs(s[i, None] - s[None, :])
        di = np.abs(i[:, None] - np.arange(m)[None, :])
        # Neighbouring segments share a vertex; segments close along the path may tangle in noise.
        overlap &= (np.minimum(ds, period - ds) > min_sep) & (np.minimum(di, m - di) > 1)
        ii, jj = np.nonzero(overlap)
        if ii.size == 0:
            continue
        ii = i[ii]
        p, r = a[ii], b[ii] - a[ii]
        q, u = a[jj], b[jj] - a[jj]

        def cross(v, w):
            return v[:, 0] * w[:, 1] - v[:, 1] * w[:, 0]

        d1, d2 = cross(r, q - p), cross(r, q + u - p)
        d3, d4 = cross(u, p - q), cross(u, p + r - q)
        # <= 0: a crossing through a vertex (or a retraced stretch) counts too.
        hit = np.flatnonzero((d1 * d2 <= 0) & (d3 * d4 <= 0))
        if hit.size:
            return float(s[ii[hit[0]]]), float(s[jj[hit[0]]])
    return None


def _find_corners(track: Track) -> list[Corner]:
    s = track.s_grid(GRID_STEP_M)
    h = track.length_m / len(s)
    c = track.curvature(s)
    mask = np.abs(c) > CORNER_CURVATURE_PER_M
    if not mask.any():
        return []
    if mask.all():  # a circle: one corner, the whole lap
        k = int(np.argmax(np.abs(c)))
        return [Corner(1, 0.0, float(s[k]), float(s[-1]), "left" if c[k] > 0 else "right",
                       float(1 / abs(c[k])), float(np.sum(c) * h))]
    # Start the scan on a straight so no region wraps in the index space.
    shift = int(np.flatnonzero(~mask)[0])
    idx = np.roll(np.arange(len(s)), -shift)
    m, cc = mask[idx], c[idx]
    edges = np.diff(np.concatenate([[0], m.astype(int), [0]]))
    runs = [[int(a), int(b)]
            for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True)]
    # |C| > threshold excludes C = 0, so each run has one sign; only same-sign runs are merged.
    merged: list[list[int]] = []
    def joins(a: list[int], b: list[int]) -> bool:
        """Regions a and b (b after a, indices may pass n) form one corner."""
        sign = np.sign(cc[a[0] % len(s)])
        if sign != np.sign(cc[b[0] % len(s)]) or (b[0] - a[1]) * h >= CORNER_MERGE_GAP_M:
            return False
        between = cc[np.arange(a[1], b[0]) % len(s)]
        return bool(np.all(sign * between > -CORNER_MERGE_REVERSE_PER_M))

    for run in runs:
        if merged and joins(merged[-1], run):
            merged[-1][1] = run[1]
        else:
            merged.append(run)
    if len(merged) > 1 and joins(merged[-1], [merged[0][0] + len(s), merged[0][1] + len(s)]):
        merged[0][0] = merged[-1][0] - len(s)
        merged.pop()
    out = []
    for a, b in merged:
        seg = np.arange(a, b) % len(s)
        turn = float(np.sum(cc[seg]) * h)
        if abs(turn) < CORNER_MIN_TURN_RAD:
            continue
        # Apex: the middle of the stretch at the largest |C| (on a constant-radius arc, its middle).
        peak = np.abs(cc[seg])
        on = peak >= (1.0 - APEX_PLATEAU) * peak.max()
        lo = hi = int(np.argmax(peak))
        while lo > 0 and on[lo - 1]:
            lo -= 1
        while hi < len(on) - 1 and on[hi + 1]:
            hi += 1
        k = seg[(lo + hi) // 2]
        out.append((float(s[idx[k]]), float(s[idx[seg[0]]]), float(s[idx[seg[-1]]]), float(cc[k]), turn))
    out.sort(key=lambda r: r[0])
    return [Corner(i + 1, start, apex, end, "left" if ck > 0 else "right", 1.0 / abs(ck), turn)
            for i, (apex, start, end, ck, turn) in enumerate(out)]
