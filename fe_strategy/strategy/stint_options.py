"""The race planner's inputs from command-line text: a curve from a results file or from printed
coefficients, and the planning options checked and passed on (``fe-strategy race-plan``)."""

from __future__ import annotations

from pathlib import Path

from fe_strategy.errors import UserError
from fe_strategy.strategy.energy_curve import EnergyCurve, read_fit
from fe_strategy.strategy.stint_plan import (
    DEFAULT_DURATION_MIN,
    DEFAULT_PIT_ENERGY_KWH,
    DEFAULT_PIT_TIME_S,
    StintPlan,
    check_positive,
    plan_race,
    plan_race_with_stop,
)


def _parse_numbers(text: str, option: str, count: int | None = None) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise UserError(f"{option} {text!r}: give comma-separated numbers, e.g. 1.0,2.0") from None
    if count is not None and len(values) != count:
        raise UserError(f"{option} {text!r}: give exactly {count} comma-separated numbers")
    return values


def curve_from_options(
    curve_path: str | Path | None = None,
    coeffs: str | None = None,
    domain: str | None = None,
    unconstrained_lap_s: float | None = None,
    option: str = "--curve",
) -> EnergyCurve:
    """The energy curve named on the command line: a results file, or coefficients plus a domain.

    ``unconstrained_lap_s`` overrides (or supplies) the lap time above the domain.
    """
    if curve_path is not None and (coeffs is not None or domain is not None):
        raise UserError(
            f"{option} and --coeffs/--domain both given; give a results file or coefficients, not both"
        )
    if curve_path is not None:
        curve = read_fit(curve_path)
    elif coeffs is not None or domain is not None:
        if coeffs is None or domain is None:
            raise UserError(
                "--coeffs and --domain go together: e.g. --coeffs 3.063,-22.32,67.24,-100.1,138.3 "
                "--domain 1.0,2.0"
            )
        curve = EnergyCurve(
            coefficients=_parse_numbers(coeffs, "--coeffs"),
            domain_kwh=_parse_numbers(domain, "--domain", 2),
            source="--coeffs/--domain",
        )
    else:
        raise UserError(f"no curve: give {option} FILE.h5, or --coeffs a,b,c,d,e with --domain LO,HI")
    if unconstrained_lap_s is not None:
        unconstrained_lap_s = check_positive(unconstrained_lap_s, "--unconstrained-lap-s", "seconds")
        curve = EnergyCurve(
            coefficients=curve.coefficients,
            domain_kwh=curve.domain_kwh,
            unconstrained_lap_s=unconstrained_lap_s,
            unconstrained_energy_kwh=curve.unconstrained_energy_kwh,
            rmse_s=curve.rmse_s,
            n_points=curve.n_points,
            source=curve.source,
        )
    return curve


def plan_from_options(
    *,
    energy_kwh,
    curve: str | Path | None = None,
    coeffs: str | None = None,
    domain: str | None = None,
    unconstrained_lap_s=None,
    duration_min=DEFAULT_DURATION_MIN,
    extra_laps=0,
    pitstop: bool = False,
    pit_energy_kwh=None,
    pit_time_s=None,
    curve_after: str | Path | None = None,
) -> tuple[StintPlan, EnergyCurve, EnergyCurve | None]:
    """The ``race-plan`` command: (plan, curve, curve after the stop) from command-line values."""
    if energy_kwh is None:
        raise UserError("--energy-kwh is required: the race energy in kWh (e.g. 52 for Gen2, 51 for Gen3)")
    if not pitstop:
        stray = [
            name
            for name, value in (
                ("--pit-energy-kwh", pit_energy_kwh),
                ("--pit-time-s", pit_time_s),
                ("--curve-after", curve_after),
            )
            if value is not None
        ]
        if stray:
            raise UserError(f"{stray[0]} only applies with --pitstop; add --pitstop or drop it")
    before = curve_from_options(curve, coeffs, domain, unconstrained_lap_s)
    if not pitstop:
        return plan_race(before, energy_kwh, duration_min, extra_laps), before, None
    after = read_fit(curve_after) if curve_after is not None else None
    plan = plan_race_with_stop(
        before,
        energy_kwh,
        duration_min=duration_min,
        extra_laps=extra_laps,
        pit_energy_kwh=DEFAULT_PIT_ENERGY_KWH if pit_energy_kwh is None else pit_energy_kwh,
        pit_time_s=DEFAULT_PIT_TIME_S if pit_time_s is None else pit_time_s,
        curve_after=after,
    )
    return plan, before, after
