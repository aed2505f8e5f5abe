"""The sector sheet of one lap: time, energy and lift-and-coast per sector, and the lift points.

Sectors (docs/study-runner.md):

* by corners (default): a boundary at the **exit of every corner** (``Corner.s_end_m`` of
  ``Track.corners()``), plus the start/finish line.  Sector ``Tk`` therefore runs from the exit of the
  previous corner to the exit of corner k: the acceleration out of the previous corner, the straight,
  the lift, the braking zone and corner k itself -- where energy is spent and saved.  The stretch from
  the last corner exit to the line is the sector ``S/F``.
* ``n`` equal sectors: boundaries at k L / n.

Boundaries snap to the nearest node of the solution, and every quantity is a sum over the nodes of its
sector (node 0 belongs to none: the lap is periodic), so the sector times add up to the lap time, the
sector energies to the lap energy, and the regen, propulsion and lift-and-coast figures to the lap's.

A *lift point* is where the drive torque falls to zero and the brake pedal follows before the drive
torque comes back: the driver lifts ahead of a braking zone.  Its coast distance runs to the start of
braking (0 when the driver goes straight from throttle to brake).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from fe_strategy.errors import OptionError, UserError
from fe_strategy.ocp.lap_metrics import TORQUE_TOL_NM  # torques below it count as zero

MAX_SECTORS = 1000
KWH_J = 3.6e6


@dataclass
class LiftPoint:
    s_m: float                  # where the drive torque reaches zero
    speed_kmh: float            # speed there
    brake_s_m: float            # where the brake pedal comes on
    coast_m: float              # brake_s_m - s_m (along the lap)
    sector: str = ""


@dataclass
class Sector:
    number: int
    name: str
    s_start_m: float
    s_end_m: float
    corners: list[int]          # corners whose apex lies in the sector
    time_s: float
    energy_kwh: float           # net RESS energy (propel - regen)
    propel_kwh: float
    regen_kwh: float
    lift_and_coast_m: float
    min_speed_kmh: float
    max_speed_kmh: float
    lift_points: list[LiftPoint] = field(default_factory=list)


@dataclass
class SectorSheet:
    case_id: str
    definition: str             # "corner exits" or "N equal sectors"
    sectors: list[Sector]
    lap_time_s: float
    energy_kwh: float
    propel_kwh: float
    regen_kwh: float
    lift_and_coast_m: float

    @property
    def lift_points(self) -> list[LiftPoint]:
        return [p for sec in self.sectors for p in sec.lift_points]

    def to_dict(self) -> dict:
        return asdict(self)


def corner_boundaries(track) -> list[float]:
    """Sector boundaries of the corner definition: every corner exit in (0, L)."""
    length = float(track.length_m)
    ends = sorted({round(float(c.s_end_m) % length, 6) for c in track.corners()})
    return [e for e in ends if 1e-6 < e < length - 1e-6]


def _sector_names(track, bounds_m: list[float]) -> tuple[list[str], list[list[int]]]:
    """Name of each sector (the corner whose exit ends it, or S/F) and the corners with an apex in it."""
    corners = list(track.corners())
    length = float(track.length_m)
    names, inside = [], []
    for a, b in zip(bounds_m[:-1], bounds_m[1:], strict=True):
        ending = [c for c in corners if abs((float(c.s_end_m) % length) - b) < 1e-3]
        names.append(f"T{ending[0].number}" if ending else "S/F")
        inside.append([c.number for c in corners if a <= float(c.s_apex_m) % length < b])
    return names, inside


def _coast_mask(ch, tol: float) -> np.ndarray:
    return (np.asarray(ch["torque_drive"]) <= tol) & (np.asarray(ch["torque_brake"]) >= -tol)


def lift_points(solution, torque_tol_nm: float = TORQUE_TOL_NM) -> list[LiftPoint]:
    """Lift points of a lap (see the module docstring), in order of distance."""
    ch = solution.channels
    s = np.asarray(ch["s"], dtype=float)
    length = float(s[-1])
    # The last node is the first one again (periodic lap): scan nodes 0..N-2 cyclically.
    m = len(s) - 1
    drive = np.asarray(ch["torque_drive"], dtype=float)[:m]
    brake = np.asarray(ch["torque_brake"], dtype=float)[:m]
    speed = np.asarray(ch["u"], dtype=float)[:m] * 3.6
    on = drive > torque_tol_nm
    braking = brake < -torque_tol_nm
    out = []
    for i in range(m):
        if not (on[i - 1] and not on[i]):
            continue
        # Where the torque crosses the tolerance between the two nodes (linear).
        j0 = (i - 1) % m
        s0, s1 = s[j0], s[i] if i > 0 else length
        d0, d1 = drive[j0], drive[i]
        frac = (d0 - torque_tol_nm) / (d0 - d1) if d0 != d1 else 1.0
        s_lift = float(s0 + np.clip(frac, 0.0, 1.0) * (s1 - s0)) % length
        for k in range(m):
            j = (i + k) % m
            if braking[j]:
                s_brake = float(s[j])
                coast = (s_brake - s_lift) % length
                v = float(speed[j0] + np.clip(frac, 0.0, 1.0) * (speed[i] - speed[j0]))
                out.append(LiftPoint(s_m=s_lift, speed_kmh=v, brake_s_m=s_brake, coast_m=coast))
                break
            if on[j]:
                break  # back on the throttle without braking: a part-lift, not a lift before braking
    return sorted(out, key=lambda p: p.s_m)


def sector_sheet(solution, track=None, n_sectors: int | None = None, case_id: str = "",
                 torque_tol_nm: float = TORQUE_TOL_NM) -> SectorSheet:
    """Per-sector time, energy, regen, propulsion and lift-and-coast of a solved lap."""
    ch = solution.channels
    s = np.asarray(ch["s"], dtype=float)
    length = float(s[-1])
    if n_sectors is not None:
        if isinstance(n_sectors, bool) or not isinstance(n_sectors, int) or not 1 <= n_sectors <= MAX_SECTORS:
            raise OptionError("sectors", f"{{option}}: {n_sectors!r} is not allowed; give a whole number of sectors "
                              f"in [1, {MAX_SECTORS}]")
        bounds = [length * k / n_sectors for k in range(n_sectors + 1)]
        names = [f"S{k + 1}" for k in range(n_sectors)]
        inside = [[] for _ in range(n_sectors)]
        if track is not None:
            _, inside = _sector_names(track, bounds)
        definition = f"{n_sectors} equal sectors"
    else:
        if track is None:
            raise ValueError("the corner sectors need the track")
        bounds = [0.0, *corner_boundaries(track), length]
        names, inside = _sector_names(track, bounds)
        definition = "corner exits"
    # Snap to nodes; a boundary that lands on a node already used merges two sectors.
    idx = [int(np.argmin(np.abs(s - b))) for b in bounds]
    idx[0], idx[-1] = 0, len(s) - 1
    keep = [0] + [k for k in range(1, len(idx)) if idx[k] > idx[k - 1]]
    idx = [idx[k] for k in keep]
    names = [names[k - 1] for k in keep[1:]]
    inside = [inside[k - 1] for k in keep[1:]]

    w = np.asarray(solution.quadrature_weights_m, dtype=float)    # nodes 1..N-1
    sf = np.asarray(ch["sf"], dtype=float)
    t = np.asarray(ch["t"], dtype=float)
    energy = np.asarray(ch["energy_j"], dtype=float)
    drive = np.asarray(ch["power_drive_ress"], dtype=float)
    regen = np.asarray(ch["power_regen_ress"], dtype=float)
    coast = _coast_mask(ch, torque_tol_nm).astype(float)
    speed = np.asarray(ch["u"], dtype=float) * 3.6

    def part(values, a, b):
        # Nodes a+1..b: weights w[a..b-1].
        return float(np.dot(w[a:b], np.asarray(values)[a + 1:b + 1]))

    lifts = lift_points(solution, torque_tol_nm)
    sectors = []
    for k, (a, b) in enumerate(zip(idx[:-1], idx[1:], strict=True)):
        sec = Sector(number=k + 1, name=names[k], s_start_m=float(s[a]), s_end_m=float(s[b]), corners=inside[k],
                     time_s=float(t[b] - t[a]), energy_kwh=float(energy[b] - energy[a]) / KWH_J,
                     propel_kwh=part(drive * sf, a, b) / KWH_J, regen_kwh=part(regen * sf, a, b) / KWH_J,
                     lift_and_coast_m=part(coast, a, b), min_speed_kmh=float(speed[a:b + 1].min()),
                     max_speed_kmh=float(speed[a:b + 1].max()))
        for p in lifts:
            if sec.s_start_m <= p.s_m < sec.s_end_m or (b == idx[-1] and p.s_m >= sec.s_start_m):
                p.sector = sec.name
                sec.lift_points.append(p)
        sectors.append(sec)
    return SectorSheet(case_id=case_id, definition=definition, sectors=sectors,
                       lap_time_s=float(t[-1] - t[0]), energy_kwh=float(energy[-1] - energy[0]) / KWH_J,
                       propel_kwh=sum(x.propel_kwh for x in sectors), regen_kwh=sum(x.regen_kwh for x in sectors),
                       lift_and_coast_m=sum(x.lift_and_coast_m for x in sectors))


def sheet_from_file(results_path, case_id: str, n_sectors: int | None = None) -> SectorSheet:
    """The sector sheet of a stored case (the track is reloaded from the case's spec for the corners)."""
    from fe_strategy.study import store as results

    summ = results.read_summary(results_path, case_id)
    if not summ.ok:
        raise UserError(f"{results_path}: case {case_id!r} is {summ.status} ({summ.message}); it has no lap to "
                        "split into sectors")
    solution = results.load_solution(results_path, case_id)
    track = None
    ref = (summ.spec.get("track") or {}).get("ref") if isinstance(summ.spec.get("track"), dict) else None
    if ref:
        from fe_strategy.data.track import load_track

        try:
            track = load_track(ref)
        except UserError as exc:
            if n_sectors is None:
                raise UserError(f"{results_path}: case {case_id!r}: cannot load its track for the corner sectors "
                                f"({exc}); give a number of equal sectors, --sectors N") from None
    elif n_sectors is None:
        raise UserError(f"{results_path}: case {case_id!r} does not name its track; give a number of equal "
                        "sectors, --sectors N")
    if track is not None and abs(float(track.length_m) - float(solution.channels["s"][-1])) > 1e-3 * track.length_m:
        if n_sectors is None:
            raise UserError(f"{results_path}: case {case_id!r}: its track {ref} has changed since the solve (length "
                            f"{track.length_m:.1f} m, the lap {solution.channels['s'][-1]:.1f} m); give --sectors N")
        track = None
    return sector_sheet(solution, track, n_sectors, case_id)
