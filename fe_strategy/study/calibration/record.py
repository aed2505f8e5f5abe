"""The HDF5 record of a calibration: every evaluation (parameters, per-case quantities, status), and the result.

Layout::

    /                           attrs: format = "fe-strategy calibration", format_version, package_version,
                                       calibration, spec_json, parameters (names, JSON), cases (ids, JSON),
                                       observations (ids, JSON)
    /evaluations/parameters     (E, P) the free parameters' values of each evaluation
    /evaluations/kind           (E,) "point" (the fit's residuals), "fd:<name>" (a finite-difference step
                                     in one parameter), "held_out" (the held-out cases at the optimum)
    /evaluations/cost           (E,) 0.5 * sum of squared residuals in sd ("point" rows; NaN otherwise)
    /evaluations/elapsed_s      (E,) wall time since the calibration started
    /evaluations/<quantity>     (E, C) each lap figure of spec.LAP_QUANTITY_UNITS of every case (NaN: not solved)
    /evaluations/status         (E, C) each case's solve status ("" where it was not solved)
    /evaluations/model          (E, O) each observation's model value, fitted then held-out (attribute
                                       ``observations`` of the root: their ids; NaN where not solved)
    /result                     attrs: result_json (``CalibrationResult.to_dict()``), when the fit finished

The whole file is written again after every batch of solves, into a temporary file in the same folder
renamed over the old one (``os.replace``): an interrupted calibration leaves a complete record of what
it did.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fe_strategy.errors import UserError
from fe_strategy.study.calibration.evaluate import SolveOutcome
from fe_strategy.study.calibration.spec import LAP_QUANTITY_UNITS
from fe_strategy.study.store import new_file_mode, temp_file_beside
from fe_strategy.version import __version__

__all__ = ["FORMAT", "EvaluationRow", "check_record_file", "read_record", "write_record"]

FORMAT = "fe-strategy calibration"
FORMAT_VERSION = 1
QUANTITIES = tuple(LAP_QUANTITY_UNITS)


@dataclass(frozen=True)
class EvaluationRow:
    kind: str
    values: dict[str, float]
    outcomes: dict[str, SolveOutcome]
    cost: float
    elapsed_s: float
    observation_values: tuple[float, ...] = ()    # each observation's model value (NaN: its lap not solved)


def check_record_file(path: Path) -> None:
    """A file at ``path`` that is not a calibration record is someone else's: stop before solving anything."""
    import h5py

    if not path.exists():
        return
    if path.is_dir():
        raise UserError(f"{path}: is a directory; give a file name (.h5) for the calibration record")
    try:
        ours = h5py.is_hdf5(path)
        if ours:
            with h5py.File(path, "r") as f:
                ours = f.attrs.get("format") in (FORMAT, FORMAT.encode())
    except OSError:
        ours = False
    if not ours:
        raise UserError(f"{path}: exists and is not an fe-strategy calibration record; give another --out or "
                        "remove the file")


def _fill(f, names: list[str], case_ids: list[str], observation_ids: list[str], rows: list[EvaluationRow]) -> None:
    g = f.create_group("evaluations")
    n = len(rows)
    g.create_dataset("parameters", data=np.array([[r.values[p] for p in names] for r in rows], dtype=float)
                     .reshape(n, len(names)))
    g.create_dataset("kind", data=np.array([r.kind for r in rows], dtype=object), dtype=_text())
    g.create_dataset("cost", data=np.array([r.cost for r in rows], dtype=float))
    g.create_dataset("elapsed_s", data=np.array([r.elapsed_s for r in rows], dtype=float))
    for q in QUANTITIES:
        data = np.full((n, len(case_ids)), np.nan)
        for i, r in enumerate(rows):
            for j, cid in enumerate(case_ids):
                if cid in r.outcomes:
                    data[i, j] = getattr(r.outcomes[cid], q)
        g.create_dataset(q, data=data).attrs["units"] = LAP_QUANTITY_UNITS[q]
    status = np.array([[r.outcomes[c].status if c in r.outcomes else "" for c in case_ids] for r in rows],
                      dtype=object).reshape(n, len(case_ids))
    g.create_dataset("status", data=status, dtype=_text())
    model = np.array([r.observation_values or (np.nan,) * len(observation_ids) for r in rows], dtype=float)
    g.create_dataset("model", data=model.reshape(n, len(observation_ids)))


def _text():
    import h5py

    return h5py.string_dtype()


def write_record(path: Path, *, name: str, spec_json: str, names: list[str], case_ids: list[str],
                 observation_ids: list[str], rows: list[EvaluationRow], result: dict | None = None) -> Path:
    """Write the record atomically (a temporary file renamed over ``path``)."""
    import h5py

    path = Path(path)
    tmp = temp_file_beside(path, "the calibration record")
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs.update({"format": FORMAT, "format_version": FORMAT_VERSION, "package_version": __version__,
                            "calibration": name, "spec_json": spec_json, "parameters": json.dumps(names),
                            "cases": json.dumps(case_ids), "observations": json.dumps(observation_ids)})
            _fill(f, names, case_ids, observation_ids, rows)
            if result is not None:
                f.create_group("result").attrs["result_json"] = json.dumps(result, default=str)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.chmod(tmp, new_file_mode())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def read_record(path: Path) -> dict:
    """The record as plain Python: names, cases, and per evaluation its kind, parameters, cost, quantities and
    statuses; ``result`` when the fit finished."""
    import h5py

    check_record_file(Path(path))
    with h5py.File(path, "r") as f:
        g = f["evaluations"]
        out = {"name": f.attrs["calibration"], "parameters": json.loads(f.attrs["parameters"]),
               "cases": json.loads(f.attrs["cases"]), "observations": json.loads(f.attrs["observations"]),
               "values": g["parameters"][()], "model": g["model"][()],
               "kind": [k.decode() if isinstance(k, bytes) else k for k in g["kind"][()]],
               "cost": g["cost"][()], "elapsed_s": g["elapsed_s"][()],
               "status": [[s.decode() if isinstance(s, bytes) else s for s in row] for row in g["status"][()]],
               **{q: g[q][()] for q in QUANTITIES}}
        out["result"] = json.loads(f["result"].attrs["result_json"]) if "result" in f else None
    return out
