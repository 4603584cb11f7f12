"""An estimate that knows its error (issue 22, item 6): h_sigma in the summary and the series, `identified`, an
estimate that stays at the prior without excitation, an early outlier that does not lock the gate out, and a
diverging law stopped. (h_sigma against a numpy oracle step by step: tests/test_estimator_step.py.)"""

from __future__ import annotations

import numpy as np
import pytest

from spacecl.runtime.estimates import OUTLIER_BURST
from spacecl.runtime.scenario import Scenario
from spacecl.runtime.run_summary import IDENTIFIED_SHARE, identification_verdict, parameter_scale
from spacecl.runtime.simulation import simulate
from spacecl.errors import SimulationDiverged

NOMINAL = Scenario()        # nominal sensors, the information law on the reduced form, 200 s


@pytest.mark.parametrize("changes", [{"controller": {"amplitude": 0.0}},
                                     {"truth": {"mass": 0.01, "com": [0.01, 0.0, 0.02],
                                                "inertia": [2e-6, 0.0, 0.0, 2e-6, 0.0, 2e-6]}}],
                         ids=["no excitation", "a 10 g target"])
def test_without_information_the_estimate_stays_at_the_guess_and_says_so(paper_model, changes):
    """The arm barely moves, or the target is too light to feel: the data never outweigh the prior, the
    estimate is the initial guess (no larger error than it: it was 8.7e7 off), h_sigma is the prior's and
    `identified` is false."""
    r = simulate(paper_model, NOMINAL.replace(duration=30.0, **changes))
    s = r.summary
    initial = r.series["param_error"][0].max()
    assert s["param_error_final_max"] <= initial * (1 + 1e-12)
    assert s["identified"] is False and min(s["h_sigma_relative"]) > 1.0
    assert s["stopped"] is None


@pytest.mark.parametrize("prioritization, seed", [("pinv", 0), ("qp", 3)])
def test_a_nominal_run_is_identified_and_its_errors_are_within_4_sigma(paper_model, prioritization, seed):
    s = simulate(paper_model, NOMINAL.replace(seed=seed, controller={"prioritization": prioritization})).summary
    sigma = np.array(s["h_sigma"])
    assert s["identified"] is True and max(s["h_sigma_relative"]) <= IDENTIFIED_SHARE
    assert np.all(np.abs(np.array(s["h_final"]) - paper_model.h_true) <= 4.0 * sigma)    # measured: 2.84 sigma
    assert np.all(sigma > 0)


def test_the_series_carry_h_sigma_and_it_shrinks(paper_model):
    r = simulate(paper_model, NOMINAL.replace(duration=20.0))
    sigma = r.series["h_sigma"]
    assert sigma.shape == r.series["h"].shape and np.isnan(sigma[-1]).all()    # after each row's step
    np.testing.assert_array_equal(sigma[-2], r.summary["h_sigma"])
    assert np.all(sigma[-2] < 1e-2 * sigma[0])


def test_an_early_outlier_does_not_lock_the_gate_out_of_good_data(paper_model):
    """An outlier in the first sample enters before the test can act; the good samples after it then look like
    outliers. After each burst of them the data so far count a tenth (an alarm), and within a few the run
    identifies as without the outlier (it rejected 165 good samples and ended 0.37 off at 30 s; measured now:
    4-5 alarms, 30-40 samples rejected, 1 % from 3.6-6.7 s over seeds 0-3)."""
    s = simulate(paper_model, NOMINAL.replace(duration=30.0, faults={"outlier_at": [0.0]})).summary
    assert 1 <= s["residual_alarms"] <= 6 and s["samples_rejected"] <= OUTLIER_BURST * s["residual_alarms"]
    assert s["t_converge"] is not None and s["t_converge"] < 10.0 and s["param_error_final_max"] < 1e-3
    assert s["identified"] is True


def test_a_diverging_law_is_stopped_and_reported_as_diverged(paper_model):
    """The gradient law on the reduced form left h at 3.8e15 by 200 s, reported as finished."""
    with pytest.raises(SimulationDiverged, match=r"the estimate diverged: parameter \d+ at .* scales of the initial "
                                                 r"guess away from it at t = "):
        simulate(paper_model, NOMINAL.replace(estimator={"law": "gradient"}))
    try:
        simulate(paper_model, NOMINAL.replace(estimator={"law": "gradient"}))
    except SimulationDiverged as err:
        assert err.result.summary["stopped"] == "diverged" and err.result.summary["identified"] is False


def test_identified_means_every_sigma_within_one_percent_of_its_scale(paper_model):
    h = paper_model.h_true
    scale = parameter_scale(h)
    inside = identification_verdict(h, 0.99 * IDENTIFIED_SHARE * scale)
    assert inside["identified"] is True and inside["identification_scale"] == scale.tolist()
    one_out = 0.99 * IDENTIFIED_SHARE * scale
    one_out[7] = 1.01 * IDENTIFIED_SHARE * scale[7]
    assert identification_verdict(h, one_out)["identified"] is False
    assert identification_verdict(h, np.full(10, np.nan))["identified"] is False     # no covariance (concurrent)


def test_the_cramer_rao_bound_of_the_runs_data(paper_model, monkeypatch):
    """h_crlb_sigma: the Fisher information of the true rows at the true states under the sensor covariance
    (with the prior). On a nominal run the information law's h_sigma is at the bound (its covariance is that
    information at the estimate) and every error within 6 of it; the strided sum is the full one to 1 % (0.46 %
    measured at 60 s); the forms without reduced rows give none."""
    from spacecl.runtime import crlb
    s = simulate(paper_model, NOMINAL.replace(duration=60.0)).summary
    bound, sigma = np.array(s["h_crlb_sigma"]), np.array(s["h_sigma"])
    assert np.all((0.8 < sigma / bound) & (sigma / bound < 1.25))
    assert np.all(np.abs(np.array(s["h_final"]) - paper_model.h_true) <= 6.0 * bound)
    monkeypatch.setattr(crlb, "STRIDE", 1)
    full = np.array(simulate(paper_model, NOMINAL.replace(duration=60.0)).summary["h_crlb_sigma"])
    np.testing.assert_allclose(bound, full, rtol=1e-2)
    quiet = simulate(paper_model, NOMINAL.replace(duration=30.0, controller={"amplitude": 0.0})).summary
    assert min(np.array(quiet["h_crlb_sigma"]) / parameter_scale(paper_model.h_true)) > 0.01     # no information
    derivative = simulate(paper_model, NOMINAL.replace(duration=2.0, estimator={"form": "derivative"})).summary
    assert derivative["h_crlb_sigma"] is None


def test_the_bound_of_an_encoder_only_run_is_the_windows(paper_model):
    """With encoder-only rates the rows are built at the encoder window's sample, whose rate errors have 1 / 1540
    the variance of one differenced sample's: the bound takes the window's covariance, so the information law's
    h_sigma is at it (0.91-1.02 measured at 60 s; with the differenced covariance it was 1/39 of it) and every
    error within 6 of it."""
    s = simulate(paper_model, NOMINAL.replace(duration=60.0, sensors={"joint_rate_source": "encoders"})).summary
    bound, sigma = np.array(s["h_crlb_sigma"]), np.array(s["h_sigma"])
    assert np.all((0.8 < sigma / bound) & (sigma / bound < 1.25))
    assert np.all(np.abs(np.array(s["h_final"]) - paper_model.h_true) <= 6.0 * bound)


def test_the_summary_carries_the_scales_that_normalise_its_errors(paper_model):
    """summary.param_error_scale is parameter_scale(h*), and param_error_final is |h_final - h*| over it."""
    from spacecl.runtime.scenario import Scenario
    s = simulate(paper_model, Scenario().replace(duration=2.0)).summary
    h_true = np.array(paper_model.h_true)
    assert s["param_error_scale"] == parameter_scale(h_true).tolist()
    np.testing.assert_allclose(s["param_error_final"], np.abs(np.array(s["h_final"]) - h_true) /
                               np.array(s["param_error_scale"]), rtol=1e-15)
