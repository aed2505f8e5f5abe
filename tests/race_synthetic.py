"""Synthetic lap surrogates for the race-DP tests (no lap solves): smooth, physically shaped models.

Race mode: the paper's Marrakesh quartic t_lap(E) (eq. 54a as printed in docs/raceplan.md) on 1.2-2.0 kWh;
attack mode: the same lap faster by a gain growing with the energy, on 1.2-2.3 kWh.  Temperature rise per
lap grows with E^2 and falls with the battery's excess over the ambient (cooling); SOC drop is E over the
pack energy.
"""

from __future__ import annotations

import numpy as np

from fe_strategy.strategy.surrogate import Surrogate, fit_mode

PAPER_COEFFS = (3.063, -22.32, 67.24, -100.1, 138.3)
SOC_GRID = np.array([0.0, 0.25, 0.5, 0.75, 1.0])
T_GRID = np.array([20.0, 35.0, 50.0, 65.0, 80.0])


def lap_time(e, attack=False, gain_s_per_kwh=1.0):
    t = np.polyval(PAPER_COEFFS, e)
    return t - gain_s_per_kwh * (np.asarray(e) - 1.2) - (0.4 if attack else 0.0) if attack else t


def heat(e, soc, t, attack=False, k_heat=0.55, k_cool=0.012, t_amb=25.0):
    return (1.1 if attack else 1.0) * k_heat * e**2 * (1.0 + 0.3 * (1.0 - soc)) - k_cool * (t - t_amb)


def synthetic_surrogate(k_heat=0.55, attack=True, gain_s_per_kwh=1.0, pack_kwh=54.0) -> Surrogate:
    models = {}
    for mode, (lo, hi) in (("race", (1.2, 2.0)), ("attack", (1.2, 2.3))):
        if mode == "attack" and not attack:
            continue
        e = np.linspace(lo, hi, 9)
        E, S, T = np.meshgrid(e, SOC_GRID, T_GRID, indexing="ij")
        dT = heat(E, S, T, mode == "attack", k_heat)
        dS = E / pack_kwh
        models[mode] = fit_mode(mode, e, lap_time(e, mode == "attack", gain_s_per_kwh), e, SOC_GRID, T_GRID, dT, dS,
                                degree_energy=4)
    return Surrogate(models, {"lap_length_m": 2970.0, "car": "gen2", "track": "marrakesh"}, "synthetic")


def race_spec(**race):
    from fe_strategy.strategy.race_spec import parse_race

    attack = race.pop("attack", {"activations": 0})
    events = race.pop("events", [])
    dp = race.pop("dp", {})
    data = {"name": "synthetic", "track": "marrakesh", "car": "gen2",
            "race": {"t_batt_start_c": 30.0, "t_batt_limit_c": None, **race}, "attack": attack, "events": events,
            "dp": {"refine_check": False, **dp}}
    if data["race"]["t_batt_limit_c"] is None:
        del data["race"]["t_batt_limit_c"]
        data["race"]["t_batt_limit_c"] = 80.0
    return parse_race(data)
