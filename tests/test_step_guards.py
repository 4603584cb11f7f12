"""The generated steps guard their own inputs (codegen/screening.py `step_guard`, `sample_guard`): a state with an
entry that is not finite (or beyond 1e30) starts the estimator or controller step over from its initial state,
flagged state_reset; a sample marked usable whose readings are not finite, beyond 1e30 or whose quaternion is not
unit is not used by any step, the concurrent one included, flagged input_fault. Each
case is compared to the very same step called on the initial state, or with usable = 0: to the bit."""

from __future__ import annotations

import numpy as np
import pytest

from spacecl.codegen.layout import example_inputs, field_slices, vector

QUATERNIONS = {"zero": np.zeros(4), "norm 2": np.array([2.0, 0.0, 0.0, 0.0]), "NaN": np.array([np.nan, 0, 0, 1.0])}
READINGS = {"1e300 in theta": ("theta", 2, 1e300), "inf in nu": ("nu", 4, np.inf), "NaN in r0": ("qb", 0, np.nan)}
STEPS = {"estimator_step": ("estimator_state", "estimator_diagnostics"),
         "controller_step": ("controller_state", "controller_diagnostics"),
         "controller_qp_step": ("controller_state", "controller_qp_diagnostics")}
SAMPLE_GUARDED = {**STEPS, "concurrent_step": ("concurrent_state", "concurrent_diagnostics")}   # no state reset


def _call(fn, values: dict) -> list[np.ndarray]:
    """An unchecked call (NaN and inf are inputs here) on inputs by name; copies of the outputs."""
    for name, buffer in zip(fn.input_names, fn.inputs):
        buffer[...] = np.reshape(values[name], buffer.shape, order="F")
    fn.call_unchecked()
    return [out.copy() for out in fn.outputs]


def _inputs(model, step: str) -> dict:
    rng = np.random.default_rng(31)
    quat = rng.normal(size=4)
    pool = example_inputs(model.manifest, quat / np.linalg.norm(quat))
    qb = np.r_[0.1, -0.2, 0.3, quat / np.linalg.norm(quat)]
    values = {"qb": qb, "theta": 0.3 * np.sin(np.arange(1.0, 7.0)), "nu": 0.01 * np.cos(np.arange(12.0)),
              "h_hat": model.h_true, "usable": [1.0], "ddtheta": np.linspace(-0.1, 0.1, 6), "t": [1.25],
              "dnu": 0.02 * np.sin(np.arange(12.0)), **pool}
    state = SAMPLE_GUARDED[step][0]
    values["state"] = values[state]
    values["p"] = values[{"controller_state": "controller_p", "estimator_state": "estimator_p",
                          "concurrent_state": "concurrent_p"}[state]]
    return {name: values[name] for name in getattr(model.workspace(), step).input_names}


def _diagnostics(model, step: str, outputs) -> dict:
    layout = model.manifest["layouts"][SAMPLE_GUARDED[step][1]]
    diag = outputs[getattr(model.workspace(), step).output_names.index(SAMPLE_GUARDED[step][1])]
    return {name: diag[s] for name, s in field_slices(layout).items()}


def _initial_state(model, step: str, values: dict) -> np.ndarray:
    if step == "estimator_step":
        x0 = values["estimator_p"][field_slices(model.manifest["layouts"]["estimator_parameters"])["x0"]]
        return vector(model.manifest["layouts"]["estimator_state"], {"x": x0})
    return vector(model.manifest["layouts"]["controller_state"], {})


@pytest.mark.parametrize("step", sorted(STEPS))
@pytest.mark.parametrize("where", [0, 5, 13, -1])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -1e31])
def test_a_corrupted_state_starts_the_step_over(paper_model, step, where, bad):
    fn = getattr(paper_model.workspace(), step)
    values = _inputs(paper_model, step)
    state_name = fn.input_names[0]
    values[state_name] = values[state_name].copy()
    clean = _call(fn, {**values, state_name: _initial_state(paper_model, step, values)})
    values[state_name][where] = bad
    ours = _call(fn, values)
    assert _diagnostics(paper_model, step, ours)["state_reset"] == 1.0
    assert _diagnostics(paper_model, step, clean)["state_reset"] == 0.0
    diag_index = fn.output_names.index(STEPS[step][1])
    for i, (a, b) in enumerate(zip(ours, clean)):
        if i == diag_index:      # the same but for the flag
            flag = field_slices(paper_model.manifest["layouts"][STEPS[step][1]])["state_reset"]
            a, b = np.delete(a, flag), np.delete(b, flag)
        np.testing.assert_array_equal(a, b, err_msg=fn.output_names[i])
    assert np.isfinite(ours[0]).all()


@pytest.mark.parametrize("step", sorted(SAMPLE_GUARDED))
@pytest.mark.parametrize("case", sorted(QUATERNIONS) + sorted(READINGS))
def test_a_sample_that_is_not_a_reading_is_not_used(paper_model, step, case):
    """A caller that marks such a sample usable gets what usable = 0 gives, and input_fault (an estimator step's
    `accepted` 0, a controller step's `holding` 1)."""
    fn = getattr(paper_model.workspace(), step)
    values = _inputs(paper_model, step)
    if case in QUATERNIONS:
        values["qb"] = np.r_[values["qb"][:3], QUATERNIONS[case]]
    else:
        name, i, value = READINGS[case]
        values[name] = values[name].copy()
        values[name][i] = value
    ours = _call(fn, values)
    held = _call(fn, {**values, "usable": [0.0]})
    diag = _diagnostics(paper_model, step, ours)
    assert diag["input_fault"] == 1.0 and _diagnostics(paper_model, step, held)["input_fault"] == 0.0
    refused = {"estimator_step": ("accepted", 0.0), "concurrent_step": ("updated", 0.0)}.get(step, ("holding", 1.0))
    assert diag[refused[0]] == refused[1]
    flag = field_slices(paper_model.manifest["layouts"][SAMPLE_GUARDED[step][1]])["input_fault"]
    diag_index = fn.output_names.index(SAMPLE_GUARDED[step][1])
    for i, (a, b) in enumerate(zip(ours, held)):
        if i == diag_index:
            a, b = np.delete(a, flag), np.delete(b, flag)
        np.testing.assert_array_equal(a, b, err_msg=fn.output_names[i])


def test_a_good_sample_is_used(paper_model):
    for step in SAMPLE_GUARDED:
        fn = getattr(paper_model.workspace(), step)
        diag = _diagnostics(paper_model, step, _call(fn, _inputs(paper_model, step)))
        assert diag["input_fault"] == 0.0 and diag.get("state_reset", 0.0) == 0.0
        assert diag.get("accepted", diag.get("updated", 1.0)) == 1.0 and diag.get("holding", 0.0) == 0.0
