"""Eq. 54a: the lap-time-versus-energy fit, its domain rules and its HDF5 form."""

import h5py
import numpy as np
import pytest

from fe_strategy.errors import UserError
from fe_strategy.strategy.energy_curve import (
    CurveDomainError,
    EnergyCurve,
    fit_energy_curve,
    is_binding,
    read_fit,
    write_fit,
)

GEN2 = (2.717, -20.53, 64.13, -97.43, 139.6)  # eq. 54a
GEN3 = (3.063, -22.32, 67.24, -100.1, 138.3)  # sec. 4.4


def _sweep(coefficients=GEN3, caps=np.linspace(1.0, 2.0, 11)):
    """Synthetic sweep: binding caps on the curve, plus two caps the car does not reach."""
    laps = np.polyval(coefficients, caps)
    free_caps = np.array([2.3, 2.6])
    free_used = np.array([2.071, 2.069])  # what the car takes unconstrained, not the cap
    free_laps = np.array([77.47, 77.46])
    return (
        np.concatenate([caps, free_caps]),
        np.concatenate([caps, free_used]),
        np.concatenate([laps, free_laps]),
    )


def test_fit_recovers_a_known_quartic_and_excludes_non_binding_caps():
    cap, used, lap = _sweep()
    result = fit_energy_curve(cap, used, lap)
    curve = result.curve
    np.testing.assert_allclose(curve.coefficients, GEN3, rtol=1e-8, atol=1e-8)
    assert curve.degree == 4
    assert curve.domain_kwh == (1.0, 2.0)
    assert curve.n_points == 11
    assert curve.rmse_s < 1e-9
    assert list(result.binding) == [True] * 11 + [False, False]
    assert np.isnan(result.residual_s[-2:]).all()
    # The fastest uncapped run gives the unconstrained lap and the energy it used.
    assert curve.unconstrained_lap_s == pytest.approx(77.46)
    assert curve.unconstrained_energy_kwh == pytest.approx(2.069)


def test_fit_with_noise_reports_its_rmse():
    rng = np.random.default_rng(7)
    caps = np.linspace(1.0, 2.0, 41)
    lap = np.polyval(GEN2, caps) + rng.normal(0.0, 0.02, caps.size)
    result = fit_energy_curve(caps, caps, lap)
    residual = lap - np.polyval(result.curve.coefficients, caps)
    assert result.curve.rmse_s == pytest.approx(np.sqrt(np.mean(residual**2)), rel=1e-12)
    np.testing.assert_allclose(result.residual_s, residual, atol=1e-12)
    # Five parameters fitted to 41 points with sigma 0.02 s: rmse a bit below sigma.
    assert 0.012 < result.curve.rmse_s < 0.025
    grid = np.linspace(1.0, 2.0, 21)
    assert np.max(np.abs(result.curve.lap_time_s(grid) - np.polyval(GEN2, grid))) < 0.03
    assert result.curve.unconstrained_lap_s is None


def test_binding_tolerance():
    cap = np.array([1.0, 1.0, 2.0, 2.0, np.inf])
    used = np.array([0.996, 0.99, 1.991, 1.985, 2.07])
    # 1 kWh: 0.005 kWh absolute is the larger tolerance; 2 kWh: 0.5 % (0.01 kWh); inf never binds.
    assert list(is_binding(cap, used)) == [True, False, True, False, False]


def test_fit_refuses_too_few_binding_points():
    cap = np.array([1.0, 1.2, 1.4, 1.6, 2.5, 3.0])
    used = np.array([1.0, 1.2, 1.4, 1.6, 2.07, 2.07])
    with pytest.raises(UserError, match="at least 5"):
        fit_energy_curve(cap, used, np.polyval(GEN3, np.minimum(used, 2.07)))
    # Degree 3 needs 4: fine.
    assert fit_energy_curve(cap, used, np.polyval(GEN3, used), degree=3).curve.n_points == 4


def test_fit_input_errors_are_one_line():
    with pytest.raises(UserError, match="one entry per sweep point"):
        fit_energy_curve([1, 2], [1, 2, 3], [80, 79, 78])
    with pytest.raises(UserError, match="finite"):
        fit_energy_curve([1, 2, 3], [1, np.nan, 3], [80, 79, 78], degree=1)


def test_evaluation_inside_above_and_below_the_domain():
    curve = EnergyCurve(GEN3, (1.0, 2.0), unconstrained_lap_s=77.4)
    assert curve.lap_time_s(1.5) == pytest.approx(79.6164375)
    # Above the domain the cap no longer binds: the unconstrained lap, not the upturned quartic.
    assert curve.lap_time_s(2.5) == 77.4
    assert np.polyval(GEN3, 2.5) > np.polyval(GEN3, 2.068)
    np.testing.assert_allclose(curve.lap_time_s([1.0, 2.0, 3.0]), [86.183, 77.508, 77.4])
    with pytest.raises(CurveDomainError, match="below the fitted domain"):
        curve.lap_time_s(0.9)
    bare = EnergyCurve(GEN3, (1.0, 2.0))
    with pytest.raises(CurveDomainError, match="above the fitted domain"):
        bare.lap_time_s(2.1)
    # Round-off at the edge is on the edge.
    assert bare.lap_time_s(34 * (2.0 / 34)) == pytest.approx(77.508)


def test_inverse_and_shape():
    curve = EnergyCurve(GEN3, (1.0, 2.0))
    assert curve.is_decreasing()
    assert curve.energy_for_lap_time(79.6164375) == pytest.approx(1.5, abs=1e-12)
    with pytest.raises(CurveDomainError):
        curve.energy_for_lap_time(70.0)
    # Past its minimum (about 2.068 kWh) the printed quartic rises again.
    wide = EnergyCurve(GEN3, (1.0, 2.5))
    assert not wide.is_decreasing()
    assert wide.critical_points_kwh == pytest.approx((2.068047,), abs=1e-6)
    t_min, e_min, t_max, e_max = wide.extrema_s(1.0, 2.5)
    assert e_min == pytest.approx(2.068047, abs=1e-6) and e_max == 1.0


def test_format_as_the_paper_prints_it():
    assert (
        EnergyCurve(GEN2, (1.0, 2.0)).format()
        == "t_lap = 2.717 E^4 - 20.53 E^3 + 64.13 E^2 - 97.43 E + 139.6"
    )
    assert EnergyCurve((-1.23456, 0.0, 80.0), (1.0, 2.0)).format() == "t_lap = -1.235 E^2 + 80"


@pytest.mark.parametrize(
    "domain, match",
    [((2.0, 1.0), "empty or reversed"), ((1.0, 1.0), "empty or reversed"), ((-1.0, 2.0), "below zero")],
)
def test_bad_domains(domain, match):
    with pytest.raises(UserError, match=match):
        EnergyCurve(GEN3, domain)


def test_hdf5_round_trip(tmp_path):
    cap, used, lap = _sweep()
    curve = fit_energy_curve(cap, used, lap).curve
    path = tmp_path / "results.h5"
    with h5py.File(path, "w") as f:
        write_fit(f, curve)
    with h5py.File(path, "r") as f:
        attrs = f["fits/energy"].attrs
        assert list(attrs["domain_kwh"]) == [1.0, 2.0]
        assert attrs["degree"] == 4 and attrs["n_points"] == 11
    back = read_fit(path)
    assert back == curve
    np.testing.assert_array_equal(back.coefficients, curve.coefficients)
    # Absent values are NaN in the file and None when read back.
    bare = EnergyCurve(GEN2, (1.0, 2.0))
    with h5py.File(path, "a") as f:
        group = write_fit(f, bare)
        assert np.isnan(group.attrs["unconstrained_lap_s"]) and np.isnan(group.attrs["rmse_s"])
        assert read_fit(f) == bare
        assert read_fit(f["fits/energy"]) == bare
    assert read_fit(str(path)).unconstrained_lap_s is None


def test_read_fit_errors_name_the_file(tmp_path):
    not_h5 = tmp_path / "sweep.h5"
    not_h5.write_text("not hdf5\n")
    with pytest.raises(UserError, match="sweep.h5: not an HDF5 file"):
        read_fit(not_h5)
    empty = tmp_path / "empty.h5"
    with h5py.File(empty, "w") as f:
        f.create_group("runs")
    with pytest.raises(UserError, match="empty.h5: no energy-curve fit"):
        read_fit(empty)
    with pytest.raises(UserError, match="no such file"):
        read_fit(tmp_path / "missing.h5")


# -- the monotone fit (more energy never makes the best lap slower) -------------------------------------

# Lap times of the README's 10-cap Marrakesh sweep: their free quartic has its minimum inside the domain.
MARRAKESH_CAPS = np.array([1.2, 1.3, 1.4, 1.5, 1.6, 1.7, 1.8, 1.9, 2.0, 2.1])
MARRAKESH_LAPS = np.array([76.618, 75.507, 74.972, 74.648, 74.407, 74.221, 74.086, 73.990, 73.921, 73.867])


def _rises_somewhere(coefficients, domain) -> bool:
    e = np.linspace(*domain, 5001)   # much finer than the constraint's samples
    return bool(np.max(np.diff(np.polyval(coefficients, e))) > 1e-9)


def test_the_fit_is_non_increasing_on_data_with_a_bump_and_the_free_fit_is_not():
    laps = MARRAKESH_LAPS.copy()
    laps[-1] += 0.08                  # a lap 0.08 s slow at the top cap: a local optimum
    free = fit_energy_curve(MARRAKESH_CAPS, MARRAKESH_CAPS, laps, monotone=False).curve
    fitted = fit_energy_curve(MARRAKESH_CAPS, MARRAKESH_CAPS, laps).curve
    assert _rises_somewhere(free.coefficients, free.domain_kwh)       # the bump bends the free quartic up
    assert not _rises_somewhere(fitted.coefficients, fitted.domain_kwh) and fitted.is_decreasing()
    # The constrained fit is the least-squares one under the constraint: no better than the free fit, and
    # not much worse (the bump is 0.08 s); both rmse are reported.
    assert fitted.free_rmse_s == pytest.approx(free.rmse_s, rel=1e-9)
    assert free.rmse_s < fitted.rmse_s < free.rmse_s + 0.08
    # It still follows the data: every binding point within 0.1 s.
    assert np.max(np.abs(np.polyval(fitted.coefficients, MARRAKESH_CAPS) - laps)) < 0.1


def test_the_monotone_fit_is_the_free_fit_on_monotone_data():
    cap, used, lap = _sweep()
    free = fit_energy_curve(cap, used, lap, monotone=False).curve
    fitted = fit_energy_curve(cap, used, lap).curve
    assert fitted.coefficients == free.coefficients and fitted.free_rmse_s is None


def test_the_monotone_fit_is_stored_with_both_rmse(tmp_path):
    laps = MARRAKESH_LAPS.copy()
    laps[-1] += 0.08
    curve = fit_energy_curve(MARRAKESH_CAPS, MARRAKESH_CAPS, laps).curve
    with h5py.File(tmp_path / "f.h5", "w") as f:
        write_fit(f, curve)
    back = read_fit(tmp_path / "f.h5")
    assert back.free_rmse_s == pytest.approx(curve.free_rmse_s) and back.coefficients == pytest.approx(
        curve.coefficients)
