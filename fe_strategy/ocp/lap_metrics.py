"""Per-lap quantities measured on a solved lap, as a mixin of the lap solution.

``LapMetrics`` is a base class of ``fe_strategy.ocp.solution.LapSolution``.  It holds no data: it reads the
solution's ``channels`` (SI units, one value per node) and uses its ``integrate_s``, ``integrate_t``,
``lap_time_s`` and ``lift_and_coast_m``.  (LapSolution itself has the lap's energies, heats and
lift-and-coast distance: ``energy_kwh``, ``regen_kwh`` (split by axle: ``regen_front_kwh``,
``regen_rear_kwh``), ``propel_kwh``, ``friction_brake_kwh``, ``peak_heat_kw``, ``heat_propel_kj``,
``heat_regen_kj``, ``lift_and_coast_m``.)
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

# Drive, brake-pedal and paddle torques below this count as zero, N m (as in LapSolution.lift_and_coast_m).
TORQUE_TOL_NM = 5.0
J_PER_KWH = 3.6e6


class PowerRelease(NamedTuple):
    """How the driver releases the drive power over a lap (see ``LapMetrics.drive_power_release``)."""

    distance_m: float           # distance over which the drive power falls, m
    rate_pct_per_m: float       # mean fall rate over that distance, % of the power limit per m


class LapMetrics:
    """Lap quantities the paper report compares (mixin: needs the attributes listed in the module doc)."""

    @property
    def lap_length_m(self) -> float:
        """Distance of the lap along the centreline, m."""
        return float(self.channels["s"][-1])

    @property
    def lift_and_coast_fraction(self) -> float:
        """Share of the lap's distance with neither drive torque nor brake pedal (regen paddle allowed),
        0 to 1 (``lift_and_coast_m`` over the lap length)."""
        return self.lift_and_coast_m(TORQUE_TOL_NM) / self.lap_length_m

    @property
    def paddle_distance_m(self) -> float:
        """Distance with the regen paddle pressed (regen torque below -TORQUE_TOL_NM), m."""
        pressed = np.asarray(self.channels["torque_regen"]) < -TORQUE_TOL_NM
        return self.integrate_s(pressed.astype(float))

    def time_mean(self, values) -> float:
        """Time-weighted mean over the lap of a node quantity, in the quantity's unit."""
        return self.integrate_t(np.asarray(values, float)) / self.lap_time_s

    def time_mean_where(self, values, mask) -> float:
        """Time-weighted mean of a node quantity over the part of the lap where ``mask`` holds, in the
        quantity's unit (0 when the mask never holds)."""
        duration_s = self.integrate_t(np.where(mask, 1.0, 0.0))
        return self.integrate_t(np.where(mask, values, 0.0)) / duration_s if duration_s > 0 else 0.0

    @property
    def battery_heat_w(self) -> np.ndarray:
        """Battery heat generation at every node, irreversible plus reversible (Q_irr + Q_rev), W."""
        return np.asarray(self.channels["q_irr"], float) + np.asarray(self.channels["q_rev"], float)

    @property
    def drive_power_ress_w(self) -> np.ndarray:
        """RESS power spent driving at every node, W (the mechanical drive power where a solution has no
        RESS-side channel)."""
        ch = self.channels
        return np.asarray(ch["power_drive_ress"] if "power_drive_ress" in ch else ch["power_drive"], float)

    @property
    def drive_power_limit_w(self) -> float:
        """The lap's RESS power limit, W (the largest drive power where the limit is not stored; at least 1 W)."""
        ch = self.channels
        if "power_ress_max" in ch:
            return max(float(np.max(ch["power_ress_max"])), 1.0)
        return max(float(np.max(self.drive_power_ress_w)), 1.0)

    @property
    def drive_power_release(self) -> PowerRelease:
        """Where the drive power falls: the distance in m over which it falls and the mean fall rate in % of
        the power limit per m.  A sharp lift falls fast over a short distance, a gentle release slowly over
        a long one."""
        s = np.asarray(self.channels["s"], float)
        p, limit = self.drive_power_ress_w, self.drive_power_limit_w
        ds = np.diff(s)
        dp = np.diff(p) / np.maximum(ds, 1e-9) / limit           # per m, in units of the limit
        falling = (dp < -1e-3) & (p[:-1] > 0.02 * limit)
        dist = float(np.sum(ds[falling]))
        rate = float(np.sum(-dp[falling] * ds[falling]) / dist * 100.0) if dist > 0 else 0.0
        return PowerRelease(dist, rate)

    @property
    def longitudinal_accel_ms2(self) -> np.ndarray:
        """Longitudinal acceleration at every node, m/s^2 (the ``ax`` channel, else u du/ds)."""
        ch = self.channels
        if "ax" in ch:
            return np.asarray(ch["ax"], float)
        u = np.asarray(ch["u"], float)
        return u * np.gradient(u, ch["s"])

    @property
    def top_speed_ms(self) -> float:
        """Highest speed of the lap, m/s."""
        return float(np.max(self.channels["u"]))

    @property
    def battery_temp_end_c(self) -> float:
        """Battery temperature at the finish line, degC."""
        return float(self.channels["t_batt_c"][-1])
