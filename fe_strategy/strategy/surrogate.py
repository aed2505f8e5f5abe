"""The lap surrogate behind the race DP: lap time, temperature rise, SOC drop and net energy per lap.

    sur = build_surrogate("studies/race/marrakesh_2020.toml")     # results/marrakesh_2020_surrogate.h5
    sur = read_surrogate("results/marrakesh_2020_surrogate.h5")
    sur.lap_time_s("race", 1.6)                                   # SurrogateDomainError outside the domain

Physics used to keep the grid small: the lap OCP limits RESS *power*, so without a binding delta-T cap the
optimal lap does not depend on the starting SOC or battery temperature.  The build therefore

1. solves the lap once per energy cap and power mode (race / attack) with no thermal cap (plus one lap with
   no energy cap: the top of the domain);
2. integrates the battery model (eq. 43-50, ``fe_strategy.model.battery``) along each solved power and speed
   trace for every (SOC0, T0) point of the grid (``BatteryModel.integrate``): temperature rise and SOC drop;
3. solves full OCPs with a delta-T cap only where the rise predicted in step 2 exceeds a cap of the grid;
4. fits smooth tensor-product Legendre polynomials (``TensorPoly``) of lap time and net energy against the
   energy per lap, and of temperature rise and SOC drop against (energy, SOC0, T0), with the fitting error
   (rms and max residual) per output and the domain stored.  A model is never evaluated outside its domain.

Everything lives in one HDF5 file: the lap solves under ``/cases`` (the study runner's layout, so a build
resumes where it stopped and ``fe-strategy show`` works on it) and the fitted models under ``/surrogate``,
written atomically (temporary file + rename, ``fe_strategy.results.atomic_update``).
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fe_strategy.errors import UserError

__all__ = ["BatteryModel", "PhysicsFit", "Surrogate", "SurrogateDomainError", "TensorPoly", "build_surrogate",
           "default_surrogate_path", "read_surrogate", "surrogate_fingerprint"]

SURROGATE_GROUP = "surrogate"
FORMAT = "fe-strategy lap surrogate"
#: 2: delta_t_k and delta_soc are physics-structured fits (PhysicsFit); 1: tensor polynomials.
FORMAT_VERSION = 2
#: Inputs within this of a domain edge count as on it (round-off of sums on the DP grid).
DOMAIN_TOL = 1e-6
#: Two uncapped solves whose energies differ by less than this are one point of the energy fit, kWh.
SAME_POINT_KWH = 1e-4
#: A cap counts as binding when the lap used it to within this, kWh.
BINDING_TOL_KWH = 0.005
#: Highest degree in SOC0 and T0 of the battery fits.
STATE_DEGREE = 4
OUTPUT_UNITS = {"lap_time_s": "s", "energy_kwh": "kWh", "delta_t_k": "K", "delta_soc": "-"}
INPUT_UNITS = {"energy_kwh": "kWh", "soc0": "-", "t_batt0_c": "degC", "delta_t_cap_k": "K",
               "energy_cap_kwh": "kWh"}


class SurrogateDomainError(UserError, ValueError):
    """A surrogate evaluated outside the domain it was fitted on."""


# ----------------------------------------------------------------------------------------------------------
# The battery model along a lap


class BatteryModel:
    """Numerical form of the battery model of ``fe_strategy.model.battery`` (eq. 43-50) for one car.

    The SOC curves (OCV, R, dU/dT: cubic B-splines in CasADi) are tabulated once on a dense SOC grid and
    interpolated linearly (difference below 1e-4 of the spline); the rest is the same algebra in numpy.
    """

    def __init__(self, car, t_ambient_c: float, resistance_scale: float = 1.0, cooling_scale: float | None = None):
        import casadi as ca

        from fe_strategy.model import battery as bm

        self.car = car
        table = car.battery_table
        self.soc_grid = np.linspace(float(table["soc"][0]), float(table["soc"][-1]), 4001)
        s = ca.SX.sym("soc")
        f = ca.Function("curves", [s], [bm.open_circuit_voltage(car, s), bm.resistance(car, s, 1.0),
                                        bm.entropic_coefficient(car, s)]).map(self.soc_grid.size)
        ocv, r, dudt = (np.asarray(v).ravel() for v in f(self.soc_grid.reshape(1, -1)))
        self.ocv_v, self.r_ohm, self.dudt_vk = ocv, r * resistance_scale, dudt
        self.t_ambient_k = t_ambient_c + 273.15
        self.cooling_scale = cooling_scale
        self.heat_capacity_jk = float(bm.thermal_mass_jk(car))
        self.capacity_ah = float(bm.pack_capacity_ah(car))
        self._bm = bm

    def cooling_wk(self, speed_ms) -> np.ndarray:
        """h_comb(V) A_b, W/K (eq. 47-50), for speeds in m/s."""
        import casadi as ca

        v = np.atleast_1d(np.asarray(speed_ms, dtype=float))
        return np.asarray(self._bm.cooling_coefficient_wk(self.car, ca.DM(v), self.cooling_scale)).ravel()

    def rates(self, power_w, cooling_wk, soc, t_batt_k):
        """(dSOC/dt [1/s], dT_b/dt [K/s]) of eq. 43-46 and the coulomb count, for RESS power in W."""
        u_oc = np.interp(soc, self.soc_grid, self.ocv_v)
        r = np.interp(soc, self.soc_grid, self.r_ohm)
        dudt = np.interp(soc, self.soc_grid, self.dudt_vk)
        disc = np.maximum(u_oc * u_oc - 4.0 * r * power_w, 1e-4 * u_oc * u_oc)
        current = 2.0 * power_w / (u_oc + np.sqrt(disc))                 # bm.current_a
        q_irr = current * current * r                                     # bm.irreversible_heat_w
        q_rev = -current * t_batt_k * dudt                                # bm.reversible_heat_w
        q_cool = cooling_wk * (t_batt_k - self.t_ambient_k)               # bm.cooling_heat_w
        return -current / (3600.0 * self.capacity_ah), (q_irr + q_rev - q_cool) / self.heat_capacity_jk

    def integrate(self, t_s, power_w, speed_ms, soc0, t_batt0_c) -> tuple[np.ndarray, np.ndarray]:
        """Temperature rise (K) and SOC drop (-) over a power / speed trace, for arrays of (SOC0, T0 in degC).

        Heun's method on the trace's own time nodes (the RESS power and speed are taken piecewise linear).
        Returns arrays of the broadcast shape of ``soc0`` and ``t_batt0_c``.
        """
        t_s, power_w = np.asarray(t_s, dtype=float), np.asarray(power_w, dtype=float)
        h_a = self.cooling_wk(speed_ms)
        if h_a.size == 1:
            h_a = np.full(t_s.size, h_a[0])
        soc0, t0 = np.broadcast_arrays(np.asarray(soc0, dtype=float), np.asarray(t_batt0_c, dtype=float))
        soc, tk = soc0.copy(), t0 + 273.15
        for k in range(t_s.size - 1):
            dt = t_s[k + 1] - t_s[k]
            if dt <= 0:
                continue
            s1, k1 = self.rates(power_w[k], h_a[k], soc, tk)
            s2, k2 = self.rates(power_w[k + 1], h_a[k + 1], soc + dt * s1, tk + dt * k1)
            soc = soc + 0.5 * dt * (s1 + s2)
            tk = tk + 0.5 * dt * (k1 + k2)
        return tk - 273.15 - t0, soc0 - soc

    def constant(self, duration_s: float, power_w: float, speed_ms: float, soc0, t_batt0_c, steps: int = 40):
        """Temperature rise and SOC drop over ``duration_s`` at constant power (W) and speed (m/s)."""
        t = np.linspace(0.0, duration_s, steps + 1)
        return self.integrate(t, np.full(t.size, power_w), np.full(t.size, speed_ms), soc0, t_batt0_c)


# ----------------------------------------------------------------------------------------------------------
# Smooth fits


@dataclass
class TensorPoly:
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

    @classmethod
    def fit(cls, name: str, inputs: tuple[str, ...], x: np.ndarray, y: np.ndarray, degrees: tuple[int, ...]):
        """Least-squares fit of y (n,) on points x (n, d); degrees are lowered to the distinct values per input."""
        x = np.atleast_2d(np.asarray(x, dtype=float))
        y = np.asarray(y, dtype=float)
        lo, hi = x.min(axis=0), x.max(axis=0)
        degrees = tuple(int(min(d, np.unique(np.round(x[:, j], 9)).size - 1)) for j, d in enumerate(degrees))
        poly = cls(name, tuple(inputs), degrees, tuple(map(float, lo)), tuple(map(float, hi)), np.zeros(1))
        basis = poly._basis(x)
        coef, *_ = np.linalg.lstsq(basis, y, rcond=None)
        poly.coef = coef
        res = basis @ coef - y
        poly.rmse = float(np.sqrt(np.mean(res**2)))
        poly.max_error = float(np.max(np.abs(res)))
        poly.n_points = int(y.size)
        return poly

    def _basis(self, x: np.ndarray) -> np.ndarray:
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

    def check(self, *args, broadcast: bool = True) -> list[np.ndarray]:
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

    def __call__(self, *args):
        arrays = self.check(*args)
        shape = arrays[0].shape
        x = np.column_stack([a.ravel() for a in arrays])
        out = (self._basis(x) @ self.coef).reshape(shape)
        return float(out) if out.ndim == 0 else out

    def to_dict(self) -> dict:
        return {"name": self.name, "inputs": list(self.inputs), "degrees": list(self.degrees), "lo": list(self.lo),
                "hi": list(self.hi), "coef": [float(c) for c in self.coef], "rmse": self.rmse,
                "max_error": self.max_error, "n_points": self.n_points,
                "units": {"output": OUTPUT_UNITS.get(self.name.split(".")[-1], ""),
                          "inputs": [INPUT_UNITS.get(i, "") for i in self.inputs]}}

    @classmethod
    def from_dict(cls, d: dict) -> TensorPoly:
        return cls(d["name"], tuple(d["inputs"]), tuple(d["degrees"]), tuple(d["lo"]), tuple(d["hi"]),
                   np.asarray(d["coef"], dtype=float), float(d["rmse"]), float(d["max_error"]), int(d["n_points"]))


# ----------------------------------------------------------------------------------------------------------
# Physics-structured fits of the battery outputs (temperature rise, SOC drop)

#: Points of the SOC table of the car's curves stored with a physics fit (linear interpolation of the splines).
CURVE_POINTS = 401
#: Temperature scale of the cooling features, K (keeps the least-squares columns of similar size).
COOL_SCALE_K = 50.0


def _curve_table(battery: BatteryModel) -> dict:
    """The car's pack curves (U_oc, R, dU/dT against SOC; eq. 43-46) on CURVE_POINTS points, for the features."""
    idx = np.linspace(0, battery.soc_grid.size - 1, CURVE_POINTS).round().astype(int)
    return {"soc": battery.soc_grid[idx].tolist(), "ocv_v": battery.ocv_v[idx].tolist(),
            "r_ohm": battery.r_ohm[idx].tolist(), "dudt_vk": battery.dudt_vk[idx].tolist(),
            "capacity_ah": battery.capacity_ah, "t_ambient_c": battery.t_ambient_k - 273.15}


class _Curves:
    def __init__(self, table: dict):
        self.soc = np.asarray(table["soc"], float)
        self.u = np.asarray(table["ocv_v"], float)
        self.r = np.asarray(table["r_ohm"], float)
        self.d = np.asarray(table["dudt_vk"], float)
        self.q = float(table["capacity_ah"])
        self.t_amb = float(table["t_ambient_c"])
        mid = self.soc.size // 2
        self.u_ref, self.r_ref = float(self.u[mid]), float(self.r[mid])

    def at(self, soc):
        """(U/U_ref, R/R_ref, dU/dT in V/K) at SOC (clamped to the table, as BatteryModel does)."""
        return (np.interp(soc, self.soc, self.u) / self.u_ref, np.interp(soc, self.soc, self.r) / self.r_ref,
                np.interp(soc, self.soc, self.d))


def soc_features(curves: _Curves, energy_kwh, soc0) -> np.ndarray:
    """Features of the SOC drop over a lap at net energy E from SOC0 (last axis): the coulomb count of eq. 43 with
    the current of a fixed power trace expanded in R P / U^2, I = (P/U)(1 + RP/U^2 + 2(RP/U^2)^2 + ...), so
    dSOC ~ a1 / U + a2 R / U^3 + a3 R^2 / U^5 + a4 R^3 / U^7, at the lap's mid SOC; plus 1 and SOC0."""
    e, s = np.broadcast_arrays(np.asarray(energy_kwh, float), np.asarray(soc0, float))
    u0 = curves.at(s)[0] * curves.u_ref
    mid = s - 0.5 * e * 1000.0 / (u0 * curves.q)                 # E / (U Q): the SOC drop at the mean voltage
    u, r, _ = curves.at(mid)
    return np.stack([1 / u, r / u**3, r**2 / u**5, r**3 / u**7, np.ones_like(s), s], axis=-1)


def heat_features(curves: _Curves, soc0, t_batt0_c, delta_soc) -> np.ndarray:
    """Features of the temperature rise over a lap (last axis), eq. 44-50 along a fixed power trace at the lap's
    mid SOC: irreversible heat I^2 R ~ R/U^2 (1 + 2RP/U^2 + ...) -> R/U^2, R^2/U^4, R^3/U^6; reversible heat
    -I T dU/dT ~ T dU/dT / U; cooling h_comb A_b (T - T_amb) -> (T - T_amb); a correction (T - T_amb) R/U^2 (heat
    and cooling within the lap), 1 and SOC0."""
    s, t, ds = np.broadcast_arrays(np.asarray(soc0, float), np.asarray(t_batt0_c, float),
                                   np.asarray(delta_soc, float))
    u, r, d = curves.at(s - 0.5 * ds)
    cool = (t - curves.t_amb) / COOL_SCALE_K
    heat = r / u**2
    return np.stack([heat, heat**2, heat**3, (t + 273.15) * d / u, cool, cool * heat, np.ones_like(s), s], axis=-1)


def _lstsq(f: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Least squares with the columns scaled to unit norm (the features differ by orders of magnitude)."""
    norm = np.linalg.norm(f, axis=0)
    norm[norm == 0] = 1.0
    coef, *_ = np.linalg.lstsq(f / norm, y, rcond=None)
    return coef / norm


@dataclass
class PhysicsFit:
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

        self._curves = _Curves(self.curves)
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
        c = _Curves(curves)
        S, T = np.meshgrid(soc0, t0, indexing="ij")
        feats = [cls._features(kind, c, soc_fit, ei, S, T) for ei in e]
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
            loo.append(float(np.max(np.abs(feats[i] @ part._coef_at(e[i]) - values[i]))))
        fit.loo_max_error = max(loo) if loo else math.nan
        return fit

    @staticmethod
    def _features(kind, c: _Curves, soc_fit, e, soc, t) -> np.ndarray:
        if kind == "delta_soc":
            return soc_features(c, np.broadcast_to(e, np.shape(soc)), soc)
        ds = soc_fit._eval(np.broadcast_to(e, np.shape(soc)), soc, t)
        return heat_features(c, soc, t, ds)

    # -- evaluation
    def _coef_at(self, e):
        if self._spline is None:
            return np.broadcast_to(self.coef[0], (*np.shape(e), self.coef.shape[1]))
        return self._spline(np.clip(e, self.energies[0], self.energies[-1]))

    def _eval(self, e, soc, t):
        e, soc, t = np.broadcast_arrays(np.asarray(e, float), np.asarray(soc, float), np.asarray(t, float))
        return np.einsum("...k,...k->...", self._features(self.kind, self._curves, self.soc_fit, e, soc, t),
                         self._coef_at(e))

    check = None   # set below (shares TensorPoly.check)

    def __call__(self, *args):
        e, soc, t = self.check(*args)
        out = self._eval(e, soc, t)
        return float(out) if out.ndim == 0 else out

    def grid(self, *axes) -> np.ndarray:
        """Values on the tensor grid of the 1-D axes (E, SOC0, T0), shape (len(E), len(SOC0), len(T0))."""
        e, soc, t = (np.atleast_1d(a) for a in self.check(*[np.asarray(a, float) for a in axes], broadcast=False))
        out = np.empty((e.size, soc.size, t.size))
        for i, ei in enumerate(e):            # one energy at a time: features are (SOC0, T0, K)
            out[i] = self._eval(ei, soc[:, None], t[None, :])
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


PhysicsFit.check = TensorPoly.check


def _model_from_dict(d: dict):
    return PhysicsFit.from_dict(d) if d.get("kind") == "physics" else TensorPoly.from_dict(d)


@dataclass
class Surrogate:
    """Per power mode: ``lap_time_s(E)``, ``energy_kwh(E)`` (net RESS energy), ``delta_t_k(E, SOC0, T0)`` and
    ``delta_soc(E, SOC0, T0)``, E the energy per lap in kWh; optionally delta-T-capped models
    ``capped.<output>(E_cap, dT_cap, SOC0, T0)``.  ``meta``: what it was built from (car, track, ambient ...).
    """

    models: dict[str, dict[str, TensorPoly]]
    meta: dict = field(default_factory=dict)
    path: str | None = None

    @property
    def modes(self) -> list[str]:
        return [m for m in ("race", "attack") if m in self.models]

    def model(self, mode: str, output: str) -> TensorPoly:
        try:
            return self.models[mode][output]
        except KeyError:
            raise SurrogateDomainError(f"surrogate {self.path or ''}: no {output} model for mode {mode!r} (modes: "
                                       f"{', '.join(self.modes)}); add it to [surrogate] modes and rebuild") from None

    def energy_domain(self, mode: str) -> tuple[float, float]:
        m = self.model(mode, "lap_time_s")
        return m.lo[0], m.hi[0]

    def state_domain(self, mode: str) -> tuple[tuple[float, float], tuple[float, float]]:
        m = self.model(mode, "delta_t_k")
        return (m.lo[1], m.hi[1]), (m.lo[2], m.hi[2])

    def lap_time_s(self, mode: str, energy_kwh):
        """Minimum lap time for an energy per lap (the surrogate of eq. 54a), s."""
        return self.model(mode, "lap_time_s")(energy_kwh)

    def energy_kwh(self, mode: str, energy_kwh):
        """Net RESS energy of the lap, kWh."""
        return self.model(mode, "energy_kwh")(energy_kwh)

    def delta_t_k(self, mode: str, energy_kwh, soc0, t_batt0_c):
        """Battery temperature rise over the lap (eq. 43-50 along the lap), K."""
        return self.model(mode, "delta_t_k")(energy_kwh, soc0, t_batt0_c)

    def delta_soc(self, mode: str, energy_kwh, soc0, t_batt0_c):
        """SOC drop over the lap (coulomb count), -."""
        return self.model(mode, "delta_soc")(energy_kwh, soc0, t_batt0_c)

    def battery_step(self, mode: str, energy_kwh, soc0, t_batt0_c):
        """(temperature rise K, SOC drop -) over the lap; with physics fits the SOC drop is computed once."""
        m_t, m_s = self.model(mode, "delta_t_k"), self.model(mode, "delta_soc")
        if isinstance(m_t, PhysicsFit) and isinstance(m_s, PhysicsFit) and m_t.soc_fit is not None:
            e, s, t = m_t.check(energy_kwh, soc0, t_batt0_c)
            m_s.check(e, s, t)
            ds = m_t.soc_fit._eval(e, s, t)
            d_t = np.einsum("...k,...k->...", heat_features(m_t._curves, s, t, ds), m_t._coef_at(e))
            ds_out = m_s._eval(e, s, t) if m_s is not m_t.soc_fit else ds
            return d_t, ds_out
        return m_t(energy_kwh, soc0, t_batt0_c), m_s(energy_kwh, soc0, t_batt0_c)

    def errors(self) -> dict[str, dict[str, dict[str, float]]]:
        """Fitting error per mode and output: rms and max residual at the stored points, in the output's unit;
        for the physics fits also the largest error at an energy point left out of the E interpolation."""
        return {mode: {name: {"rmse": m.rmse, "max_error": m.max_error, "n_points": m.n_points,
                              "loo_max_error": getattr(m, "loo_max_error", math.nan),
                              "unit": OUTPUT_UNITS.get(name.split(".")[-1], "")}
                       for name, m in outs.items()} for mode, outs in self.models.items()}

    def to_json(self) -> str:
        return json.dumps({"models": {mode: {k: m.to_dict() for k, m in outs.items()}
                                      for mode, outs in self.models.items()}, "meta": self.meta})

    @classmethod
    def from_json(cls, text: str, path: str | None = None) -> Surrogate:
        data = json.loads(text)
        models = {mode: {k: _model_from_dict(d) for k, d in outs.items()} for mode, outs in data["models"].items()}
        for outs in models.values():       # the rise's SOC-drop fit is the stored SOC-drop model: one object
            m_t, m_s = outs.get("delta_t_k"), outs.get("delta_soc")
            if isinstance(m_t, PhysicsFit) and isinstance(m_s, PhysicsFit) and m_t.soc_fit is not None \
                    and np.array_equal(m_t.soc_fit.coef, m_s.coef):
                m_t.soc_fit = m_s
        return cls(models, data.get("meta", {}), path)


def fit_mode(name: str, energy_kwh, lap_time_s, net_kwh, soc0, t0, delta_t, delta_soc, degree_energy: int = 4,
             battery: BatteryModel | None = None):
    """Fit the four models of one power mode from uncapped solves.

    ``energy_kwh``, ``lap_time_s``, ``net_kwh``: (n,) per solve; ``soc0`` (a,), ``t0`` (b,) the grid;
    ``delta_t``, ``delta_soc``: (n, a, b) from ``BatteryModel.integrate``.  With ``battery`` (the build) the
    battery outputs are ``PhysicsFit``s on that car's curves; without it (synthetic surrogates in the tests)
    tensor polynomials of degree (3, STATE_DEGREE, STATE_DEGREE).
    """
    e = np.asarray(energy_kwh, dtype=float)
    # At least one residual degree of freedom in the energy, so the fitting error means something.
    deg_e = max(1, min(degree_energy, e.size - 2))
    models = {
        "lap_time_s": TensorPoly.fit(f"{name}.lap_time_s", ("energy_kwh",), e[:, None], lap_time_s, (deg_e,)),
        "energy_kwh": TensorPoly.fit(f"{name}.energy_kwh", ("energy_kwh",), e[:, None], net_kwh, (1,)),
    }
    if battery is not None:
        curves = _curve_table(battery)
        ds = PhysicsFit.fit(f"{name}.delta_soc", "delta_soc", e, soc0, t0, delta_soc, curves)
        models["delta_t_k"] = PhysicsFit.fit(f"{name}.delta_t_k", "delta_t_k", e, soc0, t0, delta_t, curves, ds)
        models["delta_soc"] = ds
        return models
    grid_e, grid_s, grid_t = np.meshgrid(e, np.asarray(soc0, float), np.asarray(t0, float), indexing="ij")
    x3 = np.column_stack([grid_e.ravel(), grid_s.ravel(), grid_t.ravel()])
    inputs3 = ("energy_kwh", "soc0", "t_batt0_c")
    deg3 = (min(deg_e, 3), STATE_DEGREE, STATE_DEGREE)
    models["delta_t_k"] = TensorPoly.fit(f"{name}.delta_t_k", inputs3, x3, np.ravel(delta_t), deg3)
    models["delta_soc"] = TensorPoly.fit(f"{name}.delta_soc", inputs3, x3, np.ravel(delta_soc), deg3)
    return models


# ----------------------------------------------------------------------------------------------------------
# Building


def default_surrogate_path(spec, mesh_intervals: int | None = None) -> Path:
    """results/<race>_surrogate.h5 ([surrogate] output, relative to the working folder); _k<K> with K."""
    if spec.surrogate.output and mesh_intervals is None:
        return Path(spec.surrogate.output)
    suffix = f"_k{mesh_intervals}" if mesh_intervals is not None else ""
    return Path("results") / f"{spec.name}_surrogate{suffix}.h5"


def surrogate_fingerprint(spec) -> str:
    """Hash of what the surrogate depends on (car, track, ambient, attack power, [surrogate] grid)."""
    payload = {"track": spec.track, "car": spec.car, "t_ambient_c": spec.race.t_ambient_c,
               "soc_start": spec.race.soc_start, "t_batt_start_c": spec.t_batt_start_c,
               "attack_kw": spec.attack.power_kw if spec.attack else None,
               "surrogate": spec.surrogate.model_dump(exclude={"output", "max_capped_solves"})}
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def _value_id(v: float) -> str:
    return f"{float(v):.10g}"


def _study(spec, race_path: Path | None, cases: list[dict], mesh_intervals: int | None):
    from fe_strategy.spec import parse_study, resolve_study

    data: dict[str, Any] = {"name": f"{spec.name}_surrogate", "track": spec.track, "car": spec.car, "cases": cases}
    k = mesh_intervals or spec.surrogate.mesh_intervals
    study = resolve_study(parse_study(data, race_path or "<race>"), race_path, None)
    if k is not None:
        from fe_strategy.ocp.mesh import Mesh

        study.mesh = Mesh(intervals=k, degree=study.mesh.degree)
        study.mesh_intervals_override = k
    return study


@dataclass
class BuildResult:
    surrogate: Surrogate
    path: Path
    solved: int
    reused: int
    failed: list[tuple[str, str]]
    capped_cases: int


def _power_kw(spec, car, mode: str) -> float:
    if mode == "attack" and spec.attack is not None and spec.attack.power_kw is not None:
        return float(spec.attack.power_kw)
    return float(car.power_limit_kw(mode))


def build_surrogate(race_path: str | Path, out: str | Path | None = None, *, workers: int = 1,
                    scheduler: str | None = None, mesh_intervals: int | None = None, problem_factory=None,
                    reporter=None, backend=None, force: bool = False) -> BuildResult:
    """Solve the lap grid (resumable), integrate the battery along it, fit, store under /surrogate."""
    from fe_strategy import results
    from fe_strategy.race_spec import load_race
    from fe_strategy.runner import run_study

    race_path = Path(race_path)
    spec = load_race(race_path)
    sg = spec.surrogate
    out = Path(out) if out is not None else default_surrogate_path(spec, mesh_intervals)
    results.check_results_file(out, must_exist=False)
    owned = None
    if scheduler is not None and backend is None:
        from fe_strategy.parallel import DaskBackend

        backend = owned = DaskBackend(scheduler)
        backend.connect()
        workers = backend.workers
    t_amb = spec.race.t_ambient_c
    soc_ref, t_ref = spec.race.soc_start, spec.t_batt_start_c
    base = {"t_ambient_c": t_amb, "soc0": soc_ref, "t_batt0_c": t_ref}

    # Stage 1: energy cap x power mode, no thermal cap (and one lap with no energy cap per mode).
    car = _study(spec, race_path, [{"id": "probe", **base}], mesh_intervals).cases[0].car
    cases1 = []
    for mode in sg.modes:
        p = _power_kw(spec, car, mode)
        for cap in [None, *sorted(sg.energy_caps_kwh, reverse=True)]:
            cid = f"{mode}_e{'none' if cap is None else _value_id(cap)}"
            cases1.append({"id": cid, "power_limit_kw": p, "energy_cap_kwh": "none" if cap is None else float(cap),
                           **base})
    try:
        study1 = _study(spec, race_path, cases1, mesh_intervals)
        run1 = run_study(study1, out, force=force, workers=workers, problem_factory=problem_factory,
                         reporter=reporter, backend=backend)
        battery = BatteryModel(car, t_amb)
        soc_grid, t_grid = np.asarray(sorted(sg.soc0), float), np.asarray(sorted(sg.t_batt0_c), float)
        S, T = np.meshgrid(soc_grid, t_grid, indexing="ij")
        per_mode: dict[str, dict[str, list]] = {}
        failed = [(s.case_id, f"{s.status}: {s.message}") for s in run1.summaries if not s.ok]
        consistency = []
        for mode in sg.modes:
            pts: dict[str, list] = {k: [] for k in ("cap", "energy", "lap", "dT", "dSOC", "id")}
            for s in run1.summaries:
                if not s.ok or not s.case_id.startswith(f"{mode}_e"):
                    continue
                sol = results.load_solution(out, s.case_id)
                ch = sol.channels
                dT, dS = battery.integrate(ch["t"], ch["power_ress"], ch["u"], S, T)
                own_dt, _ = battery.integrate(ch["t"], ch["power_ress"], ch["u"], np.array(soc_ref), np.array(t_ref))
                consistency.append(float(own_dt) - float(sol.delta_t_k))
                cap = s.spec.get("energy_cap_kwh")
                pts["cap"].append(math.inf if cap is None else float(cap))
                pts["energy"].append(float(s.energy_kwh))
                pts["lap"].append(float(s.lap_time_s))
                pts["dT"].append(dT)
                pts["dSOC"].append(dS)
                pts["id"].append(s.case_id)
            per_mode[mode] = pts

        # Stage 2: delta-T caps where the predicted rise exceeds them.
        cases2 = []
        for mode, pts in per_mode.items():
            p = _power_kw(spec, car, mode)
            for i, cap in enumerate(pts["cap"]):
                if not math.isfinite(cap):
                    continue
                for c in sorted(sg.delta_t_caps_k):
                    for a, b in zip(*np.nonzero(pts["dT"][i] > c), strict=True):
                        cases2.append({"id": f"{mode}_e{_value_id(cap)}_dt{_value_id(c)}_soc{_value_id(soc_grid[a])}"
                                             f"_tb{_value_id(t_grid[b])}", "power_limit_kw": p,
                                       "energy_cap_kwh": cap, "delta_t_cap_k": float(c), "t_ambient_c": t_amb,
                                       "soc0": float(soc_grid[a]), "t_batt0_c": float(t_grid[b])})
        if len(cases2) > sg.max_capped_solves:
            raise UserError(f"{race_path}: surrogate: the predicted temperature rise exceeds the delta-T caps at "
                            f"{len(cases2)} grid points, more than max_capped_solves = {sg.max_capped_solves}; raise "
                            "it, or use fewer / higher delta_t_caps_k")
        run2 = None
        if cases2:
            study2 = _study(spec, race_path, cases2, mesh_intervals)
            run2 = run_study(study2, out, force=force, workers=workers, problem_factory=problem_factory,
                             reporter=reporter, backend=backend)
            failed += [(s.case_id, f"{s.status}: {s.message}") for s in run2.summaries if not s.ok]
    finally:
        if owned is not None:
            owned.close()

    models: dict[str, dict[str, TensorPoly]] = {}
    point_data: dict[str, dict[str, np.ndarray]] = {}
    for mode, pts in per_mode.items():
        if len(pts["energy"]) < 2:
            raise UserError(f"{out}: surrogate: fewer than two solved laps in {mode} mode "
                            f"({', '.join(f'{c} {w}' for c, w in failed[:3]) or 'none solved'}); cannot fit")
        order = np.argsort(pts["energy"])
        keep: list[int] = []
        for i in order:
            # Caps that do not bind are the same lap as the uncapped one: one point.
            if keep and abs(pts["energy"][i] - pts["energy"][keep[-1]]) < SAME_POINT_KWH:
                continue
            keep.append(int(i))
        if len(keep) < 2:
            raise UserError(f"{out}: surrogate: the {mode}-mode laps all use the same energy; give lower energy caps")
        e = np.array([pts["energy"][i] for i in keep])
        models[mode] = fit_mode(mode, e, [pts["lap"][i] for i in keep], e, soc_grid, t_grid,
                                np.array([pts["dT"][i] for i in keep]), np.array([pts["dSOC"][i] for i in keep]),
                                sg.degree_energy, battery)
        point_data[mode] = {"energy_kwh": e, "lap_time_s": np.array([pts["lap"][i] for i in keep]),
                            "delta_t_k": np.array([pts["dT"][i] for i in keep]),
                            "delta_soc": np.array([pts["dSOC"][i] for i in keep])}
    n_capped = 0
    if run2 is not None:
        for mode in per_mode:
            rows = [s for s in run2.summaries if s.ok and s.case_id.startswith(f"{mode}_e")]
            if not rows:
                continue
            x = np.array([[s.spec["energy_cap_kwh"], s.spec["delta_t_cap_k"], s.spec["soc0"], s.spec["t_batt0_c"]]
                          for s in rows], dtype=float)
            n_capped += len(rows)
            inputs = ("energy_cap_kwh", "delta_t_cap_k", "soc0", "t_batt0_c")
            if len(rows) >= 8:
                models[mode]["capped.lap_time_s"] = TensorPoly.fit(f"{mode}.capped.lap_time_s", inputs, x,
                                                                   [s.lap_time_s for s in rows], (2, 1, 1, 1))
                models[mode]["capped.energy_kwh"] = TensorPoly.fit(f"{mode}.capped.energy_kwh", inputs, x,
                                                                   [s.energy_kwh for s in rows], (2, 1, 1, 1))
            point_data[mode]["capped_x"] = x
            point_data[mode]["capped_lap_time_s"] = np.array([s.lap_time_s for s in rows])
    track = study1.track
    meta = {"race": spec.name, "fingerprint": surrogate_fingerprint(spec), "car": car.name, "car_hash":
            car.content_hash(), "track": track.name, "lap_length_m": float(track.length_m), "t_ambient_c": t_amb,
            "mesh_intervals": study1.mesh.intervals, "mesh_degree": study1.mesh.degree,
            "power_kw": {m: _power_kw(spec, car, m) for m in per_mode},
            "battery_consistency_max_k": float(np.max(np.abs(consistency))) if consistency else None,
            "built_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "capped_solves": n_capped,
            "failed": [list(f) for f in failed]}
    sur = Surrogate(models, meta, str(out))
    store_surrogate(out, sur, point_data)
    return BuildResult(sur, out, len(run1.solved) + (len(run2.solved) if run2 else 0),
                       len(run1.reused) + (len(run2.reused) if run2 else 0), failed, n_capped)


def store_surrogate(path: str | Path, sur: Surrogate, point_data: dict | None = None) -> None:
    """Write ``/surrogate`` atomically (temporary file + rename); the lap solves in ``/cases`` are kept."""
    from fe_strategy import results

    with results.atomic_update(path) as f:
        if SURROGATE_GROUP in f:
            del f[SURROGATE_GROUP]
        g = f.create_group(SURROGATE_GROUP)
        g.attrs["format"] = FORMAT
        g.attrs["format_version"] = FORMAT_VERSION
        g.attrs["models_json"] = sur.to_json()
        for mode, data in (point_data or {}).items():
            pg = g.create_group(f"points/{mode}")
            for name, arr in data.items():
                ds = pg.create_dataset(name, data=np.asarray(arr, dtype=float))
                ds.attrs["units"] = OUTPUT_UNITS.get(name, "")


def read_surrogate(path: str | Path) -> Surrogate:
    """The surrogate stored in ``path`` (UserError, one line, when there is none)."""
    import h5py

    path = Path(path)
    if not path.exists():
        raise UserError(f"{path}: no surrogate file; build it with `fe-strategy surrogate build RACE.toml`")
    try:
        with h5py.File(path, "r") as f:
            if SURROGATE_GROUP not in f:
                raise UserError(f"{path}: holds no /surrogate (an interrupted build?); run `fe-strategy surrogate "
                                "build RACE.toml` again to finish it")
            version = int(f[SURROGATE_GROUP].attrs.get("format_version", 1))
            if version != FORMAT_VERSION:
                raise UserError(f"{path}: surrogate format version {version}, this fe-strategy reads version "
                                f"{FORMAT_VERSION}; refit it with `fe-strategy surrogate build RACE.toml` (the stored "
                                "lap solves are reused, nothing is solved again)")
            text = f[SURROGATE_GROUP].attrs["models_json"]
    except OSError as exc:
        raise UserError(f"{path}: not an HDF5 surrogate file ({' '.join(str(exc).split())})") from None
    return Surrogate.from_json(text.decode() if isinstance(text, bytes) else str(text), str(path))
