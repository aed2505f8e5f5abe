"""The race DP on synthetic surrogates (tests/race_synthetic.py): the checks of issue 8, at a coarse grid."""

from __future__ import annotations

import math

import pytest
from race_checks import check_plan, check_verdict
from race_synthetic import heat, lap_time, race_spec, synthetic_surrogate

from fe_strategy.errors import UserError
from fe_strategy.strategy.race import NoPlanError, PlanState, RacePlan, compare_uniform, plan_race_dp, uniform_curve
from fe_strategy.strategy.race.verdict import ENERGY_MARGIN_KWH, SOC_MARGIN, WINDOW_MARGIN_S
from fe_strategy.strategy.stint_plan import plan_race
from fe_strategy.strategy.surrogate import SurrogateDomainError

# The DP fixes the structure, the polish the energies: a coarse grid is enough (fast tests).
COARSE = {"energy_step_kwh": 0.1, "temperature_step_k": 2.0}


@pytest.fixture(scope="module")
def sur():
    return synthetic_surrogate()


@pytest.fixture(scope="module")
def free_plan(sur):
    return plan_race_dp(race_spec(), sur, **COARSE)


def test_uniform_plan_is_the_special_case(sur, free_plan):
    # No thermal limit (80 degC is never reached), no attack mode, no events: eq. 54b's uniform plan.
    uni = plan_race(uniform_curve(sur), 52.0, 45.0, extra_laps=1)
    assert free_plan.laps_completed == uni.laps
    # The polish removes the DP's energy-grid error: the plan is the uniform one, E/N on every lap.
    assert abs(free_plan.race_time_s - uni.race_time_s) < 0.05
    assert sum(lp.energy_kwh for lp in free_plan.plan) <= 52.0 + 1e-6
    assert all(abs(lp.energy_kwh - uni.energy_per_lap_kwh) <= 0.01 for lp in free_plan.plan)


@pytest.fixture(scope="module")
def limited_plans(sur):
    """The plans with the limits 65, 60 and 55 degC, by limit."""
    return {limit: plan_race_dp(race_spec(t_batt_limit_c=limit), sur, **COARSE) for limit in (65.0, 60.0, 55.0)}


def test_tightening_the_limit_never_gives_more_laps(free_plan, limited_plans):
    # Every one of these limits has a plan (a planner that fails is a failure here, not "no laps").
    plans = [free_plan, *limited_plans.values()]
    laps = [p.laps_completed for p in plans]
    assert all(a >= b for a, b in zip(laps, laps[1:], strict=False)) and laps[-1] < laps[0]
    # On the same laps, a tighter limit is never faster.
    for loose, tight in zip(plans, plans[1:], strict=False):
        if loose.laps_completed == tight.laps_completed:
            assert tight.race_time_s >= loose.race_time_s - 1e-6


def test_a_limit_no_plan_can_meet_is_one_clear_error(sur):
    with pytest.raises(UserError, match="no plan completes the race within the energy, SOC floor and battery"):
        plan_race_dp(race_spec(t_batt_limit_c=50.0), sur, **COARSE)


def test_limit_below_the_peak_binds_and_moves_energy(sur, free_plan):
    # The unconstrained plan heats the pack to its peak on the last laps; 1 K less must bind, and the plan must
    # move energy from the hot late laps to the cool early ones (same laps, slower, every lap within the limit).
    limit = free_plan.peak_t_batt_c - 1.0
    peak_lap = max(free_plan.plan, key=lambda lp: lp.t_batt_end_c).lap
    assert peak_lap > free_plan.laps_completed * 2 // 3
    tight = plan_race_dp(race_spec(t_batt_limit_c=limit), sur, **COARSE)
    assert all(lp.t_batt_end_c <= limit + 1e-9 for lp in tight.plan)
    assert tight.laps_completed <= free_plan.laps_completed
    assert tight.race_time_s > free_plan.race_time_s or tight.laps_completed < free_plan.laps_completed
    third = free_plan.laps_completed // 3
    early = [b.energy_kwh - a.energy_kwh for a, b in zip(free_plan.plan[:third], tight.plan[:third], strict=True)]
    late = [b.energy_kwh - a.energy_kwh for a, b in zip(free_plan.plan[-third:], tight.plan[-third:], strict=True)]
    assert sum(early) > 0.05 and sum(late) < -0.05, (early, late)


def test_attack_never_worse_than_forbidden_unless_zone_loss_outweighs(sur):
    rules = {"activations": 1, "minutes": 2.5, "zone_loss_s": 0.2}
    spec = race_spec(attack=rules)
    used = plan_race_dp(spec, sur, **COARSE)
    forbidden = plan_race_dp(spec, sur, attack=False, **COARSE)
    assert used.laps_completed >= forbidden.laps_completed
    if used.laps_completed == forbidden.laps_completed:
        assert used.race_time_s <= forbidden.race_time_s + 1e-9
    assert used.attack_laps
    costly = race_spec(attack={**rules, "zone_loss_s": 30.0})
    plan = plan_race_dp(costly, sur, **COARSE)
    assert not plan.attack_laps      # optional attack mode that costs more than it gives is not used


def test_fcy_deducts_energy_and_forbids_attack(sur):
    attack = {"activations": 1, "minutes": 4.0, "zone_loss_s": 0.2}
    # Without the yellow the one activation runs over laps that include lap 5 ...
    free = plan_race_dp(race_spec(attack=attack), sur, **COARSE)
    assert 5 in free.attack_laps
    # ... so a full-course yellow from lap 5 must move it: no attack lap under the yellow, but attack used.
    spec = race_spec(attack=attack, events=[{"kind": "fcy", "start_lap": 5, "minutes": 3.5}])
    plan = plan_race_dp(spec, sur, **COARSE)
    fcy_laps = {lp.lap for lp in plan.plan if lp.mode == "fcy"}
    assert 5 in fcy_laps
    assert plan.attack_laps and not fcy_laps & set(plan.attack_laps)
    assert sum(lp.energy_kwh for lp in plan.plan) <= 52.0 - 3.0 + 1e-9    # 3 full minutes: 3 kWh


def test_replan_from_measured_state(sur, free_plan):
    mid = free_plan.plan[19]
    state = PlanState(lap=21, soc=mid.soc_end, t_batt_c=mid.t_batt_end_c, time_s=mid.crossing_s,
                      energy_left_kwh=52.0 - sum(lp.energy_kwh for lp in free_plan.plan[:20]))
    again = plan_race_dp(race_spec(), sur, state, **COARSE)
    assert again.laps_completed == free_plan.laps_completed
    assert again.plan[0].lap == 21
    assert again.race_time_s == pytest.approx(free_plan.race_time_s, abs=0.3)


def test_out_of_domain_raises(sur):
    with pytest.raises(SurrogateDomainError, match="outside the fitted domain"):
        sur.lap_time_s("race", 2.5)
    with pytest.raises(SurrogateDomainError):
        sur.delta_t_k("race", 1.5, 0.5, 95.0)


def test_json_keys(sur, free_plan):
    d = free_plan.to_dict()
    for key in ("laps_completed", "race_time_s", "usable_energy_kwh", "t_batt_limit_c", "plan"):
        assert key in d
    lap = d["plan"][0]
    assert set(("lap", "mode", "energy_kwh", "lap_time_s", "soc_end", "t_batt_end_c")) <= set(lap)
    assert math.isfinite(d["race_time_s"])


def test_pack_that_cannot_hold_the_energy_gives_a_plan_with_a_note():
    # A pack of 47 kWh (SOC drop E / 47 per lap) cannot deliver the 52 kWh usable above a 5 % floor: the plan
    # must still come out, stop at the floor, leave energy unused and say why.
    small = synthetic_surrogate(pack_kwh=47.0)
    spec = race_spec(soc_floor=0.05)
    plan = plan_race_dp(spec, small, **COARSE)
    assert any("delivers only" in n for n in plan.notes)
    assert all(lp.soc_end >= 0.05 - 1e-9 for lp in plan.plan)
    used = sum(lp.energy_kwh for lp in plan.plan)
    assert used <= 47.0 * 0.95 + 1e-6 < 52.0
    full = plan_race_dp(spec, synthetic_surrogate(pack_kwh=60.0), **COARSE)
    assert not any("delivers only" in n for n in full.notes)
    # Less energy: never more laps, and not faster on the same laps.
    assert plan.laps_completed <= full.laps_completed
    if plan.laps_completed == full.laps_completed:
        assert plan.race_time_s >= full.race_time_s - 1e-9


def test_temperature_limit_is_respected_on_every_lap(sur, free_plan):
    limit = free_plan.peak_t_batt_c - 3.0
    tight = plan_race_dp(race_spec(t_batt_limit_c=limit), sur, **COARSE)
    assert all(lp.t_batt_end_c <= limit + 1e-9 for lp in tight.plan)


def test_compare_uniform_on_the_same_surrogate(sur, free_plan):
    # With no limit binding the DP plan is the uniform plan: the same laps, the same time within the polish's
    # tolerance, and the uniform plan on the modelled pack stays inside the SOC floor and the limit.
    assert isinstance(free_plan, RacePlan)
    uni = compare_uniform(race_spec(), sur, free_plan)
    assert uni["delta_laps"] == 0 and abs(uni["delta_race_time_s"]) < 0.05
    on_pack = uni["uniform_on_the_pack"]
    assert on_pack["laps_evaluated"] == uni["laps"]
    assert on_pack["below_floor_from_lap"] is None and on_pack["above_limit_from_lap"] is None
    assert all(set(d) == {"lap", "laps", "why"} for d in uni["differences"])


# What limits the plan (``RacePlan.limit``, fe_strategy/strategy/race/verdict.py): one synthetic race per verdict.
# check_verdict (tests/race_checks.py) recomputes from the plan's own laps which limits bind and checks that the
# verdict names the first of them with the plan's numbers; each test adds the verdict's numbers against ones known
# from the synthetic surrogate.

def _checked(spec, plan, kind: str):
    """``plan`` after the checks of tests/race_checks.py, with the verdict ``kind``."""
    d = plan.to_dict()
    check_plan(d, spec)
    assert check_verdict(d, spec) == kind, plan.limit.text
    return plan


def test_verdict_rules_when_the_usable_energy_binds(free_plan):
    limit = _checked(race_spec(), free_plan, "rules").limit
    assert limit.binding == ["rules"]                  # 80 degC and the 54 kWh pack are far away
    assert limit.numbers["energy_available_kwh"] == 52.0
    assert 0.0 <= limit.numbers["energy_unused_kwh"] <= ENERGY_MARGIN_KWH
    assert limit.numbers["peak_t_batt_c"] < 80.0 - 5.0


def test_verdict_temperature_when_the_limit_leaves_energy_unused(free_plan, limited_plans):
    limit_c = 60.0
    assert free_plan.peak_t_batt_c > limit_c + 5.0
    plan = _checked(race_spec(t_batt_limit_c=limit_c), limited_plans[limit_c], "temperature")
    numbers = plan.limit.numbers
    assert numbers["t_batt_limit_c"] == limit_c and numbers["peak_t_batt_c"] == pytest.approx(limit_c, abs=0.05)
    assert numbers["peak_lap"] in numbers["limit_laps"]
    # The energy the limit keeps from being used: more than one DP energy step of the 52 kWh.
    assert numbers["energy_unused_kwh"] == pytest.approx(52.0 - sum(lp.energy_kwh for lp in plan.plan), abs=1e-9)
    assert numbers["energy_unused_kwh"] > COARSE["energy_step_kwh"]
    assert "the limit 60 degC" in plan.limit.text


def test_verdict_pack_when_the_soc_floor_binds():
    # SOC drop E / 45 per kWh of E: above the 5 % floor the pack delivers 0.95 x 45 = 42.75 kWh of the 52.
    spec = race_spec(soc_floor=0.05)
    plan = _checked(spec, plan_race_dp(spec, synthetic_surrogate(pack_kwh=45.0), **COARSE), "pack")
    numbers = plan.limit.numbers
    assert numbers["pack_delivers_kwh"] == pytest.approx(0.95 * 45.0, abs=0.01)
    assert numbers["soc_min"] == pytest.approx(0.05, abs=SOC_MARGIN)
    assert numbers["energy_unused_kwh"] == pytest.approx(52.0 - 0.95 * 45.0, abs=0.05)
    assert any("delivers only" in note for note in plan.notes)       # the pack note is kept


def test_verdict_window_when_one_more_lap_does_not_fit():
    # A 47 kWh pack (44.65 kWh above the floor) is enough to finish line 33 just after 45 min but not for 35 laps:
    # the plan slows to the window and leaves energy that neither the pack floor nor the limit holds back.
    spec = race_spec(soc_floor=0.05)
    plan = _checked(spec, plan_race_dp(spec, synthetic_surrogate(pack_kwh=47.0), **COARSE), "window")
    numbers = plan.limit.numbers
    assert 0.0 <= numbers["window_after_s"] <= WINDOW_MARGIN_S
    assert numbers["soc_min"] > 0.05 + SOC_MARGIN and numbers["energy_unused_kwh"] > ENERGY_MARGIN_KWH


def _coolest_chain_by_hand(e_kwh: float, pack_kwh: float, t0: float = 30.0):
    """The synthetic race's coolest chain from the synthetic functions (not the surrogate): laps to finish
    45 min + 1 lap at e_kwh per lap, and SOC and temperature after each lap."""
    t_lap = float(lap_time(e_kwh))
    m = next(k for k in range(1, 200) if k * t_lap >= 2700.0 + 1e-3)
    soc, temp, socs, temps = 1.0, t0, [], []
    for _ in range(m + 1):
        soc, temp = soc - e_kwh / pack_kwh, temp + float(heat(e_kwh, soc, temp))
        socs.append(soc)
        temps.append(temp)
    return m + 1, socs, temps


@pytest.mark.parametrize(("kind", "race", "pack_kwh"), [
    ("temperature", {"t_batt_limit_c": 50.0}, 54.0),
    ("rules", {"usable_energy_kwh": 30.0}, 54.0),
    ("pack", {"soc_floor": 0.05}, 35.0),
])
def test_no_plan_says_which_limit_makes_the_race_infeasible(kind, race, pack_kwh):
    spec = race_spec(**race)
    with pytest.raises(NoPlanError, match=f"no plan completes the race .*: {kind}: even the coolest lap chain") as exc:
        plan_race_dp(spec, synthetic_surrogate(pack_kwh=pack_kwh), **COARSE)
    verdict = exc.value.verdict
    assert verdict.kind == kind and verdict.binding[0] == kind
    assert len(str(exc.value).splitlines()) == 1
    numbers = verdict.numbers
    e_low = 1.2                                          # the lowest energy of the synthetic race-mode domain
    assert numbers["chain_energy_per_lap_kwh"]["race"] == e_low
    laps, socs, temps = _coolest_chain_by_hand(e_low, pack_kwh)
    first = numbers["passed_on_lap"][kind]
    if kind == "rules":                                  # the energy drawn passes 30 kWh on lap 26 (26 x 1.2 > 30)
        assert first == math.floor(30.0 / e_low) + 1
        assert numbers["chain_laps"] == laps and numbers["chain_energy_kwh"] == pytest.approx(laps * e_low)
    if kind == "pack":                                   # the SOC passes the floor: 1 - k 1.2 / 35 < 0.05
        assert first == next(k for k, s in enumerate(socs, 1) if s < 0.05)
    if kind == "temperature":                            # the surrogate's fit against the synthetic heat, 0.3 K
        assert numbers["chain_laps"] == laps and numbers["chain_complete"]
        assert numbers["peak_t_batt_c"] == pytest.approx(max(temps), abs=0.3)
        assert abs(first - next(k for k, t in enumerate(temps, 1) if t > 50.0)) <= 1
        assert f"{numbers['peak_t_batt_c']:.2f} degC" in str(exc.value)
