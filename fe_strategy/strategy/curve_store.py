"""The energy curve of a results file: fit its energy-sweep cases (eq. 54a), store it under ``/fits/energy``.

    fitted = fit_file("results/energy_sweep.h5")        # the cases of the file (or case_ids=...)
    store_fit("results/energy_sweep.h5", fitted)        # atomically, next to the cases
    read_stored_fit("results/energy_sweep.h5")          # the curve and its points, or None

The curve's attributes are those of ``fe_strategy.strategy.energy_curve.write_fit`` (coefficients highest power
first, domain_kwh, unconstrained_lap_s, unconstrained_energy_kwh, rmse_s, n_points, degree); the group
also holds the points it was fitted on (``case_ids``, ``energy_cap_kwh`` (inf: no cap), ``energy_used_kwh``,
``lap_time_s``, ``binding``, ``residual_s``), the binding tolerances and the printed formula, so that
``fe-strategy fit`` can print them and ``fe-strategy plot`` draw them without re-reading every case.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fe_strategy.errors import OptionError, UserError
from fe_strategy.ocp.conditions import CONDITION_FIELDS
from fe_strategy.strategy.energy_curve import (
    DEFAULT_BINDING_TOL_KWH,
    DEFAULT_BINDING_TOL_REL,
    FIT_GROUP,
    EnergyCurve,
    FitResult,
    fit_energy_curve,
    read_fit,
    write_fit,
)
from fe_strategy.study import store as results

__all__ = ["FileFit", "fit_file", "has_fit", "read_stored_fit", "store_fit"]

# Case fields that must agree between the points of one curve (all but the energy cap).
_SAME = (*(name for name in CONDITION_FIELDS if name != "energy_cap_kwh"), "car", "track")


@dataclass
class FileFit:
    """A curve with the points behind it (``points`` is None for a curve stored without them)."""

    curve: EnergyCurve
    points: FitResult | None
    case_ids: list[str]
    skipped: list[tuple[str, str]] = field(default_factory=list)   # (case id, why) left out: not results
    binding_tol_kwh: float = DEFAULT_BINDING_TOL_KWH
    binding_tol_rel: float = DEFAULT_BINDING_TOL_REL

    def to_dict(self) -> dict:
        out = {**self.curve.to_dict(), "formula": self.curve.format(), "binding_tol_kwh": self.binding_tol_kwh,
               "binding_tol_rel": self.binding_tol_rel, "points": []}
        if self.points is not None:
            p = self.points
            for i, cid in enumerate(self.case_ids):
                cap = float(p.energy_cap_kwh[i])
                res = float(p.residual_s[i])
                out["points"].append({"case_id": cid, "energy_cap_kwh": cap if math.isfinite(cap) else None,
                                      "energy_used_kwh": float(p.energy_used_kwh[i]),
                                      "lap_time_s": float(p.lap_time_s[i]), "binding": bool(p.binding[i]),
                                      "residual_s": res if math.isfinite(res) else None})
        out["skipped"] = [{"case_id": cid, "why": why} for cid, why in self.skipped]
        return out


def _identity(summary) -> dict:
    fields_ = summary.case_fields()
    ident = {k: fields_.get(k) for k in _SAME}
    car = summary.spec.get("car")
    track = summary.spec.get("track")
    ident["car hash"] = car.get("hash") if isinstance(car, dict) else None
    ident["track data"] = track.get("data_hash") if isinstance(track, dict) else None
    ident["mesh"] = summary.spec.get("mesh")
    return ident


def fit_file(path: str | Path, degree: int = 4, case_ids: list[str] | None = None,
             binding_tol_kwh: float = DEFAULT_BINDING_TOL_KWH,
             binding_tol_rel: float = DEFAULT_BINDING_TOL_REL) -> FileFit:
    """Fit t_lap(E_p) through the results among ``case_ids`` (default: every case of the file).

    Cases that are not results (infeasible, failed) are left out and listed in ``skipped``; caps the car
    did not use up are kept as points but excluded from the fit (``fit_energy_curve``).  Without
    ``case_ids`` every result must share all case fields but the energy cap (one sweep per file).
    """
    if isinstance(degree, bool) or not isinstance(degree, int) or not 1 <= degree <= 10:
        raise OptionError("degree", f"{{option}} {degree!r}: give a whole number in [1, 10]")
    summaries = results.read_summaries(path, case_ids)
    if not summaries:
        raise UserError(f"{path}: no cases to fit; run `fe-strategy sweep energy STUDY.toml --out {path}` first")
    ok = [s for s in summaries if s.ok]
    skipped = [(s.case_id, s.status) for s in summaries if not s.ok]
    if not ok:
        raise UserError(f"{path}: none of the {len(summaries)} cases is a result ({skipped[0][0]}: {skipped[0][1]}); "
                        "nothing to fit")
    first = _identity(ok[0])
    for s in ok[1:]:
        other = _identity(s)
        for key, value in first.items():
            if other[key] != value:
                raise UserError(f"{path}: cases {ok[0].case_id} and {s.case_id} differ in {key} ({value!r} vs "
                                f"{other[key]!r}); an energy curve needs cases that differ only in energy_cap_kwh "
                                "(one sweep per file, or the sweep's own file)")
    caps = [s.spec.get("energy_cap_kwh") for s in ok]
    cap = np.array([math.inf if c is None else float(c) for c in caps])
    used = np.array([s.energy_kwh for s in ok], dtype=float)
    lap = np.array([s.lap_time_s for s in ok], dtype=float)
    fitted = fit_energy_curve(cap, used, lap, degree, binding_tol_kwh, binding_tol_rel, source=str(path))
    return FileFit(fitted.curve, fitted, [s.case_id for s in ok], skipped, binding_tol_kwh, binding_tol_rel)


def store_fit(path: str | Path, fitted: FileFit) -> None:
    """Write the curve and its points under ``/fits/energy`` atomically (the rest of the file is kept)."""
    with results.atomic_update(path) as f:
        if FIT_GROUP in f:
            del f[FIT_GROUP]
        group = write_fit(f.require_group(FIT_GROUP), fitted.curve)
        group.attrs["formula"] = fitted.curve.format()
        group.attrs["binding_tol_kwh"] = float(fitted.binding_tol_kwh)
        group.attrs["binding_tol_rel"] = float(fitted.binding_tol_rel)
        group.attrs["fitted_at"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        group.attrs["case_ids"] = np.array(fitted.case_ids, dtype=object)
        p = fitted.points
        if p is not None:
            group.attrs["energy_cap_kwh"] = np.asarray(p.energy_cap_kwh, dtype=float)
            group.attrs["energy_used_kwh"] = np.asarray(p.energy_used_kwh, dtype=float)
            group.attrs["lap_time_s"] = np.asarray(p.lap_time_s, dtype=float)
            group.attrs["binding"] = np.asarray(p.binding, dtype=np.int8)
            group.attrs["residual_s"] = np.asarray(p.residual_s, dtype=float)


def has_fit(path: str | Path) -> bool:
    with results.open_results(path) as f:
        return FIT_GROUP in f


def _text(value) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def read_stored_fit(path: str | Path) -> FileFit | None:
    """The stored curve and its points; None when the file has no ``/fits/energy``."""
    with results.open_results(path) as f:
        if FIT_GROUP not in f:
            return None
        group = f[FIT_GROUP]
        curve = read_fit(group)
        attrs = group.attrs
        ids = [_text(v) for v in np.ravel(attrs["case_ids"])] if "case_ids" in attrs else []
        points = None
        names = ("energy_cap_kwh", "energy_used_kwh", "lap_time_s", "binding", "residual_s")
        if ids and all(n in attrs for n in names):
            arrays = {n: np.ravel(np.asarray(attrs[n])) for n in names}
            if all(a.size == len(ids) for a in arrays.values()):
                points = FitResult(curve, arrays["energy_cap_kwh"].astype(float),
                                   arrays["energy_used_kwh"].astype(float), arrays["lap_time_s"].astype(float),
                                   arrays["binding"].astype(bool), arrays["residual_s"].astype(float))
        tol_kwh = float(attrs.get("binding_tol_kwh", DEFAULT_BINDING_TOL_KWH))
        tol_rel = float(attrs.get("binding_tol_rel", DEFAULT_BINDING_TOL_REL))
    return FileFit(curve, points, ids, [], tol_kwh, tol_rel)


def fit_sweep(result, degree: int = 4):
    """Fit and store the energy curve of an energy sweep's run (``study.sweep.SweepRun``) in its file:
    sets ``result.fit`` or, when the points cannot carry a fit, ``result.fit_error``; returns ``result``."""
    if result.sweep.kind != "energy":
        return result
    try:
        result.fit = fit_file(result.path, degree=degree, case_ids=result.sweep.case_ids)
        store_fit(result.path, result.fit)
    except UserError as exc:
        result.fit, result.fit_error = None, str(exc)
    return result
