"""The closed loop with realistic sensors: the default estimator's thresholds on short runs, no plant
acceleration reaching the estimator or the controller, faults screened and survived, capture with residual
momentum. (The 200 s thresholds over seeds are the committed study of docs/noise, `spacecl noise-study`.)"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from spacecl.runtime import plant as plant_module
from spacecl.runtime.scenario import Scenario, load_scenario
from spacecl.runtime.simulation import simulate


@pytest.mark.parametrize("prioritization", ["pinv", "qp"])
def test_default_estimator_with_nominal_sensors_meets_the_early_thresholds(paper_model, prioritization):
    """Issue thresholds at nominal noise: below 5 % from 10 s and 1 % from 20 s (here on 25 s runs), L too."""
    s = simulate(paper_model, Scenario(duration=25.0, seed=3).replace(
        controller={"prioritization": prioritization})).summary
    assert s["sensors"]["preset"] == "nominal" and not s["sensors"]["noise_free"]
    assert s["t_converge_5pct"] is not None and s["t_converge_5pct"] <= 10.0
    assert s["t_converge"] is not None and s["t_converge"] <= 20.0
    assert s["param_error_final_max"] < 3e-3          # 1e-3 is the bound at 200 s; 25 s has 8x less data
    assert s["L_error"] < 3e-3 and s["samples_rejected"] == 0


def test_default_estimator_without_noise_converges_within_5s(paper_model):
    s = simulate(paper_model, Scenario(duration=6.0).replace(sensors={"preset": "none"})).summary
    assert s["t_converge"] is not None and s["t_converge"] <= 5.0
    assert s["param_error_final_max"] < 1e-6 and s["L_error"] < 1e-6


def test_no_plant_acceleration_reaches_the_estimator_or_the_controller(paper_model, monkeypatch):
    """With the plant's reported accelerations replaced by NaN, the default run is unchanged (only the log
    of dw_b differs): nothing but the sensor samples reaches the loop."""
    scenario = Scenario(duration=3.0)
    clean = simulate(paper_model, scenario, stepwise=True)      # the loop that calls the patched plant
    step = plant_module.Plant.step

    def poisoned(self, u):
        step(self, u)
        return np.full_like(self.dnu, np.nan)

    monkeypatch.setattr(plant_module.Plant, "step", poisoned)
    poisoned_run = simulate(paper_model, scenario, stepwise=True)
    np.testing.assert_array_equal(poisoned_run.series["h"], clean.series["h"])
    np.testing.assert_array_equal(poisoned_run.series["qb"], clean.series["qb"])
    np.testing.assert_array_equal(poisoned_run.series["ddtheta_cmd"], clean.series["ddtheta_cmd"])


def test_faults_are_screened_counted_and_survived(paper_model):
    """A NaN sample, 10 s of stale data, a 10 s dropout and two outliers: the run completes, every sample is
    counted by reason, the estimate recovers and the base stays within 1 deg."""
    faults = {"nan_at": [5.0], "stale": [[8.0, 18.0]], "dropout": [[20.0, 30.0]], "outlier_at": [33.0, 34.0],
              "outlier_size": 0.05}
    result = simulate(paper_model, Scenario(duration=40.0).replace(faults=faults))
    s = result.summary
    by = s["samples_rejected_by_reason"]
    assert by["non_finite"] == 1 and by["outlier"] == 2
    assert by["stale"] == pytest.approx(1000, abs=1) and by["dropout"] == pytest.approx(1000, abs=1)
    assert s["samples_rejected"] == sum(by.values())
    assert s["param_error_final_max"] < 5e-3 and s["base_attitude_max_deg"] < 1.0
    t, rates = result.series["t"], result.series["dtheta"]
    during = (t > 20.0 + 1.0) & (t < 30.0)            # the hold brakes the joints during the dropout, to the rates
    assert np.abs(rates[during]).max() < 5 * 1e-4     # that carry the base's momentum: within 5 sigma of the tachometer
    assert np.abs(result.series["attitude_deg"][(t >= 8.0) & (t < 30.0)]).max() < 0.05     # the base held
    rejected = result.series["rejected"]
    assert np.all(rejected[(t > 8.05) & (t < 17.95)] >= 0)


def test_zero_quaternion_samples_are_refused_without_aborting(paper_model, monkeypatch):
    from spacecl.runtime import sensors
    measure = sensors.SensorSuite.measure

    def zero_quaternion(self, t, qb, theta, nu, out=None):
        sample = measure(self, t, qb, theta, nu, out)
        if sample is not None and abs(t - 1.0) < 1e-9:
            sample.qb[:] = 0.0               # a view of the logged row: the log shows it too
        return sample

    monkeypatch.setattr(sensors.SensorSuite, "measure", zero_quaternion)
    s = simulate(paper_model, Scenario(duration=2.0), stepwise=True).summary     # the loop that calls measure
    assert s["samples_rejected_by_reason"]["quaternion"] == 1


def test_capture_with_residual_momentum(paper_model):
    """A tumbling capture with linear momentum: the reduced form (valid for any P) identifies h and L about the
    system CoM; the residual test detects P and estimates it."""
    capture = {"base_angular_velocity": [0.01, -0.02, 0.005], "joint_rates": [0.05, 0.0, -0.05, 0.1, 0.0, 0.02],
               "linear_momentum": [1.0, -0.5, 0.3]}
    s = simulate(paper_model, Scenario(duration=30.0).replace(capture=capture)).summary
    np.testing.assert_allclose(s["P_true"], capture["linear_momentum"], atol=1e-9)
    assert np.linalg.norm(s["L_true"]) > 0.3
    assert s["L_error"] < 3e-3 and s["param_error_final_max"] < 3e-3
    assert s["linear_momentum_detected"]
    assert np.abs(np.array(s["P_estimate"]) - capture["linear_momentum"]).max() < 4 * s["P_estimate_sigma"] + 0.05
    at_rest = simulate(paper_model, Scenario(duration=5.0)).summary
    assert not at_rest["linear_momentum_detected"] and np.abs(at_rest["L_true"]).max() < 1e-9


def test_joint_lock_and_actuator_saturation(paper_model):
    faults = {"joint_lock": [2, 3.0], "accel_limit": 0.05}
    result = simulate(paper_model, Scenario(duration=6.0).replace(faults=faults))
    t = result.series["t"]
    assert np.abs(result.series["dtheta"][t > 3.0 + 0.015, 1]).max() < 1e-12
    applied, commanded = result.series["ddtheta_applied"][:-1], result.series["ddtheta_cmd"][:-1]
    free = np.delete(np.arange(6), 1)
    assert np.abs(applied[:, free]).max() <= 0.05 + 1e-15 < np.abs(commanded[:, free]).max()
    assert np.isfinite(result.series["h"]).all()


L_BIAS_BOUND = 1e-2     # N m s (see the test)


def random_target(rng):
    """A physically consistent target: mass 10-300 kg, CoM in a 1 m box, principal moments from a radius of
    gyration of 0.15-0.6 m that satisfy the triangle inequality, turned by a random rotation."""
    mass = float(np.exp(rng.uniform(np.log(10.0), np.log(300.0))))
    while True:
        moments = rng.uniform(0.3, 1.0, 3) * mass * rng.uniform(0.15, 0.6) ** 2
        if all(moments[i] < moments[(i + 1) % 3] + moments[(i + 2) % 3] for i in range(3)):
            break
    rotation, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    inertia = rotation @ np.diag(moments) @ rotation.T
    return {"mass": mass, "com": tuple(rng.uniform(-0.5, 0.5, 3)),
            "inertia": tuple(inertia[r, c] for r, c in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)))}


@pytest.mark.parametrize("seed", [21, 22])
def test_targets_never_seen_are_identified_with_nominal_sensors(paper_model, seed):
    rng = np.random.default_rng(seed)
    scenario = Scenario(duration=30.0, seed=seed).replace(truth=random_target(rng),
                                                          estimator={"initial": float(rng.uniform(0.3, 1.7))})
    s = simulate(paper_model, scenario).summary
    assert s["t_converge"] is not None and s["t_converge"] <= 20.0
    # L carries a bias of a few 1e-3 N m s that the trajectory sets and L_sigma does not cover (seed 21: 5.1e-3,
    # 9 L_sigma, with the controller given the prior mean until the data are well posed; 2.96e-3 with the
    # running estimate before that): bounded here by 1e-2, the covariance's consistency is issue 22, item 6
    assert s["param_error_final_max"] < 1e-2 and s["L_error"] < L_BIAS_BOUND


@pytest.mark.parametrize("prioritization, seed", [("pinv", 1), ("qp", 0)])
def test_the_hold_keeps_the_base_still_through_the_stale_and_dropout_periods(paper_model, prioritization, seed):
    """scenarios/sensor_faults.toml, 200 s (the C loop): through its 10 s stale period and its 10 s dropout the base
    stays within 0.05 deg, and the estimate ends below the nominal 1e-3; the joints braking each on its own
    (hold_reactionless = false) turn the base beyond it."""
    path = Path(__file__).resolve().parents[1] / "scenarios" / "sensor_faults.toml"
    worst = {}
    for reactionless in (True, False):
        scenario = load_scenario(path).replace(seed=seed, controller={
            "prioritization": prioritization, "hold_reactionless": reactionless})
        result = simulate(paper_model, scenario)
        t, attitude = result.series["t"], np.abs(result.series["attitude_deg"])
        held = ((t >= 60.0) & (t < 72.0)) | ((t >= 80.0) & (t < 92.0))     # each period and 2 s after it
        worst[reactionless] = attitude[held].max()
        if reactionless:
            assert result.summary["loop"] == "c" and result.summary["param_error_final_max"] < 1e-3
    assert worst[True] < 0.05 < worst[False]
