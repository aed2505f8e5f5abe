"""Feasibility inclusion: a lap solved under a tighter limit is feasible under a looser one.

So the best lap can only get faster as a limit is loosened.  The lap OCP has local optima, and a chain's
start decides which one a case lands in; where a case is slower than a case of the same study whose
conditions differ from it only by tighter limits (a lower energy cap, delta-T cap, power limit or
lap-time requirement), the slower case is re-solved warm from the faster one's solution.  The runner
repeats this round by round until no case improves, so the stored lap times are non-increasing in every
limit wherever a re-solve can reach the better optimum, independent of how many workers ran the chains
(each round's re-solves are independent jobs; the best of them replaces the stored case).
"""

from __future__ import annotations

from collections.abc import Iterable

from fe_strategy.ocp.conditions import LIMITS

#: The limits of inclusion: the caps and requirements of ``LapConditions`` and the RESS power limit.
INCLUSION_LIMITS: tuple[str, ...] = (*LIMITS, "power_limit_kw")
#: A case counts as slower than a tighter one when its lap is longer by more than this fraction: above the
#: solver's noise, below what a race engineer would act on (decisions.md, "Inclusion threshold").
INCLUSION_REL_TOL = 1e-5
#: Fields that only label a case (the power mode names the power limit).
LABELS = ("power_mode",)


def _looser_or_equal(loose, tight) -> bool:
    """``loose`` is a limit at least as loose as ``tight`` (None: no limit, the loosest)."""
    if loose is None:
        return True
    return tight is not None and float(tight) <= float(loose)


def is_tighter(tight: dict, loose: dict) -> bool:
    """Whether ``tight``'s conditions differ from ``loose``'s only by tighter limits (at least one)."""
    keys = (set(tight) | set(loose)) - set(LABELS)
    differs = False
    for key in keys:
        a, b = tight.get(key), loose.get(key)
        if a == b:
            continue
        if key not in INCLUSION_LIMITS or not _looser_or_equal(b, a):
            return False
        differs = True
    return differs


def violations(cases: Iterable[tuple[str, str, dict, float]]) -> list[tuple[str, str]]:
    """(slow case, its fastest tighter case) for every case slower than a tighter case of the same
    problem, in a fixed order.  ``cases``: (case id, problem hash, fields, lap time s) of solved cases."""
    cases = list(cases)
    out = []
    for cid, problem, fields, lap in cases:
        faster = [(t_lap, tid) for tid, t_problem, t_fields, t_lap in cases
                  if tid != cid and t_problem == problem and lap > t_lap * (1.0 + INCLUSION_REL_TOL)
                  and is_tighter(t_fields, fields)]
        if faster:
            out.append((cid, min(faster)[1]))
    return out
