"""The lap surrogate behind the race DP: lap time, temperature rise, SOC drop and net energy per lap.

    sur = build_surrogate("studies/race/marrakesh_2020.toml")     # surrogate_build; results/<race>_surrogate.h5
    sur = read_surrogate("results/marrakesh_2020_surrogate.h5")
    sur.lap_time_s("race", 1.6)                                   # SurrogateDomainError outside the domain

Physics used to keep the grid small: the lap OCP limits RESS *power*, so without a binding delta-T cap the
optimal lap does not depend on the starting SOC or battery temperature.  The build
(``fe_strategy.strategy.surrogate_build``) therefore

1. solves the lap once per energy cap and power mode (race / attack) with no thermal cap (plus one lap with
   no energy cap: the top of the domain);
2. integrates the battery model (eq. 43-50, ``fe_strategy.model.battery``) along each solved power and speed
   trace for every (SOC0, T0) point of the grid (``BatteryIntegrator.integrate``): temperature rise and SOC drop;
3. solves full OCPs with a delta-T cap only where the rise predicted in step 2 exceeds a cap of the grid;
4. fits (``fit_mode``) smooth tensor-product Legendre polynomials (``TensorPoly``) of lap time and net energy
   against the energy per lap, and physics-structured fits (``PhysicsFit``) of temperature rise and SOC drop
   against (energy, SOC0, T0), with the fitting error (rms and max residual) per output and the domain stored.
   A model is never evaluated outside its domain.

Everything lives in one HDF5 file: the lap solves under ``/cases`` (the study runner's layout, so a build
resumes where it stopped and ``fe-strategy show`` works on it) and the fitted models under ``/surrogate``,
written atomically (temporary file + rename, ``fe_strategy.study.store.atomic_update``).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fe_strategy.errors import UserError
from fe_strategy.strategy.battery_integrator import BatteryIntegrator
from fe_strategy.strategy.surrogate_fit import (
    OUTPUT_UNITS,
    PhysicsFit,
    SurrogateDomainError,
    TensorPoly,
    heat_features,
    model_from_dict,
    pack_curve_table,
)

__all__ = ["OUTPUT_UNITS", "PhysicsFit", "Surrogate", "SurrogateDomainError", "TensorPoly",
           "default_surrogate_path", "fit_mode", "read_surrogate", "store_surrogate", "surrogate_fingerprint"]

SURROGATE_GROUP = "surrogate"
FORMAT = "fe-strategy lap surrogate"
#: 2: delta_t_k and delta_soc are physics-structured fits (PhysicsFit); 1: tensor polynomials.
FORMAT_VERSION = 2
#: Highest degree in SOC0 and T0 of the battery fits of synthetic surrogates (tensor polynomials).
STATE_DEGREE = 4


@dataclass
class Surrogate:
    """Per power mode: ``lap_time_s(E)``, ``energy_kwh(E)`` (net RESS energy), ``delta_t_k(E, SOC0, T0)`` and
    ``delta_soc(E, SOC0, T0)``, E the energy per lap in kWh; optionally delta-T-capped models
    ``capped.<output>(E_cap, dT_cap, SOC0, T0)``.  ``meta``: what it was built from (car, track, ambient ...).
    """

    models: dict[str, dict[str, TensorPoly | PhysicsFit]]
    meta: dict = field(default_factory=dict)
    path: str | None = None

    @property
    def modes(self) -> list[str]:
        """The power modes with models, race first."""
        return [m for m in ("race", "attack") if m in self.models]

    def model(self, mode: str, output: str) -> TensorPoly | PhysicsFit:
        """The fit of one output of one mode (SurrogateDomainError if there is none)."""
        try:
            return self.models[mode][output]
        except KeyError:
            raise SurrogateDomainError(f"surrogate {self.path or ''}: no {output} model for mode {mode!r} (modes: "
                                       f"{', '.join(self.modes)}); add it to [surrogate] modes and rebuild") from None

    def energy_domain(self, mode: str) -> tuple[float, float]:
        """(lowest, highest) energy per lap the mode's lap-time fit holds on, kWh."""
        fit = self.model(mode, "lap_time_s")
        return fit.lo[0], fit.hi[0]

    def state_domain(self, mode: str) -> tuple[tuple[float, float], tuple[float, float]]:
        """((SOC low, high), (T low, high in degC)) the mode's battery fits hold on."""
        fit = self.model(mode, "delta_t_k")
        return (fit.lo[1], fit.hi[1]), (fit.lo[2], fit.hi[2])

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
        rise, drop = self.model(mode, "delta_t_k"), self.model(mode, "delta_soc")
        if isinstance(rise, PhysicsFit) and isinstance(drop, PhysicsFit) and rise.soc_fit is not None:
            e, s, t = rise.check(energy_kwh, soc0, t_batt0_c)
            drop.check(e, s, t)
            ds = rise.soc_fit.evaluate(e, s, t)
            d_t = np.einsum("...k,...k->...", heat_features(rise.feature_curves, s, t, ds), rise.coef_at(e))
            ds_out = drop.evaluate(e, s, t) if drop is not rise.soc_fit else ds
            return d_t, ds_out
        return rise(energy_kwh, soc0, t_batt0_c), drop(energy_kwh, soc0, t_batt0_c)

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
        models = {mode: {k: model_from_dict(d) for k, d in outs.items()} for mode, outs in data["models"].items()}
        for outs in models.values():       # the rise's SOC-drop fit is the stored SOC-drop model: one object
            rise, drop = outs.get("delta_t_k"), outs.get("delta_soc")
            if isinstance(rise, PhysicsFit) and isinstance(drop, PhysicsFit) and rise.soc_fit is not None \
                    and np.array_equal(rise.soc_fit.coef, drop.coef):
                rise.soc_fit = drop
        return cls(models, data.get("meta", {}), path)


def fit_mode(name: str, energy_kwh, lap_time_s, net_kwh, soc0, t0, delta_t, delta_soc, degree_energy: int = 4,
             battery: BatteryIntegrator | None = None):
    """Fit the four models of one power mode from uncapped solves.

    ``energy_kwh``, ``lap_time_s``, ``net_kwh``: (n,) per solve; ``soc0`` (a,), ``t0`` (b,) the grid;
    ``delta_t``, ``delta_soc``: (n, a, b) from ``BatteryIntegrator.integrate``.  With ``battery`` (the build) the
    battery outputs are ``PhysicsFit``s on that car's curves; without it (synthetic surrogates in the tests)
    tensor polynomials of degree (3, STATE_DEGREE, STATE_DEGREE).
    """
    e = np.asarray(energy_kwh, dtype=float)
    # At least one residual degree of freedom in the energy, so the fitting error means something.
    deg_e = max(1, min(degree_energy, e.size - 2))
    models = {
        "lap_time_s": TensorPoly.fit(f"{name}.lap_time_s", ("energy_kwh",), e[:, None], lap_time_s, (deg_e,),
                                     non_increasing=True),
        "energy_kwh": TensorPoly.fit(f"{name}.energy_kwh", ("energy_kwh",), e[:, None], net_kwh, (1,)),
    }
    if battery is not None:
        curves = pack_curve_table(battery)
        drop = PhysicsFit.fit(f"{name}.delta_soc", "delta_soc", e, soc0, t0, delta_soc, curves)
        models["delta_t_k"] = PhysicsFit.fit(f"{name}.delta_t_k", "delta_t_k", e, soc0, t0, delta_t, curves, drop)
        models["delta_soc"] = drop
        return models
    grid_e, grid_s, grid_t = np.meshgrid(e, np.asarray(soc0, float), np.asarray(t0, float), indexing="ij")
    x3 = np.column_stack([grid_e.ravel(), grid_s.ravel(), grid_t.ravel()])
    inputs3 = ("energy_kwh", "soc0", "t_batt0_c")
    deg3 = (min(deg_e, 3), STATE_DEGREE, STATE_DEGREE)
    models["delta_t_k"] = TensorPoly.fit(f"{name}.delta_t_k", inputs3, x3, np.ravel(delta_t), deg3)
    models["delta_soc"] = TensorPoly.fit(f"{name}.delta_soc", inputs3, x3, np.ravel(delta_soc), deg3)
    return models


def default_surrogate_path(spec, mesh_intervals: int | None = None, coarse: bool = False) -> Path:
    """results/<race>_surrogate.h5 ([surrogate] output, relative to the working folder); _coarse for the coarse
    grid (``SurrogateSpec.coarse``), _k<K> with K."""
    if spec.surrogate.output and mesh_intervals is None and not coarse:
        return Path(spec.surrogate.output)
    suffix = ("_coarse" if coarse else "") + (f"_k{mesh_intervals}" if mesh_intervals is not None else "")
    return Path("results") / f"{spec.name}_surrogate{suffix}.h5"


def surrogate_fingerprint(spec) -> str:
    """Hash of what the surrogate depends on (car, track, ambient, attack power, [surrogate] grid)."""
    payload = {"track": spec.track, "car": spec.car, "t_ambient_c": spec.race.t_ambient_c,
               "soc_start": spec.race.soc_start, "t_batt_start_c": spec.t_batt_start_c,
               "attack_kw": spec.attack.power_kw if spec.attack else None,
               "surrogate": spec.surrogate.model_dump(exclude={"output", "max_capped_solves"})}
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def store_surrogate(path: str | Path, sur: Surrogate, point_data: dict | None = None) -> None:
    """Write ``/surrogate`` atomically (temporary file + rename); the lap solves in ``/cases`` are kept."""
    from fe_strategy.study import store as results

    with results.atomic_update(path) as f:
        if SURROGATE_GROUP in f:
            del f[SURROGATE_GROUP]
        group = f.create_group(SURROGATE_GROUP)
        group.attrs["format"] = FORMAT
        group.attrs["format_version"] = FORMAT_VERSION
        group.attrs["models_json"] = sur.to_json()
        for mode, data in (point_data or {}).items():
            points = group.create_group(f"points/{mode}")
            for name, arr in data.items():
                dataset = points.create_dataset(name, data=np.asarray(arr, dtype=float))
                dataset.attrs["units"] = OUTPUT_UNITS.get(name, "")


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
