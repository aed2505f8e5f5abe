"""The battery model of ``fe_strategy.model.battery`` (eq. 43-50) integrated along a lap, on numpy arrays.

The lap surrogate's build integrates it along every solved lap's power and speed trace for a grid of starting
SOCs and battery temperatures; the race DP integrates it over event laps (constant power) and a fast-charge
stop.  The physics is the model's own functions on their numpy path; this module only steps them in time.
"""

from __future__ import annotations

import numpy as np

from fe_strategy.model import battery as model

__all__ = ["BatteryIntegrator"]


class BatteryIntegrator:
    """Temperature rise and SOC drop of one car's pack over power and speed traces at one ambient."""

    def __init__(self, car, t_ambient_c: float, resistance_scale: float = 1.0, cooling_scale: float | None = None):
        self.car = car
        self.t_ambient_k = t_ambient_c + 273.15
        self.resistance_scale = resistance_scale
        self.cooling_scale = cooling_scale
        self.capacity_ah = float(model.pack_capacity_ah(car))

    def curve_samples(self) -> dict[str, np.ndarray]:
        """The pack curves as the numpy path evaluates them: ``soc`` and U_oc (V), R (ohm, with the resistance
        scale and the car's low-SOC factor), dU/dT (V/K, with the car's entropic scale): the model's functions at
        the sampled SOCs, where they return the samples (times the factors) exactly."""
        soc, _ = model.curve_samples(self.car, "ocv_v")
        return {"soc": soc, "ocv_v": model.open_circuit_voltage(self.car, soc),
                "r_ohm": model.resistance(self.car, soc, self.resistance_scale),
                "dudt_vk": model.entropic_coefficient(self.car, soc)}

    def open_circuit_energy_kwh(self, soc_low: float, soc_high: float) -> float:
        """Q times the integral of U_oc dSOC over the sampled SOCs in [soc_low, soc_high]: the energy the pack holds
        between them at open-circuit voltage (no losses), kWh."""
        soc, ocv = model.curve_samples(self.car, "ocv_v")
        inside = (soc >= soc_low) & (soc <= soc_high)
        return self.capacity_ah * float(np.trapezoid(ocv[inside], soc[inside])) / 1000.0

    def cooling_wk(self, speed_ms) -> np.ndarray:
        """h_comb(V) A_b, W/K (eq. 47-50), for speeds in m/s."""
        speed = np.atleast_1d(np.asarray(speed_ms, dtype=float))
        return np.asarray(model.cooling_coefficient_wk(self.car, speed, self.cooling_scale)).ravel()

    def rates(self, power_w, cooling_wk, soc, t_batt_k):
        """(dSOC/dt in 1/s, dT_b/dt in K/s) of eq. 43-46 for RESS power in W and h_comb A_b in W/K."""
        car = self.car
        u_oc = model.open_circuit_voltage(car, soc)
        r_ohm = model.resistance(car, soc, self.resistance_scale)
        dudt = model.entropic_coefficient(car, soc)
        current = model.current_a(power_w, u_oc, r_ohm)
        q_irr = model.irreversible_heat_w(current, r_ohm)
        q_rev = model.reversible_heat_w(car, current, t_batt_k, dudt)
        q_cool = model.cooling_heat_from_coefficient_w(cooling_wk, t_batt_k, self.t_ambient_k)
        return model.soc_rate(car, current), model.temperature_rate(car, q_irr, q_rev, q_cool)

    def integrate(self, t_s, power_w, speed_ms, soc0, t_batt0_c) -> tuple[np.ndarray, np.ndarray]:
        """Temperature rise (K) and SOC drop (-) over a power / speed trace, for arrays of (SOC0, T0 in degC).

        Heun's method on the trace's own time nodes (the RESS power and speed are taken piecewise linear).
        Returns arrays of the broadcast shape of ``soc0`` and ``t_batt0_c``.
        """
        t_s, power_w = np.asarray(t_s, dtype=float), np.asarray(power_w, dtype=float)
        cooling = self.cooling_wk(speed_ms)
        if cooling.size == 1:
            cooling = np.full(t_s.size, cooling[0])
        soc0, t0 = np.broadcast_arrays(np.asarray(soc0, dtype=float), np.asarray(t_batt0_c, dtype=float))
        soc, t_k = soc0.copy(), t0 + 273.15
        for k in range(t_s.size - 1):
            step_s = t_s[k + 1] - t_s[k]
            if step_s <= 0:
                continue
            soc_rate1, t_rate1 = self.rates(power_w[k], cooling[k], soc, t_k)
            soc_rate2, t_rate2 = self.rates(power_w[k + 1], cooling[k + 1], soc + step_s * soc_rate1,
                                            t_k + step_s * t_rate1)
            soc = soc + 0.5 * step_s * (soc_rate1 + soc_rate2)
            t_k = t_k + 0.5 * step_s * (t_rate1 + t_rate2)
        return t_k - 273.15 - t0, soc0 - soc

    def constant(self, duration_s: float, power_w: float, speed_ms: float, soc0, t_batt0_c, steps: int = 40):
        """Temperature rise and SOC drop over ``duration_s`` at constant power (W) and speed (m/s)."""
        t = np.linspace(0.0, duration_s, steps + 1)
        return self.integrate(t, np.full(t.size, power_w), np.full(t.size, speed_ms), soc0, t_batt0_c)
