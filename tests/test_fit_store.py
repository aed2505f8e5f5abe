"""fe_strategy.strategy.curve_store: the energy curve of a results file, from synthetic stored cases."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from fe_strategy.errors import UserError
from fe_strategy.strategy.curve_store import fit_file, read_stored_fit, store_fit
from fe_strategy.strategy.energy_curve import FIT_GROUP, read_fit
from fe_strategy.study import store as results

GEN2 = (2.717, -20.53, 64.13, -97.43, 139.6)  # eq. 54a
SPEC = {"power_limit_kw": 200.0, "delta_t_cap_k": None, "soc0": 1.0, "t_batt0_c": 25.0, "t_ambient_c": 25.0,
        "resistance_scale": 1.0, "cooling_scale": 1.0, "lap_time_max_s": None, "power_mode": "race",
        "car": {"name": "gen2", "hash": "abc"}, "track": {"name": "marrakesh", "data_hash": "def"},
        "mesh": {"intervals": 300, "degree": 3}}


def _case(path, case_id, cap, used, lap, status="optimal", **spec):
    """A stored case with these figures (no trajectory: the fit needs only the attributes)."""
    results.write_case(path, case_id, spec={**SPEC, "energy_cap_kwh": cap, **spec}, spec_hash=case_id,
                       status=status, message="", index=len(results.case_ids(path)) if path.exists() else 0)
    with h5py.File(path, "r+") as f:
        g = f["cases"][case_id]
        g.attrs["lap_time_s"] = lap if status == "optimal" else np.nan
        g.attrs["energy_kwh"] = used if status == "optimal" else np.nan


@pytest.fixture
def sweep_file(tmp_path):
    path = tmp_path / "synthetic.h5"
    for cap in np.round(np.arange(1.2, 2.01, 0.1), 10):
        used = cap - 0.001  # the solver lands just inside the cap: binding
        _case(path, f"e{cap:g}", float(cap), used, float(np.polyval(GEN2, used)))
    _case(path, "e2.1", 2.1, 2.031, 80.48)          # not binding: the unconstrained lap
    _case(path, "enone", None, 2.032, 80.49)        # no cap: not binding, slower
    _case(path, "e1.1", 1.1, np.nan, np.nan, status="infeasible")
    return path


def test_fit_recovers_the_quartic_and_excludes_non_binding_caps(sweep_file):
    fitted = fit_file(sweep_file)
    curve = fitted.curve
    np.testing.assert_allclose(curve.coefficients, GEN2, rtol=1e-6)
    assert curve.domain_kwh == pytest.approx((1.2, 2.0))
    assert curve.n_points == 9 and curve.rmse_s < 1e-9
    assert curve.unconstrained_lap_s == 80.48 and curve.unconstrained_energy_kwh == 2.031
    binding = dict(zip(fitted.case_ids, fitted.points.binding, strict=True))
    assert not binding["e2.1"] and not binding["enone"] and sum(binding.values()) == 9
    assert fitted.skipped == [("e1.1", "infeasible")]


def test_store_and_read_back(sweep_file):
    store_fit(sweep_file, fit_file(sweep_file))
    assert len(results.case_ids(sweep_file)) == 12  # the cases are kept
    back = read_stored_fit(sweep_file)
    np.testing.assert_allclose(back.curve.coefficients, GEN2, rtol=1e-6)
    assert set(back.case_ids) == set(results.case_ids(sweep_file)) - {"e1.1"}  # results only
    assert np.isinf(back.points.energy_cap_kwh[back.case_ids.index("enone")])
    assert read_fit(sweep_file).coefficients == back.curve.coefficients  # what race-plan --curve reads
    # A refit replaces the group: no attribute of the old one is left behind.
    store_fit(sweep_file, fit_file(sweep_file, degree=2, case_ids=back.case_ids))
    with h5py.File(sweep_file, "r") as f:
        assert len(f[FIT_GROUP].attrs["coefficients"]) == 3 and int(f[FIT_GROUP].attrs["degree"]) == 2


def test_cases_of_two_sweeps_are_refused(sweep_file):
    _case(sweep_file, "soc_half", 1.5, 1.499, 85.0, soc0=0.5)
    with pytest.raises(UserError, match="differ in soc0"):
        fit_file(sweep_file)
    # Naming the cases of one sweep works.
    ids = [c for c in results.case_ids(sweep_file) if c != "soc_half"]
    assert fit_file(sweep_file, case_ids=ids).curve.n_points == 9


def test_no_fit_stored_is_none(tmp_path):
    path = tmp_path / "plain.h5"
    _case(path, "a", 1.0, 1.0, 80.0)
    assert read_stored_fit(path) is None
