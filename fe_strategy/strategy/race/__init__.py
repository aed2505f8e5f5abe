"""Whole-race strategy: dynamic programming over laps on the lap surrogate (``fe_strategy.strategy.surrogate``).

    plan = plan_race_dp(load_race("studies/race/marrakesh_2020.toml"), read_surrogate("sur.h5"))
    plan.to_dict()                       # laps, race time, lap by lap: mode, energy, lap time, SOC, T
    compare_uniform(spec, sur, plan)     # the paper's uniform plan (eq. 54b) on the same surrogate

For a lap count N the DP minimises the race time over the laps' decisions, the power mode (race / attack)
and the energy target per lap, with the state at the start of each lap discretised (``grid``):

* energy remaining e (kWh) on a grid of ``energy_step_kwh``; the decisions are energies on the same grid, so
  e moves from grid point to grid point (no interpolation in e; the net energy of a lap is rounded *up*);
* battery temperature T (degC) on a grid of ``temperature_step_k``, linear interpolation of the value function
  between grid points; the feasible temperatures of each e are T <= Tmax(e), a continuous boundary carried
  through the recursion (so it does not shrink by a grid cell per lap); T above the hard limit (or above the
  surrogate's domain) is infeasible (``dp``);
* the rule state: attack activations not started, laps left in the running one, and flags for an unused
  Fanboost and an unused fast-charge stop.

SOC is not a DP dimension: the DP uses a map SOC(energy drawn) made by chaining the surrogate's SOC drop
(the coulomb count of eq. 43 along the lap, pack losses included) over laps at the energy per lap of the
uniform plan the pack allows (``setup``); the SOC floor becomes a floor on e.  Because the SOC drop per kWh
depends on the mode and energy of each lap (attack laps draw more charge per kWh), the map is then taken along
the plan's own chain and the plan made again (``search``).  The forward pass (``forward``) chooses each lap's
decision by one-step look-ahead on the value function *at the chained state* (the surrogate's own SOC drop and
temperature rise from the SOC and temperature reached), so every lap of the reported plan keeps T <= the limit
and SOC >= the floor; the DP itself plans MARGINS (0.25 K, 0.005 SOC) inside them.

If the pack as modelled cannot deliver the usable energy above its floor (losses included), the plan uses
what it can deliver and a note says how much and why (``setup.pack_note``); it never runs the pack below the
floor.

The race length (``search``): with ``laps`` given, N is fixed.  Otherwise (``duration_min`` + ``extra_laps``,
eq. 54b's window) the most laps N are searched from the uniform-plan estimate downward; a plan with N laps is
valid when its crossing m-1 is at or before T and crossing m after T (m = N - extra_laps).  The DP minimises the
total time, which keeps the early crossings early; when the fastest N-lap plan would cross line m before T
(energy to spare), a uniform lap-time floor on laps 1..m is raised by bisection until it crosses after T, as
the paper's uniform plan does (``stint_plan``'s band).

Polish (``polish``): with the DP's structure kept (lap count, modes, attack and event laps), the energy of
every race and attack lap is optimised continuously (SLSQP on the surrogate chain) subject to the same limits
on every lap, the energy budget and the window; this removes the DP's energy-grid error.

Rules (defaults: 2019-20 Gen2): an attack activation is started at the start of a lap (the zone loss is added
to that lap) and lasts ``round(minutes * 60 / t_attack)`` laps (lap granularity), none is started under a
full-course yellow or safety car; an activation running into an event keeps counting down.  Event laps run at
the event speed (constant power from drag and rolling resistance) and the usable energy is cut by
``energy_deduction_kwh_per_min`` per *full* minute at the event start.  Fanboost: once, on a lap that is not an
event lap, the lap runs at ``energy + energy_kj`` while only ``energy`` is charged to the race budget.  A
fast-charge stop: once, before a lap, adds its energy and costs its time; the pack heat of charging is
integrated at the charging power.

``refine_check`` (``planner``): the plan is made again on grids twice as fine in e and T; the race-time change
is reported (``RacePlan.refinement``) and should be under 0.1 s.

What limits the plan (``verdict``, ``RacePlan.limit``): the rules (the usable energy), the pack (the SOC floor)
or the battery temperature, with numbers; with no plan, ``NoPlanError.verdict`` says which limit even the
coolest lap chain passes.

Modules, in the order a plan is made: ``plan`` (the result types), ``setup``, ``grid``, ``dp`` (backward
recursion), ``forward``, ``search``, ``polish``, ``verdict`` (what limits it), ``planner`` (``plan_race_dp``),
``uniform`` (the comparison).
"""

from fe_strategy.strategy.race.plan import LapPlan, NoPlanError, PlanState, RacePlan
from fe_strategy.strategy.race.planner import plan_race_dp
from fe_strategy.strategy.race.uniform import compare_uniform, uniform_curve
from fe_strategy.strategy.race.verdict import LimitVerdict

__all__ = ["LapPlan", "LimitVerdict", "NoPlanError", "PlanState", "RacePlan", "compare_uniform", "plan_race_dp",
           "uniform_curve"]
