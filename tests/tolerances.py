"""Tolerances for solved numbers compared across environments, declared once.

A nonconvex NLP solved in another floating-point order (another CPU, BLAS, compiler, or CasADi's VM in
place of the compiled functions) follows another path and lands a little elsewhere.  Each tolerance
here is the spread ``tools/spread.py`` measured between the compiled NLP and the VM, times a margin,
and stays below what a real defect moves (docs/testing.md, "Spread across environments").  A test that
compares a solved number with a stored one, or with a solve in another environment, takes its
tolerance from here, never the last digits of one machine's run.
"""

from __future__ import annotations

#: Warm-chained, capped laps (the sweep snapshot): lap time spread 1.4e-5 (test_circuit, 40 intervals,
#: 0.8 kWh), margin x14.  A 1 % error of drag area moves those laps by 3.6e-4 to 4.4e-4, of mass by
#: 1.7e-3 (their own sensitivities, tools/spread.py).
LAP_TIME_REL = 2e-4
#: RESS energy of a lap whose cap binds: spread 1e-13 (the cap is a bound); margin for IPOPT's
#: constraint tolerance on the cap (its residual is 1.4e-8 relative).
ENERGY_REL = 1e-6
#: Temperature rise of a capped lap: spread 2.7e-4 (its heat follows the lap's pedal details), margin x11.
DELTA_T_REL = 3e-3
