"""The smooth fits the lap surrogate is made of, each evaluated inside the box it was fitted on only.

* ``TensorPoly``: a tensor-product Legendre polynomial (lap time and net energy against the energy per lap; the
  battery outputs of synthetic surrogates);
* ``PhysicsFit``: a battery output (temperature rise or SOC drop over a lap) against (E, SOC0, T0), least squares
  on features built from the car's pack curves (``soc_features``, ``heat_features``), the coefficients
  interpolated in E by a cubic spline.

Both raise ``SurrogateDomainError`` outside their box and store themselves as plain dicts (``to_dict``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fe_strategy.errors import UserError
from fe_strategy.strategy.monotone_fit import FLAT_SLOPE, MONOTONE_SAMPLES, least_squares_non_increasing

__all__ = ["DOMAIN_TOL", "INPUT_UNITS", "OUTPUT_UNITS", "FeatureCurves", "PhysicsFit", "SurrogateDomainError",
           "TensorPoly", "heat_features", "model_from_dict", "pack_curve_table", "soc_features"]

#: Inputs within this of a domain edge count as on it (round-off of sums on the DP grid).
DOMAIN_TOL = 1e-6
OUTPUT_UNITS = {"lap_time_s": "s", "energy_kwh": "kWh", "delta_t_k": "K", "delta_soc": "-"}
INPUT_UNITS = {"energy_kwh": "kWh", "soc0": "-", "t_batt0_c": "degC", "delta_t_cap_k": "K",
               "energy_cap_kwh": "kWh"}
#: Points of the SOC table of the car's curves stored with a physics fit (linear interpolation of the splines).
CURVE_POINTS = 401
#: Temperature scale of the cooling features, K (keeps the least-squares columns of similar size).
COOL_SCALE_K = 50.0


class SurrogateDomainError(UserError, ValueError):
    """A surrogate evaluated outside the domain it was fitted on."""


class _BoxDomain:
    """The domain check shared by the fits: every input inside [lo, hi] (to DOMAIN_TOL) and finite."""

    name: str
    inputs: tuple[str, ...]
    lo: tuple[float, ...]
    hi: tuple[float, ...]

    def check(self, *args, broadcast: bool = True) -> list[np.ndarray]:
        """The inputs as float arrays (broadcast together unless told not to); SurrogateDomainError outside."""
        arrays = [np.asarray(a, dtype=float) for a in args]
        arrays = list(np.broadcast_arrays(*arrays)) if broadcast else arrays
        for j, a in enumerate(arrays):
            tol = DOMAIN_TOL * max(1.0, abs(self.hi[j]))
            bad = ~np.isfinite(a) | (a < self.lo[j] - tol) | (a > self.hi[j] + tol)
            if np.any(bad):
                value = float(a[bad].ravel()[0])
                unit = INPUT_UNITS.get(self.inputs[j], "")
                raise SurrogateDomainError(
                    f"surrogate {self.name}: {self.inputs[j]} = {value:.6g} {unit} is outside the fitted domain "
                    f"[{self.lo[j]:.6g}, {self.hi[j]:.6g}] {unit}; the surrogate is not evaluated there (widen the "
                    "[surrogate] grid and rebuild)")
        return arrays


# ----------------------------------------------------------------------------------------------------------
# Tensor-product polynomials


@dataclass
class TensorPoly(_BoxDomain):
    """A tensor-product Legendre polynomial on a box (inputs scaled to [-1, 1]); evaluated inside it only."""

    name: str
    inputs: tuple[str, ...]
    degrees: tuple[int, ...]
    lo: tuple[float, ...]
    hi: tuple[float, ...]
    coef: np.ndarray
    rmse: float = math.nan
    max_error: float = math.nan
    n_points: int = 0
    #: The unconstrained fit's rmse when the fit is constrained non-increasing instead (NaN otherwise).
    free_rmse: float = math.nan

    @classmethod
    def fit(cls, name: str, inputs: tuple[str, ...], x: np.ndarray, y: np.ndarray, degrees: tuple[int, ...],
            non_increasing: bool = False):
        """Least-squares fit of y (n,) on points x (n, d); degrees are lowered to the distinct values per input.
        ``non_increasing`` (one input): where the fit rises somewhere on its domain, the least-squares fit
        with a non-positive slope at MONOTONE_SAMPLES points of the domain instead (a lap time against the
        energy allowed: ``fe_strategy.strategy.monotone_fit``)."""
        x = np.atleast_2d(np.asarray(x, dtype=float))
        y = np.asarray(y, dtype=float)
        lo, hi = x.min(axis=0), x.max(axis=0)
        degrees = tuple(int(min(d, np.unique(np.round(x[:, j], 9)).size - 1)) for j, d in enumerate(degrees))
        poly = cls(name, tuple(inputs), degrees, tuple(map(float, lo)), tuple(map(float, hi)), np.zeros(1))
        basis = poly._basis(x)
        coef, *_ = np.linalg.lstsq(basis, y, rcond=None)
        if non_increasing:
            if len(inputs) != 1:
                raise ValueError("a non-increasing fit has one input")
            slope = poly._slope_basis(MONOTONE_SAMPLES)
            if np.max(slope @ coef) > FLAT_SLOPE:
                poly.free_rmse = float(np.sqrt(np.mean((basis @ coef - y) ** 2)))
                coef = least_squares_non_increasing(basis, y, slope, name)
        poly.coef = coef
        residual = basis @ coef - y
        poly.rmse = float(np.sqrt(np.mean(residual**2)))
        poly.max_error = float(np.max(np.abs(residual)))
        poly.n_points = int(y.size)
        return poly

    def _slope_basis(self, n: int) -> np.ndarray:
        """d/dz of each Legendre basis function at n evenly spaced points of [-1, 1] (one input)."""
        from numpy.polynomial import legendre

        grid = np.linspace(-1.0, 1.0, n)
        unit = np.eye(self.degrees[0] + 1)
        return np.column_stack([legendre.legval(grid, legendre.legder(unit[k])) for k in range(unit.shape[0])])

    def _basis(self, x: np.ndarray) -> np.ndarray:
        """The tensor-product Legendre basis at points x (n, d): (n, number of coefficients)."""
        from numpy.polynomial import legendre

        cols = None
        for j, deg in enumerate(self.degrees):
            width = self.hi[j] - self.lo[j]
            z = np.zeros(x.shape[0]) if width <= 0 else 2.0 * (x[:, j] - self.lo[j]) / width - 1.0
            v = legendre.legvander(z, deg)
            cols = v if cols is None else (cols[:, :, None] * v[:, None, :]).reshape(x.shape[0], -1)
        return cols

    def grid(self, *axes) -> np.ndarray:
        """Values on the tensor grid of 1-D ``axes`` (one per input), shape (len(axis0), len(axis1), ...)."""
        from numpy.polynomial import legendre

        axes = [np.atleast_1d(a) for a in self.check(*[np.asarray(a, dtype=float) for a in axes], broadcast=False)]
        tensor = np.asarray(self.coef).reshape([d + 1 for d in self.degrees])
        for j, a in enumerate(axes):
            width = self.hi[j] - self.lo[j]
            z = np.zeros(a.size) if width <= 0 else 2.0 * (a - self.lo[j]) / width - 1.0
            tensor = np.tensordot(legendre.legvander(z, self.degrees[j]), tensor, axes=([1], [j]))
            tensor = np.moveaxis(tensor, 0, j)
        return tensor

    def __call__(self, *args):
        arrays = self.check(*args)
        shape = arrays[0].shape
        x = np.column_stack([a.ravel() for a in arrays])
        out = (self._basis(x) @ self.coef).reshape(shape)
        return float(out) if out.ndim == 0 else out

    def to_dict(self) -> dict:
        return {"name": self.name, "inputs": list(self.inputs), "degrees": list(self.degrees), "lo": list(self.lo),
                "hi": list(self.hi), "coef": [float(c) for c in self.coef], "rmse": self.rmse,
                "max_error": self.max_error, "n_points": self.n_points, "free_rmse": self.free_rmse,
                "units": {"output": OUTPUT_UNITS.get(self.name.split(".")[-1], ""),
                          "inputs": [INPUT_UNITS.get(i, "") for i in self.inputs]}}

    @classmethod
    def from_dict(cls, d: dict) -> TensorPoly:
        return cls(d["name"], tuple(d["inputs"]), tuple(d["degrees"]), tuple(d["lo"]), tuple(d["hi"]),
                   np.asarray(d["coef"], dtype=float), float(d["rmse"]), float(d["max_error"]), int(d["n_points"]),
                   float(d.get("free_rmse", math.nan)))


# ----------------------------------------------------------------------------------------------------------
# Physics-structured fits of the battery outputs (temperature rise, SOC drop)


def pack_curve_table(battery) -> dict:
    """The car's pack curves (U_oc, R, dU/dT against SOC; eq. 43-46) on CURVE_POINTS of the points the battery
    model's numpy path samples (``BatteryIntegrator``), with the capacity and the ambient: stored with a fit."""
    samples = battery.curve_samples()
    index = np.linspace(0, samples["soc"].size - 1, CURVE_POINTS).round().astype(int)
    return {"soc": samples["soc"][index].tolist(), "ocv_v": samples["ocv_v"][index].tolist(),
            "r_ohm": samples["r_ohm"][index].tolist(), "dudt_vk": samples["dudt_vk"][index].tolist(),
            "capacity_ah": battery.capacity_ah, "t_ambient_c": battery.t_ambient_k - 273.15}


class FeatureCurves:
    """A stored pack-curve table (``pack_curve_table``) for the features, read back; the voltage and resistance are
    given relative to their values at the table's middle SOC."""

    def __init__(self, table: dict):
        self.soc = np.asarray(table["soc"], float)
        self.ocv_v = np.asarray(table["ocv_v"], float)
        self.r_ohm = np.asarray(table["r_ohm"], float)
        self.dudt_vk = np.asarray(table["dudt_vk"], float)
        self.capacity_ah = float(table["capacity_ah"])
        self.t_ambient_c = float(table["t_ambient_c"])
        mid = self.soc.size // 2
        self.ocv_ref_v, self.r_ref_ohm = float(self.ocv_v[mid]), float(self.r_ohm[mid])

    def at(self, soc):
        """(U/U_ref, R/R_ref, dU/dT in V/K) at SOC (held at the table's ends, as the battery's numpy path does)."""
        return (np.interp(soc, self.soc, self.ocv_v) / self.ocv_ref_v,
                np.interp(soc, self.soc, self.r_ohm) / self.r_ref_ohm, np.interp(soc, self.soc, self.dudt_vk))


def soc_features(curves: FeatureCurves, energy_kwh, soc0) -> np.ndarray:
    """Features of the SOC drop over a lap at net energy E from SOC0 (last axis): the coulomb count of eq. 43 with
    the current of a fixed power trace expanded in R P / U^2, I = (P/U)(1 + RP/U^2 + 2(RP/U^2)^2 + ...), so
    dSOC ~ a1 / U + a2 R / U^3 + a3 R^2 / U^5 + a4 R^3 / U^7, at the lap's mid SOC; plus 1 and SOC0."""
    e, s = np.broadcast_arrays(np.asarray(energy_kwh, float), np.asarray(soc0, float))
    u0 = curves.at(s)[0] * curves.ocv_ref_v
    mid = s - 0.5 * e * 1000.0 / (u0 * curves.capacity_ah)       # E / (U Q): the SOC drop at the mean voltage
    u, r, _ = curves.at(mid)
    return np.stack([1 / u, r / u**3, r**2 / u**5, r**3 / u**7, np.ones_like(s), s], axis=-1)


def heat_features(curves: FeatureCurves, soc0, t_batt0_c, delta_soc) -> np.ndarray:
    """Features of the temperature rise over a lap (last axis), eq. 44-50 along a fixed power trace at the lap's
    mid SOC: irreversible heat I^2 R ~ R/U^2 (1 + 2RP/U^2 + ...) -> R/U^2, R^2/U^4, R^3/U^6; reversible heat
    -I T dU/dT ~ T dU/dT / U; cooling h_comb A_b (T - T_amb) -> (T - T_amb); a correction (T - T_amb) R/U^2 (heat
    and cooling within the lap), 1 and SOC0."""
    s, t, ds = np.broadcast_arrays(np.asarray(soc0, float), np.asarray(t_batt0_c, float),
                                   np.asarray(delta_soc, float))
    u, r, d = curves.at(s - 0.5 * ds)
    cool = (t - curves.t_ambient_c) / COOL_SCALE_K
    heat = r / u**2
    return np.stack([heat, heat**2, heat**3, (t + 273.15) * d / u, cool, cool * heat, np.ones_like(s), s], axis=-1)


def _lstsq(features: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Least squares with the columns scaled to unit norm (the features differ by orders of magnitude)."""
    norm = np.linalg.norm(features, axis=0)
    norm[norm == 0] = 1.0
    coef, *_ = np.linalg.lstsq(features / norm, y, rcond=None)
    return coef / norm


@dataclass
class PhysicsFit(_BoxDomain):
    """A battery output (``delta_t_k`` or ``delta_soc``) of one power mode as a function of (E, SOC0, T0).

    At each solved energy point the output over the (SOC0, T0) grid is fitted by least squares on features built
    from the car's own curves (``soc_features``, ``heat_features``: the heat and coulomb terms of eq. 43-50 along
    that lap's power trace, with the trace integrals absorbed in the coefficients).  Between energy points the
    coefficients are interpolated by a cubic spline in E (not-a-knot; a line for two points).  The temperature
    rise evaluates the features at the lap's mid SOC, from the SOC-drop fit ``soc_fit``.  Evaluated inside the
    box ``lo``-``hi`` only (``SurrogateDomainError``).
    """

    name: str
    kind: str                                   # "delta_t_k" or "delta_soc"
    lo: tuple[float, ...]
    hi: tuple[float, ...]
    energies: np.ndarray                        # (n,) energy points, kWh
    coef: np.ndarray                            # (n, K)
    curves: dict
    soc_fit: PhysicsFit | None = None
    rmse: float = math.nan
    max_error: float = math.nan
    loo_max_error: float = math.nan             # leave-one-energy-out maximum error (interior points)
    n_points: int = 0
    inputs: tuple[str, ...] = ("energy_kwh", "soc0", "t_batt0_c")

    def __post_init__(self):
        from scipy.interpolate import CubicSpline

        self.feature_curves = FeatureCurves(self.curves)
        self.energies = np.asarray(self.energies, float)
        self.coef = np.atleast_2d(np.asarray(self.coef, float))
        self._spline = CubicSpline(self.energies, self.coef, axis=0) if self.energies.size > 1 else None

    # -- fitting
    @classmethod
    def fit(cls, name: str, kind: str, energy_kwh, soc0, t0, values, curves: dict,
            soc_fit: PhysicsFit | None = None) -> PhysicsFit:
        """Fit on the grid: ``energy_kwh`` (n,), ``soc0`` (a,), ``t0`` (b,), ``values`` (n, a, b)."""
        e = np.asarray(energy_kwh, float)
        soc0, t0 = np.asarray(soc0, float), np.asarray(t0, float)
        values = np.asarray(values, float)
        feature_curves = FeatureCurves(curves)
        soc_mesh, t_mesh = np.meshgrid(soc0, t0, indexing="ij")
        feats = [cls._features(kind, feature_curves, soc_fit, ei, soc_mesh, t_mesh) for ei in e]
        coef = np.array([_lstsq(f.reshape(-1, f.shape[-1]), v.ravel()) for f, v in zip(feats, values, strict=True)])
        box = ((float(e.min()), float(soc0.min()), float(t0.min())), (float(e.max()), float(soc0.max()),
                                                                     float(t0.max())))
        fit = cls(name, kind, box[0], box[1], e, coef, curves, soc_fit)
        res = np.concatenate([(f @ k - v).ravel() for f, k, v in zip(feats, coef, values, strict=True)])
        fit.rmse, fit.max_error, fit.n_points = float(np.sqrt(np.mean(res**2))), float(np.max(np.abs(res))), res.size
        # Between energy points: refit the spline without each interior point and compare there.
        loo = []
        for i in range(1, e.size - 1):
            keep = np.arange(e.size) != i
            part = cls(name, kind, box[0], box[1], e[keep], coef[keep], curves, soc_fit)
            loo.append(float(np.max(np.abs(feats[i] @ part.coef_at(e[i]) - values[i]))))
        fit.loo_max_error = max(loo) if loo else math.nan
        return fit

    @staticmethod
    def _features(kind, curves: FeatureCurves, soc_fit, e, soc, t) -> np.ndarray:
        """The features of ``kind`` at (E, SOC0, T0); the rise's need the SOC drop from ``soc_fit``."""
        if kind == "delta_soc":
            return soc_features(curves, np.broadcast_to(e, np.shape(soc)), soc)
        ds = soc_fit.evaluate(np.broadcast_to(e, np.shape(soc)), soc, t)
        return heat_features(curves, soc, t, ds)

    # -- evaluation
    def coef_at(self, e):
        """The feature coefficients at energy ``e`` (the spline in E; clamped to the energy points)."""
        if self._spline is None:
            return np.broadcast_to(self.coef[0], (*np.shape(e), self.coef.shape[1]))
        return self._spline(np.clip(e, self.energies[0], self.energies[-1]))

    def evaluate(self, e, soc, t):
        """The output at (E, SOC0, T0) without the domain check (broadcast)."""
        e, soc, t = np.broadcast_arrays(np.asarray(e, float), np.asarray(soc, float), np.asarray(t, float))
        return np.einsum("...k,...k->...", self._features(self.kind, self.feature_curves, self.soc_fit, e, soc, t),
                         self.coef_at(e))

    def __call__(self, *args):
        e, soc, t = self.check(*args)
        out = self.evaluate(e, soc, t)
        return float(out) if out.ndim == 0 else out

    def grid(self, *axes) -> np.ndarray:
        """Values on the tensor grid of the 1-D axes (E, SOC0, T0), shape (len(E), len(SOC0), len(T0))."""
        e, soc, t = (np.atleast_1d(a) for a in self.check(*[np.asarray(a, float) for a in axes], broadcast=False))
        out = np.empty((e.size, soc.size, t.size))
        for i, ei in enumerate(e):            # one energy at a time: features are (SOC0, T0, K)
            out[i] = self.evaluate(ei, soc[:, None], t[None, :])
        return out

    def to_dict(self) -> dict:
        return {"kind": "physics", "name": self.name, "output": self.kind, "inputs": list(self.inputs),
                "lo": list(self.lo), "hi": list(self.hi), "energies": self.energies.tolist(),
                "coef": self.coef.tolist(), "curves": self.curves,
                "soc_fit": self.soc_fit.to_dict() if self.soc_fit is not None else None, "rmse": self.rmse,
                "max_error": self.max_error, "loo_max_error": self.loo_max_error, "n_points": self.n_points,
                "units": {"output": OUTPUT_UNITS.get(self.kind, ""),
                          "inputs": [INPUT_UNITS.get(i, "") for i in self.inputs]}}

    @classmethod
    def from_dict(cls, d: dict) -> PhysicsFit:
        soc_fit = cls.from_dict(d["soc_fit"]) if d.get("soc_fit") else None
        return cls(d["name"], d["output"], tuple(d["lo"]), tuple(d["hi"]), np.asarray(d["energies"], float),
                   np.asarray(d["coef"], float), d["curves"], soc_fit, float(d["rmse"]), float(d["max_error"]),
                   float(d.get("loo_max_error", math.nan)), int(d["n_points"]))


def model_from_dict(d: dict) -> TensorPoly | PhysicsFit:
    """A stored fit read back (``to_dict``'s form)."""
    return PhysicsFit.from_dict(d) if d.get("kind") == "physics" else TensorPoly.from_dict(d)
