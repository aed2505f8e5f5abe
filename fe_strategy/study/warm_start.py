"""Which solved case a case warm-starts from: the warm-start distance between two cases' conditions.

The same power limit first (another limit is always far: its power-limited arcs differ); then the
smallest normalised distance in the other conditions, each difference over its scale as declared in
``fe_strategy.ocp.conditions``, added in quadrature.  A cap compares with what a solved candidate
reached: a candidate whose cap did not bind is the unconstrained lap as far as that cap goes.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

from fe_strategy.ocp.conditions import CAPS, DISTANCE_SCALES, cap_binds

# Warm-start distance: a different power limit is worse than any difference in the other fields.
POWER_MISMATCH = 1000.0
# ... and among different power limits, 1 per this many kW.
POWER_SCALE_KW = 50.0
# A cap present in one case and absent (no cap) in the other.
NONE_VS_VALUE = 1.0




def _number(value) -> float | None:
    if value is None or isinstance(value, bool):
        return None
    try:
        value = float(value)
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None




def _cap_distance(key: str, target, cand, realised) -> float:
    """Distance in one cap between a target case and a candidate, using what the candidate reached.

    A candidate whose cap did not bind (or that had none) is the unconstrained solution as far as this
    cap goes: it is at distance 0 from any target cap it satisfies and from no cap.  Otherwise the
    target cap is compared with what the candidate used (its cap, where it binds).
    """
    scale = DISTANCE_SCALES[key]
    t, c, r = _number(target), _number(cand), _number(realised)
    if r is None:  # not solved yet (planning): compare the caps themselves
        if t is None and c is None:
            return 0.0
        if t is None or c is None:
            return NONE_VS_VALUE
        return abs(t - c) / scale
    binding = cap_binds(key, c, r)
    if not binding and (t is None or r <= t):
        return 0.0
    if t is None:
        return NONE_VS_VALUE
    return abs(t - r) / scale


def case_distance(a: dict, b: dict) -> float:
    """Warm-start distance from case ``a`` (to solve) to case ``b`` (a candidate; 0: the same conditions).

    A different power limit adds POWER_MISMATCH (so the same power limit always comes first) plus 1 per
    POWER_SCALE_KW.  The caps compare with what ``b`` reached when it is solved (``energy_kwh`` and
    ``delta_t_k`` among its fields; see ``_cap_distance``); every other field adds its difference over
    DISTANCE_SCALES; the terms add in quadrature.
    """
    pa, pb = _number(a.get("power_limit_kw")), _number(b.get("power_limit_kw"))
    far = 0.0
    if pa is None or pb is None or abs(pa - pb) > 1e-9:
        far = POWER_MISMATCH + (abs(pa - pb) / POWER_SCALE_KW if pa is not None and pb is not None else 0.0)
    sq = 0.0
    for key, scale in DISTANCE_SCALES.items():
        if key in CAPS:
            sq += _cap_distance(key, a.get(key), b.get(key), b.get(CAPS[key])) ** 2
            continue
        va, vb = _number(a.get(key)), _number(b.get(key))
        if va is None and vb is None:
            continue
        if va is None or vb is None:
            sq += NONE_VS_VALUE**2
        else:
            sq += ((va - vb) / scale) ** 2
    return far + math.sqrt(sq)


def realised_fields(fields_: dict, energy_kwh: float, delta_t_k: float) -> dict:
    """A solved case's fields with what it reached (for case_distance)."""
    return {**fields_, "energy_kwh": energy_kwh, "delta_t_k": delta_t_k}


def nearest_case(target: dict, candidates: Iterable[tuple[str, dict]]) -> str | None:
    """Id of the candidate (id, fields) nearest to ``target`` (the first of equals), or None."""
    best, best_d = None, math.inf
    for case_id, fields_ in candidates:
        d = case_distance(target, fields_)
        if d < best_d - 1e-12:
            best, best_d = case_id, d
    return best
