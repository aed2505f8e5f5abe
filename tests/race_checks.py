"""Checks of a race plan's JSON (``RacePlan.to_dict``, ``fe-strategy race --json``) against its race file, for the
synthetic tests (tests/test_race.py) and the shipped race files (tests/test_race_files.py).

``check_plan``: the plan completes the race (its laps, eq. 54b's window or the fixed lap count), keeps every lap's
SOC at or above the floor and battery temperature at or below the limit, and uses no more than the usable energy.
``check_verdict``: what the plan says limits it (``limit``) follows from the plan's own numbers, recomputed here.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fe_strategy.strategy.race.search import MARGINS
from fe_strategy.strategy.race.verdict import ENERGY_MARGIN_KWH, SOC_MARGIN, TEMPERATURE_MARGIN_K, WINDOW_MARGIN_S

STRICT_S = 1e-3      # the race ends this long after T at least (stint_plan.STRICT_MARGIN_S, FE timing resolution)


def deductions_kwh(spec) -> float:
    """Energy deducted from the usable energy by the race file's events (per full minute), kWh."""
    return sum(ev.energy_deduction_kwh_per_min * math.floor(ev.minutes + 1e-9) for ev in spec.events)


def available_kwh(spec, d: dict) -> float:
    """The energy the laps of a full-race plan may use, kWh."""
    charge = spec.fast_charge.energy_kwh if spec.fast_charge and any(p["fast_charge"] for p in d["plan"]) else 0.0
    return spec.race.usable_energy_kwh - deductions_kwh(spec) + charge


def check_plan(d: dict, spec) -> None:
    """The plan (a full race from lap 1) completes the race within its limits."""
    race = spec.race
    laps = d["plan"]
    n = d["laps_completed"]
    assert [p["lap"] for p in laps] == list(range(1, n + 1))
    crossing = np.cumsum([p["lap_time_s"] for p in laps])
    assert d["race_time_s"] == pytest.approx(crossing[-1], abs=1e-6)
    if race.laps is not None:
        assert n == race.laps
    else:
        m, duration_s = n - race.extra_laps, race.duration_min * 60.0
        assert m >= 1
        assert (crossing[m - 2] if m >= 2 else 0.0) <= duration_s + 1e-9, "the leader crosses line m-1 after T"
        assert crossing[m - 1] >= duration_s + STRICT_S - 1e-9, "line m is crossed before T: one lap short"
    assert min(p["soc_end"] for p in laps) >= race.soc_floor - 1e-9
    if race.t_batt_limit_c is not None:
        assert max(p["t_batt_end_c"] for p in laps) <= race.t_batt_limit_c + 1e-9
    assert sum(p["energy_kwh"] for p in laps) <= available_kwh(spec, d) + 1e-6


def check_verdict(d: dict, spec) -> str:
    """``limit`` names the first limit that binds by the plan's own numbers and gives them; returns its kind."""
    race = spec.race
    limit, laps = d["limit"], d["plan"]
    polished = d["grid"]["polish"].get("polished", False)
    # The margins are the stated ones: the polish's, plus the DP's own when the polish did not improve the plan.
    t_dp, soc_dp = (0.0, 0.0) if polished else max(MARGINS)
    assert limit["energy_margin_kwh"] <= ENERGY_MARGIN_KWH + (0.0 if polished else spec.dp.energy_step_kwh) + 1e-12
    assert limit["soc_margin"] <= SOC_MARGIN + soc_dp + 1e-12
    assert limit["temperature_margin_k"] <= TEMPERATURE_MARGIN_K + t_dp + 1e-12
    used = sum(p["energy_kwh"] for p in laps)
    unused = available_kwh(spec, d) - used
    soc_min = min(p["soc_end"] for p in laps)
    peak = max(laps, key=lambda p: p["t_batt_end_c"])
    t_top = limit["t_batt_limit_c"]
    if race.t_batt_limit_c is not None:
        assert t_top <= race.t_batt_limit_c
    assert limit["energy_used_kwh"] == pytest.approx(used, abs=1e-9)
    assert limit["energy_unused_kwh"] == pytest.approx(unused, abs=1e-9)
    assert (limit["peak_t_batt_c"], limit["peak_lap"]) == (peak["t_batt_end_c"], peak["lap"])
    assert limit["soc_min"] == soc_min
    binding = [kind for kind, on in (
        ("rules", unused <= limit["energy_margin_kwh"]),
        ("pack", soc_min - race.soc_floor <= limit["soc_margin"]),
        ("temperature", peak["t_batt_end_c"] >= t_top - limit["temperature_margin_k"])) if on]
    if not binding and race.laps is None:
        m = d["laps_completed"] - race.extra_laps
        after = float(np.sum([p["lap_time_s"] for p in laps[:m]])) - race.duration_min * 60.0
        if after <= WINDOW_MARGIN_S:
            binding = ["window"]
    if not binding and limit["laps_at_top"]:
        binding = ["power"]
    assert limit["binding"] == binding, (limit["text"], binding)
    kind = binding[0] if binding else "none"
    assert limit["kind"] == kind
    assert limit["text"].startswith(f"{kind}:")
    # The numbers the text gives are the plan's.
    if kind == "rules":
        assert f"uses {used:.2f} of the {available_kwh(spec, d):.2f} kWh" in limit["text"]
    if kind == "pack":
        assert f"SOC {soc_min:.3f}" in limit["text"] and f"{limit['pack_delivers_kwh']:.2f} kWh" in limit["text"]
        assert limit["pack_open_circuit_kwh"] - limit["pack_delivers_kwh"] == \
            pytest.approx(limit["pack_loss_kwh"], abs=1e-9)
        # At the floor the plan has drawn what the pack delivers above it (the SOC map along the plan's own laps).
        assert used == pytest.approx(limit["pack_delivers_kwh"], abs=0.05)
    if kind == "temperature":
        assert f"{peak['t_batt_end_c']:.2f} degC on lap {peak['lap']}" in limit["text"]
        assert f"{unused:.2f} of the" in limit["text"]
    return kind
