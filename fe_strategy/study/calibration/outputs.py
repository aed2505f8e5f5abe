"""Writing fitted values where they belong: a car file with their sources, the width offset into a sidecar."""

from __future__ import annotations

from pathlib import Path

from fe_strategy.data.cars import Car
from fe_strategy.data.toml_writer import dumps, write_atomic
from fe_strategy.data.track import track_sidecar, write_offset_sidecar
from fe_strategy.model.parameters import fitted_car

__all__ = ["car_toml", "fitted_source", "write_fitted_car", "write_fitted_track"]


def fitted_source(file_label: str, observation_ids: list[str]) -> str:
    """The source of a fitted value (PARAMETERS.md: C = calibrated, against which numbers)."""
    return f"C: fitted by {file_label} on {', '.join(observation_ids)}"


def car_toml(car: Car, name: str, description: str, header: str) -> str:
    """A car file of ``car``'s every parameter as ``{ value, source }``, under ``name``."""
    doc: dict = {"name": name, "description": description}
    for section in Car.SECTIONS:
        doc[section] = {}
    for key, item in car.parameters().items():
        section, field = key.split(".", 1)
        doc[section][field] = {"value": item["value"], "source": item["source"]}
    return dumps(doc, header)


def write_fitted_car(car: Car, values: dict[str, float], source: str, path: Path) -> Path:
    """The car with the fitted values written into its own fields (each with ``source``), as a car file."""
    fitted = fitted_car(car, values, source)
    listed = ", ".join(f"{k} = {v:.6g}" for k, v in values.items())
    header = (f"{car.name} with fitted values ({source}).\n"
              f"Written by fe-strategy calibrate; the other values are {car.name}'s.")
    text = car_toml(fitted, path.stem, f"{car.name} with {listed} ({source})", header)
    write_atomic(path, text)
    return path


def write_fitted_track(track_ref: str, offset_m: float, source: str, path: Path) -> Path | None:
    """A copy of the track's sidecar with the fitted width offset; None when the track has no sidecar to copy."""
    sidecar = track_sidecar(track_ref)
    if sidecar is None:
        return None
    return write_offset_sidecar(sidecar, path, offset_m, source)
