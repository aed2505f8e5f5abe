"""The results file (HDF5): one group per solved case, written atomically, read back for show/plot/export.

Layout (docs/study-runner.md has the full schema)::

    /                       attrs: format, format_version, package_version, study_name
    /cases/<case_id>        attrs: spec_json, spec_hash, problem_hash, status, message, lap_time_s, ...
    /cases/<case_id>/<channel>    one value per node (N, or N x 4 for the wheels), attr units
    /fits/...               reserved for fe_strategy.strategy.energy_curve (write_fit / read_fit); always preserved

Every write builds a new file next to the old one (a copy of everything in it, plus the new case) and
renames it into place with ``os.replace``: a crash or Ctrl-C at any moment leaves either the old file or
the new one, never a half-written one, and the cases already solved survive.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import math
import os
import stat
import tempfile
import time
from collections.abc import Iterable
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fe_strategy.errors import UserError
from fe_strategy.ocp.sensitivity import BY_NAME, SENSITIVITY_UNITS
from fe_strategy.ocp.solution import CHANNELS, RENAMED_CHANNELS, LapSolution, SolveStats, start_spread_s
from fe_strategy.version import __version__

#: Value of the root attribute ``format``: how ``show``/``plot`` recognise one of our files.
FORMAT = "fe-strategy results"
#: Layout version of the file; a reader refuses files of a newer layout.
FORMAT_VERSION = 1
#: Version of the physics (vehicle, tyre, battery and thermal model, OCP formulation).  It is part of every
#: case's spec hash: bump it whenever a change to fe_strategy/model or fe_strategy/ocp changes what a solve
#: returns, so that `fe-strategy solve` re-solves cases stored by the old model instead of reusing them.
MODEL_VERSION = "1"

CASES_GROUP = "cases"
FITS_GROUP = "fits"
#: Dataset of the quadrature weights of nodes 1..N-1 (m): lap integrals of a stored solution.
WEIGHTS_DATASET = "quadrature_weights"
#: Statuses whose trajectories are results (shown, plotted, used as warm starts).
OK_STATUSES = ("optimal", "acceptable")
#: A stored case with this status and the same spec hash is not solved again (unless --force).
FINAL_STATUSES = ("optimal",)
#: The lap figures stored as attributes (NaN for a case that is not a result, or from a file written before
#: the figure was added): LapSolution properties, each unit in its name.
HEADLINE = ("lap_time_s", "energy_kwh", "regen_kwh", "propel_kwh", "regen_front_kwh", "regen_rear_kwh",
            "friction_brake_kwh", "delta_t_k", "peak_heat_kw")
# Points on which a track's curvature and widths enter its fingerprint (a fixed grid: the hash does not
# depend on the mesh).
TRACK_SAMPLES = 4096


# ----------------------------------------------------------------------------------------------------
# Units


def channel_units(name: str) -> str:
    """Unit of a solution channel (``?`` for a channel the unit tables do not know yet)."""
    return CHANNELS.get(name) or "?"


def channel_order(names: Iterable[str]) -> list[str]:
    """CHANNELS order first, then anything else alphabetically."""
    names = list(names)
    known = [n for n in CHANNELS if n in names]
    return known + sorted(n for n in names if n not in known)


# ----------------------------------------------------------------------------------------------------
# Fingerprints and hashes


def _sha(payload: Any) -> str:
    text = json.dumps(payload, sort_keys=True, default=str, allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def track_fingerprint(track, ref: str) -> dict[str, Any]:
    """The track as stored with a case: its name, where it came from, its summary and a data hash.

    The data hash covers the curvature and both widths sampled on a fixed grid of TRACK_SAMPLES points
    (rounded far below anything physical, so it does not depend on the last bit of a spline evaluation).
    """
    s = np.arange(TRACK_SAMPLES) * (float(track.length_m) / TRACK_SAMPLES)
    data = np.concatenate([[round(float(track.length_m), 6)],
                           np.round(np.asarray(track.curvature(s), dtype=float), 10),
                           np.round(np.asarray(track.w_left(s), dtype=float), 7),
                           np.round(np.asarray(track.w_right(s), dtype=float), 7)])
    return {"name": track.name, "title": getattr(track, "title", ""), "ref": ref, **track.summary(),
            "data_hash": hashlib.sha256(np.ascontiguousarray(data).tobytes()).hexdigest()[:20]}


def _mesh_dict(mesh) -> dict:
    return dataclasses.asdict(mesh) if dataclasses.is_dataclass(mesh) else dict(vars(mesh))


def _phase_dicts(phases) -> list[dict]:
    return [dataclasses.asdict(p) if dataclasses.is_dataclass(p) else dict(vars(p)) for p in phases]


def problem_hash(track_fp: dict, car, mesh, phases) -> str:
    """Identity of a LapProblem (track, car, mesh, phases): cases sharing it share one NLP build."""
    return _sha({"track": track_fp["data_hash"], "car": car.content_hash(), "mesh": _mesh_dict(mesh),
                 "phases": _phase_dicts(phases)})


def case_spec(case, study, track_fp: dict) -> dict[str, Any]:
    """The resolved case as stored in ``spec_json``: every case field at top level, the track and the car
    as objects (the car's ``summary()``, with mass_kg), the mesh, the phases and the study."""
    overrides = getattr(case, "car_overrides", None)  # a sweep of car parameters sets them per case
    overrides = study.spec.car_overrides if overrides is None else overrides
    return {"case_id": case.case_id, **case.fields, "track": track_fp, "car": case.car.summary(),
            "car_ref": case.car_ref, "car_overrides": dict(overrides), "mesh": _mesh_dict(study.mesh),
            "phases": _phase_dicts(case.phases), "study": study.name}


def spec_hash(case, study, track_fp: dict) -> str:
    """Hash of everything a solve depends on: the resolved case fields, the track data, the car's
    content hash, the mesh, the phases and the model and package versions.  Not the case id: renaming a
    case re-solves it, changing it never reuses an old result."""
    fields = {k: v for k, v in case.fields.items() if k != "car"}
    return _sha({"case": fields, "track": track_fp, "car": case.car.content_hash(), "mesh": _mesh_dict(study.mesh),
                 "phases": _phase_dicts(case.phases), "model_version": MODEL_VERSION,
                 "package_version": __version__})


# ----------------------------------------------------------------------------------------------------
# Summaries


def headline(solution) -> dict[str, float]:
    """The lap figures of a solution (NaN for any that cannot be computed)."""
    out = {}
    for key in HEADLINE:
        try:
            value = float(getattr(solution, key))
        except Exception:  # a partial trajectory of a failed solve may lack a channel
            value = float("nan")
        out[key] = value if math.isfinite(value) else float("nan")
    return out


def _num(value) -> float | None:
    """JSON has no NaN: a figure that is not a result is null."""
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None


@dataclass
class CaseSummary:
    """One stored case: status, lap figures (NaN unless ok), solve statistics and the resolved spec."""

    case_id: str
    status: str
    message: str
    lap_time_s: float
    energy_kwh: float
    regen_kwh: float
    propel_kwh: float
    regen_front_kwh: float          # RESS-side, through the front MGU (0 without one)
    regen_rear_kwh: float           # RESS-side, through the rear MGU (pedal and paddle)
    friction_brake_kwh: float       # dissipated in the friction brakes, at the wheels
    delta_t_k: float
    peak_heat_kw: float
    solve_time_s: float
    iterations: int
    n_variables: int
    spec: dict = field(default_factory=dict)
    spec_hash: str = ""
    problem_hash: str = ""
    ipopt_status: str = ""
    warm_start_from: str = ""
    index: int = 0
    has_trajectory: bool = False
    resolves: list = field(default_factory=list)   # re-solves that replaced the lap: kind, from, before_s, after_s
    starts: list = field(default_factory=list)     # the cold starts' outcomes: line, status, lap_time_s
    sensitivity: dict = field(default_factory=dict)  # d(lap time)/d(parameter), s per unit (ocp.sensitivity)
    copied_from: str = ""           # "study/case": the same case (spec hash), solved in a batch's earlier study

    @property
    def start_spread_s(self) -> float | None:
        return start_spread_s(self.starts)

    @property
    def guess_spread_s(self) -> float | None:
        return start_spread_s(self.starts, "guess_lap_time_s")

    @property
    def ok(self) -> bool:
        return self.status in OK_STATUSES

    def case_fields(self) -> dict[str, Any]:
        from fe_strategy.study.spec import case_field_names

        fields_ = {k: self.spec.get(k) for k in case_field_names() if k != "car"}
        car = self.spec.get("car")
        fields_["car"] = car.get("name") if isinstance(car, dict) else car
        track = self.spec.get("track")
        fields_["track"] = track.get("name") if isinstance(track, dict) else track
        return fields_

    def to_json(self) -> dict[str, Any]:
        """The object of `fe-strategy show --json`: figures (null unless the case is a result), solve
        statistics and the case fields."""
        ok = self.ok
        out: dict[str, Any] = {"case_id": self.case_id, "status": self.status, "message": self.message}
        for key in HEADLINE:
            out[key] = _num(getattr(self, key)) if ok else None
        out["solve_time_s"] = _num(self.solve_time_s)
        out["iterations"] = int(self.iterations)
        out["n_variables"] = int(self.n_variables)
        out["warm_start_from"] = self.warm_start_from or None
        out["copied_from"] = self.copied_from or None
        out["resolves"] = list(self.resolves)
        out["cold_starts"] = list(self.starts)
        out["start_spread_s"] = _num(self.start_spread_s)
        out["guess_spread_s"] = _num(self.guess_spread_s)
        if ok:
            out["sensitivity"] = {name: {"value": _num(value), "unit": SENSITIVITY_UNITS.get(name, "")}
                                  for name, value in self.sensitivity.items()}
        out.update(self.case_fields())
        return out

    def sensitivity_rows(self) -> list[tuple[str, float, str, float, str]]:
        """(name, s per unit, unit, s per typical change, the change in words), largest effect first."""
        rows = [(name, value, SENSITIVITY_UNITS.get(name, ""), value * BY_NAME[name].typical_change,
                 BY_NAME[name].typical_text) for name, value in self.sensitivity.items() if name in BY_NAME]
        return sorted(rows, key=lambda r: -abs(r[3]))


# ----------------------------------------------------------------------------------------------------
# Opening and checking


def _not_ours(path) -> UserError:
    return UserError(f"{path}: an HDF5 file but not an fe-strategy results file (no /{CASES_GROUP} group or "
                     "'format' attribute); give a file written by `fe-strategy solve`")


def _check_open_file(f, path) -> None:
    fmt = f.attrs.get("format")
    if isinstance(fmt, bytes):
        fmt = fmt.decode()
    if fmt != FORMAT or CASES_GROUP not in f:
        raise _not_ours(path)
    version = int(f.attrs.get("format_version", 0))
    if version > FORMAT_VERSION:
        raise UserError(f"{path}: results format version {version} is newer than this fe-strategy reads "
                        f"({FORMAT_VERSION}); update fe-strategy")


def check_results_file(path: str | Path, must_exist: bool = True) -> bool:
    """UserError unless ``path`` is one of our results files; False when it is absent and need not exist."""
    import h5py

    path = Path(path)
    if not path.exists():
        if must_exist:
            raise UserError(f"{path}: no such file; give a results file (.h5) written by `fe-strategy solve`")
        return False
    if path.is_dir():
        raise UserError(f"{path}: is a directory; give a results file (.h5)")
    try:
        if not h5py.is_hdf5(path):
            raise UserError(f"{path}: not an HDF5 file; give a results file (.h5) written by `fe-strategy solve`")
        with h5py.File(path, "r") as f:
            _check_open_file(f, path)
    except OSError as exc:
        raise UserError(f"{path}: cannot be read as HDF5 ({exc})") from None
    return True


@contextmanager
def open_results(path: str | Path):
    """Our results file, open read-only (UserError if it is missing, not HDF5 or not ours)."""
    import h5py

    check_results_file(path)
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise UserError(f"{path}: cannot be read as HDF5 ({exc})") from None
    try:
        yield f
    finally:
        f.close()


def _attr(group, name, default=None):
    value = group.attrs.get(name, default)
    if isinstance(value, bytes):
        value = value.decode()
    if isinstance(value, np.generic):
        value = value.item()
    return value


def _summary_from_group(group, case_id: str) -> CaseSummary:
    try:
        spec = json.loads(_attr(group, "spec_json", "{}") or "{}")
    except json.JSONDecodeError:
        spec = {}
    try:
        resolves = json.loads(_attr(group, "resolves_json", "[]") or "[]")
        starts = json.loads(_attr(group, "starts_json", "[]") or "[]")
        sensitivity = json.loads(_attr(group, "sensitivity_json", "{}") or "{}")
    except json.JSONDecodeError:
        resolves, starts, sensitivity = [], [], {}
    return CaseSummary(
        case_id=case_id, status=str(_attr(group, "status", "failed")), message=str(_attr(group, "message", "")),
        **{k: float(_attr(group, k, float("nan"))) for k in HEADLINE},
        solve_time_s=float(_attr(group, "solve_time_s", float("nan"))),
        iterations=int(_attr(group, "iterations", 0)), n_variables=int(_attr(group, "n_variables", 0)),
        spec=spec, spec_hash=str(_attr(group, "spec_hash", "")), problem_hash=str(_attr(group, "problem_hash", "")),
        ipopt_status=str(_attr(group, "ipopt_status", "")), warm_start_from=str(_attr(group, "warm_start_from", "")),
        index=int(_attr(group, "index", 0)), has_trajectory="s" in group, resolves=resolves, starts=starts,
        sensitivity=sensitivity, copied_from=str(_attr(group, "copied_from", "")))


def case_ids(path: str | Path) -> list[str]:
    """Case ids in the file, in study order (the ``index`` attribute, then by id)."""
    return [s.case_id for s in read_summaries(path)]


def read_summaries(path: str | Path, ids: Iterable[str] | None = None) -> list[CaseSummary]:
    """Summaries of the stored cases (all, in study order, or the given ids in that order)."""
    with open_results(path) as f:
        cases = f[CASES_GROUP]
        if ids is None:
            out = [_summary_from_group(cases[cid], cid) for cid in cases]
            return sorted(out, key=lambda s: (s.index, s.case_id))
        out = []
        for cid in ids:
            if cid not in cases:
                raise _missing_case(path, cid, list(cases))
            out.append(_summary_from_group(cases[cid], cid))
        return out


def _missing_case(path, case_id: str, known: list[str]) -> UserError:
    listing = ", ".join(sorted(known)) if known else "(none)"
    return UserError(f"{path}: case {case_id!r} not found; cases in the file: {listing}")


def read_summary(path: str | Path, case_id: str) -> CaseSummary:
    return read_summaries(path, [case_id])[0]


def stored_hashes(path: str | Path) -> dict[str, tuple[str, str]]:
    """case id -> (spec hash, status) of every stored case; {} when the file does not exist yet."""
    if not check_results_file(path, must_exist=False):
        return {}
    return {s.case_id: (s.spec_hash, s.status) for s in read_summaries(path)}


def load_solution(path: str | Path, case_id: str):
    """A LapSolution rebuilt from the file (channels, stats, conditions; no NLP vectors): for warm starts
    when a study resumes, for plots, sectors and export."""
    with open_results(path) as f:
        cases = f[CASES_GROUP]
        if case_id not in cases:
            raise _missing_case(path, case_id, list(cases))
        g = cases[case_id]
        summ = _summary_from_group(g, case_id)
        if not summ.has_trajectory:
            raise UserError(f"{path}: case {case_id!r} has no trajectory (status {summ.status}: {summ.message})")
        channels = {RENAMED_CHANNELS.get(name, name): np.asarray(g[name][()], dtype=float)
                    for name in g if name != WEIGHTS_DATASET}
        weights = np.asarray(g[WEIGHTS_DATASET][()], dtype=float) if WEIGHTS_DATASET in g else \
            _weights_fallback(channels["s"])
        try:
            stages = json.loads(_attr(g, "stages_json", "[]") or "[]")
            conditions = json.loads(_attr(g, "conditions_json", "{}") or "{}")
        except json.JSONDecodeError:
            stages, conditions = [], {}
        times = {k: float(_attr(g, k, float("nan"))) for k in ("time_in_functions_s", "time_in_solver_s")}
        n_constraints = int(_attr(g, "n_constraints", 0))
    stats = SolveStats(status=summ.status, ipopt_status=summ.ipopt_status, message=summ.message,
                       iterations=summ.iterations, solve_time_s=summ.solve_time_s, n_variables=summ.n_variables,
                       n_constraints=n_constraints, stages=stages, starts=summ.starts, **times)
    return LapSolution(stats=stats, channels=channels, conditions=conditions, quadrature_weights_m=weights,
                       sensitivity=dict(summ.sensitivity))


def _weights_fallback(s: np.ndarray) -> np.ndarray:
    # Rectangle rule on the nodes 1..N-1 (only for files written without the weights dataset).
    return np.diff(np.asarray(s, dtype=float))


# ----------------------------------------------------------------------------------------------------
# Writing


def _new_file_attrs(f, study_name: str | None) -> None:
    f.attrs["format"] = FORMAT
    f.attrs["format_version"] = FORMAT_VERSION
    f.attrs["package_version"] = __version__
    f.attrs["model_version"] = MODEL_VERSION
    if study_name:
        f.attrs["study_name"] = study_name


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def new_file_mode() -> int:
    """The mode a plain new file gets here (mkstemp's files are owner-only)."""
    return 0o666 & ~_umask()


def temp_file_beside(path: Path, what: str) -> Path:
    """An empty temporary file in ``path``'s folder (so that ``os.replace`` onto ``path`` is an atomic
    rename); a folder that cannot be written is one line naming ``what``."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise UserError(f"{path}: cannot write {what} ({exc.strerror})") from None
    os.close(fd)
    return Path(tmp_name)


@contextmanager
def atomic_update(path: str | Path, study_name: str | None = None):
    """Yield a writable h5py.File holding a copy of ``path``'s contents; on success it replaces ``path``.

    The copy is a new file in the same folder (so ``os.replace`` is an atomic rename); it is flushed and
    fsynced before the rename.  On any error (or Ctrl-C) the temporary file is removed and ``path`` is
    untouched.  Copying group by group (rather than the bytes) also drops the space HDF5 would keep for a
    replaced case.
    """
    import h5py

    path = Path(path)
    exists = check_results_file(path, must_exist=False)
    tmp = temp_file_beside(path, "the results file")
    try:
        # mkstemp makes the file owner-only; a results file gets the mode a plain new file would (or keeps
        # the existing file's).
        os.chmod(tmp, stat.S_IMODE(path.stat().st_mode) if exists else new_file_mode())
        with h5py.File(tmp, "w") as dst:
            if exists:
                with h5py.File(path, "r") as src:
                    for key, value in src.attrs.items():
                        dst.attrs[key] = value
                    for name in src:
                        src.copy(src[name], dst, name=name)
            _new_file_attrs(dst, study_name or _attr(dst, "study_name"))
            dst.require_group(CASES_GROUP)
            yield dst
            dst.flush()
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_case(path: str | Path, case_id: str, *, spec: dict, spec_hash: str, problem_hash: str = "",
               solution=None, status: str | None = None, message: str | None = None, index: int = 0,
               warm_start_from: str | None = None, study_name: str | None = None,
               resolves: list[dict] | None = None, copied_from: str | None = None) -> None:
    """Store (or replace) one case atomically; ``solution`` may be None for a solve that raised.
    ``resolves``: the re-solves that replaced the case's lap (kind, from, before_s, after_s);
    ``copied_from``: "study/case" when the solution is that of the same case solved in another study."""
    with atomic_update(path, study_name) as f:
        cases = f[CASES_GROUP]
        if case_id in cases:
            del cases[case_id]
        g = cases.create_group(case_id)
        stats = getattr(solution, "stats", None)
        status = status or (stats.status if stats is not None else "failed")
        message = message if message is not None else (stats.message if stats is not None else "")
        ok = status in OK_STATUSES
        figures = headline(solution) if (solution is not None and ok) else {k: float("nan") for k in HEADLINE}
        attrs = {
            "spec_json": json.dumps(spec, default=str), "spec_hash": spec_hash, "problem_hash": problem_hash,
            "status": status, "message": message or "", "index": int(index),
            **figures,
            "solve_time_s": float(getattr(stats, "solve_time_s", float("nan"))),
            "iterations": int(getattr(stats, "iterations", 0)),
            "n_variables": int(getattr(stats, "n_variables", 0)),
            "n_constraints": int(getattr(stats, "n_constraints", 0)),
            "ipopt_status": str(getattr(stats, "ipopt_status", "")),
            "time_in_functions_s": float(getattr(stats, "time_in_functions_s", float("nan"))),
            "time_in_solver_s": float(getattr(stats, "time_in_solver_s", float("nan"))),
            "stages_json": json.dumps([st.to_dict() for st in getattr(stats, "stages", []) or []], default=str),
            "conditions_json": json.dumps(getattr(solution, "conditions", {}) or {}, default=str),
            "warm_start_from": warm_start_from or "",
            "copied_from": copied_from or "",
            "resolves_json": json.dumps(resolves or [], default=str),
            "starts_json": json.dumps(getattr(stats, "starts", []) or [], default=str),
            "sensitivity_json": json.dumps(getattr(solution, "sensitivity", {}) if ok else {}),
            "package_version": __version__, "model_version": MODEL_VERSION,
            "written_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        for key, value in attrs.items():
            g.attrs[key] = value
        if solution is not None:
            for name in channel_order(solution.channels):
                data = np.asarray(solution.channels[name], dtype=float)
                ds = g.create_dataset(name, data=data)
                ds.attrs["units"] = channel_units(name)
            weights = getattr(solution, "quadrature_weights_m", None)
            if weights is not None:
                ds = g.create_dataset(WEIGHTS_DATASET, data=np.asarray(weights, dtype=float))
                ds.attrs["units"] = "m"
                ds.attrs["description"] = "quadrature weights of nodes 1..N-1: integral over s = sum(w f[1:])"


# ----------------------------------------------------------------------------------------------------
# Export


def export_columns(channels: dict[str, np.ndarray]) -> list[tuple[str, np.ndarray]]:
    """(header, column) for every channel: ``u [m/s]``; 4-wheel channels as ``normal_load_1 [N]`` ... 4."""
    order = channel_order(channels)
    order = ["s", "t"] + [n for n in order if n not in ("s", "t")]
    cols: list[tuple[str, np.ndarray]] = []
    for name in order:
        data = np.asarray(channels[name], dtype=float)
        unit = channel_units(name)
        if data.ndim == 1:
            cols.append((f"{name} [{unit}]", data))
        else:
            flat = data.reshape(len(data), -1)
            for j in range(flat.shape[1]):
                cols.append((f"{name}_{j + 1} [{unit}]", flat[:, j]))
    return cols


def export_csv(results_path: str | Path, case_id: str, csv_path: str | Path) -> tuple[Path, int, int]:
    """Write every channel of a case against distance and time to CSV; returns (path, rows, columns)."""
    summ = read_summary(results_path, case_id)
    if not summ.ok:
        raise UserError(f"{results_path}: case {case_id!r} is {summ.status} ({summ.message}); it has no result to "
                        "export")
    sol = load_solution(results_path, case_id)
    cols = export_columns(sol.channels)
    csv_path = Path(csv_path)
    n = len(cols[0][1])
    try:
        csv_path.parent.mkdir(parents=True, exist_ok=True)
        with open(csv_path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow([h for h, _ in cols])
            table = np.column_stack([c for _, c in cols])
            for row in table:
                w.writerow([f"{v:.10g}" for v in row])
    except OSError as exc:
        raise UserError(f"{csv_path}: cannot write ({exc.strerror})") from None
    return csv_path, n, len(cols)
