"""The generated concurrent step (codegen/concurrent.py, run as C through runtime/generated_estimators.py GeneratedConcurrent)
against the numpy concurrent law (runtime/numpy_laws.py ConcurrentLaw + HistoryStack, the oracle), every step of
recorded closed-loop runs (the paper's runs, shortened, and variants of their options).

Same numerics by design (compared to round-off): the data (z, Psi, W, D), xi2, which stored points are used
(the slots, not only their number), the recordings and the stack's contents, slot by slot; with the oracle's
backward Euler and its numpy copy of the bounded max_min_eig rule (tests/reference/concurrent_numerics.py), the
estimate.
Different by design: the exact exponential step of the oracle's default numerics; from the same estimate and data,
in the scaled coordinates hbar = h / D and the eigenbasis of Thetabar, backward Euler moves each component by
a / (1 + a) where the exact step moves it by 1 - exp(-a) (a = gamma dt lambda >= 0): their difference is at
most EULER_GAP = max_a |1 - a / ((1 + a)(1 - exp(-a)))| of the exact step's move, in the 2-norm of hbar.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from spacecl.errors import ScenarioError
from spacecl.runtime import run_start, simulation
from spacecl.runtime.generated_estimators import GeneratedConcurrent
from spacecl.runtime.numpy_laws import Identifier
from tests.conftest import PAPER
from tests.reference.concurrent_numerics import GeneratedNumerics

_a = np.logspace(-8, 8, 200001)
EULER_GAP = float(np.max(np.abs(1 - _a / ((1 + _a) * -np.expm1(-_a)))))    # 0.2289...
# Round-off of one step (each starts from the step's own estimate): both solve (E + gamma dt Thetabar) hbar+ = rhs,
# LDL^T unpivoted against LU; Thetabar's eigenvalues reach 1e7, cond(E + 0.01 Thetabar) <= 1e5: 1e5 eps = 2e-11.
H_TOL = 1e-10
STACK_TOL = 1e-12      # the stored W^T W, W^T zbar, Psi: the same arithmetic on the same data, summed in other orders


class _Recorder(GeneratedConcurrent):
    log: list = []
    args: tuple = ()

    def __init__(self, *args):
        super().__init__(*args)
        _Recorder.args = args

    def screen(self, sample, accepted, usable):
        _Recorder.log.append([sample, usable])
        return super().screen(sample, accepted, usable)

    def commit(self, dnu=None):
        before = self.x
        step = super().commit(dnu)
        _Recorder.log[-1] += [None if dnu is None else dnu.copy(), before, self.x, self.last_diagnostics.copy(),
                              {k: self.stack_field(k) for k in ("gram", "rhs", "psi", "order", "size")}, step]
        return step


def _recorded(model, scenario, monkeypatch):
    _Recorder.log = []
    monkeypatch.setattr(run_start, "make_estimator", lambda *args: _Recorder(*args))
    simulation.simulate(model, scenario, stepwise=True)     # the loop that calls the patched estimator
    assert len(_Recorder.log) == scenario.steps     # every step went through the recorder
    return _Recorder.log


BASE = PAPER.replace(duration=3.0)
RUNS = {
    "paper fifo": BASE,
    "paper max_min_eig": BASE.replace(estimator={"stack": "max_min_eig"}),
    "max_min_eig, p_high 5": BASE.replace(duration=4.0, estimator={"stack": "max_min_eig", "p_high": 5}),
    "gradient": BASE.replace(estimator={"law": "gradient"}),
    "differenced": BASE.replace(estimator={"accelerations": "differenced"}),
    "relative xi2": BASE.replace(estimator={"xi2_norm": "relative", "xi2_threshold": 0.05, "p_high": 8}),
    "recent, p_high 5": BASE.replace(estimator={"select": "recent", "p_high": 5}),
    "farthest, p_high 5": BASE.replace(estimator={"p_high": 5}),
    "no scaling": BASE.replace(estimator={"scaling": False}),
    "capacity 6": BASE.replace(estimator={"capacity": 6, "p_high": 4}),
}


def _views(stack, slots):
    """The oracle stack's fields laid out as the step's state (slot-major, matrices column-major)."""
    upper = [(i, j) for j in range(10) for i in range(j + 1)]       # the packed layout of the step's grams
    gram = np.zeros((slots, len(upper)))
    gram[:stack.capacity] = stack.gram[:, [i for i, _ in upper], [j for _, j in upper]]
    rhs = np.zeros((slots, 10))
    rhs[:stack.capacity] = stack.rhs
    order = np.zeros(slots)
    order[:stack.capacity] = stack.order
    psi = np.zeros((slots, 60))
    psi[:stack.capacity] = stack.psi.reshape(-1, 6, 10).transpose(0, 2, 1).reshape(-1, 60)  # to column-major
    return {"gram": gram.ravel(), "rhs": rhs.ravel(), "psi": psi.ravel(), "order": order,
            "size": np.array([stack.size])}


def _close(ours, theirs, tol):
    scale = max(np.abs(theirs).max(), 1e-300)
    return np.abs(ours - theirs).max() <= tol * scale


@pytest.mark.parametrize("run", sorted(RUNS))
def test_every_step_of_a_recorded_run_equals_the_oracle(paper_model, monkeypatch, run):
    scenario = RUNS[run]
    log = _recorded(paper_model, scenario, monkeypatch)
    model, config, *_ = _Recorder.args
    oracle = Identifier(*_Recorder.args)
    dt = scenario.dt
    oracle.law = GeneratedNumerics(config, oracle.law.x, dt, 6)
    law, stack = oracle.law, oracle.law.stack
    slices = dict(_diag_slices(paper_model))
    slots = slices["selected"].stop - slices["selected"].start
    previous = None
    counts = {"updates": 0, "recorded": 0, "replaced": 0, "partial": 0, "euler": 0.0}
    for sample, usable, dnu, before, after, diag, fields, step in log:
        assert _close(before, law.x, H_TOL)
        law.x = before.copy()       # every step from the same estimate: round-off does not accumulate
        rows = None
        if usable:
            if config.accelerations == "exact_plant":
                rows = oracle.rows(sample, dnu=dnu)
            elif previous is not None:
                rows = oracle.rows(sample, previous)
            previous = sample
        assert bool(diag[slices["updated"]][0]) == (rows is not None)
        if rows is None:
            assert np.array_equal(after, before)
            continue
        counts["updates"] += 1
        size_before, count_before = (stack.size, stack._count) if stack else (0, 0)
        expected = law.update(rows)
        assert step.p_used == expected.p_used
        assert math.isclose(step.xi2, expected.xi2, rel_tol=1e-12, abs_tol=1e-300)
        np.testing.assert_allclose(step.d, expected.d, rtol=1e-12)
        selected = np.flatnonzero(diag[slices["selected"]])
        if stack is not None and size_before:
            assert np.array_equal(selected, stack.last_selected), "other stored points used"
            counts["partial"] += 0 < len(selected) < size_before
        else:
            assert len(selected) == 0
        if stack is not None:
            recorded = stack._count > count_before
            assert bool(diag[slices["recorded"]][0]) == recorded
            counts["recorded"] += recorded
            counts["replaced"] += recorded and size_before == stack.size
            for name, value in _views(stack, slots).items():
                assert _close(fields[name], value, STACK_TOL), f"stack field {name} differs"
        assert _close(after, law.x, H_TOL), f"h differs by {np.abs(after - law.x).max():.3g}"
        # against the exact step from the same estimate and data (the oracle's reference numerics)
        gram, rhs, scale = law.terms
        lam, V = np.linalg.eigh(gram * np.outer(scale, scale))
        rate = np.maximum(lam * config.gamma * dt, 1e-300)
        em = np.expm1(-rate)
        c = V.T @ (before / scale)
        exact = scale * (V @ (c * (1 + em) - (em * config.gamma * dt / rate) * (V.T @ (scale * rhs))))
        move = np.linalg.norm((exact - before) / scale)
        gap = np.linalg.norm((after - exact) / scale)
        assert gap <= EULER_GAP * move * (1 + 1e-9) + 1e-12 * np.linalg.norm(before / scale)
        counts["euler"] = max(counts["euler"], gap / max(move, 1e-300))
        assert step.lambda_min >= max(lam[0], 0) - 1e-9 * lam[-1]          # an upper bound (Rayleigh quotient)
    assert counts["updates"] > 250
    if config.law == "concurrent":
        assert counts["recorded"] >= stack.capacity
    if config.stack == "max_min_eig":
        assert counts["replaced"] > 0, "the max_min_eig stack never replaced a point"
    if config.p_high < stack_capacity(config):
        assert counts["partial"] > 0, "the selection of past points was never exercised"


def _recorded_calls(model, scenario, monkeypatch) -> list:
    """Every call of the generated concurrent step in a run of `scenario`: (its inputs, its outputs), copies."""
    calls = []

    class _Calls(GeneratedConcurrent):
        def __init__(self, *args):
            super().__init__(*args)
            fn, call = self._fn, self._fn.call_unchecked

            def recorded():
                inputs = [x.copy() for x in fn.inputs]
                status = call()
                calls.append((inputs, [y.copy() for y in fn.outputs]))
                return status
            monkeypatch.setattr(fn, "call_unchecked", recorded)

    monkeypatch.setattr(run_start, "make_estimator", lambda *args: _Calls(*args))
    simulation.simulate(model, scenario, stepwise=True)     # the loop that calls the patched estimator
    return calls


@pytest.mark.parametrize("run", ["paper max_min_eig", "max_min_eig, p_high 5", "differenced", "capacity 6"])
def test_the_step_called_in_place_gives_the_same_bits(paper_model, monkeypatch, run):
    """embedded/loop.c calls the concurrent step with its state output the state input itself (codegen/c_patches.py
    skips the copy of the stack then, and checks the C for it). Every call of a recorded run (the rule deciding and
    replacing, the sums over several points, differenced samples, fewer slots) replayed in place: the same bits in
    every output."""
    calls = _recorded_calls(paper_model, RUNS[run], monkeypatch)
    fn = paper_model.workspace().concurrent_step
    fn._res[0] = fn.inputs[0].ctypes.data          # the state's output buffer is its input buffer
    replaced = 0
    for inputs, outputs in calls:
        for buffer, value in zip(fn.inputs, inputs):
            buffer[...] = value
        assert fn.call_unchecked() == 0
        assert np.array_equal(fn.inputs[0], outputs[0], equal_nan=True)
        for ours, theirs in zip(fn.outputs[1:], outputs[1:]):
            assert np.array_equal(ours, theirs, equal_nan=True)
        replaced += not np.array_equal(inputs[0], outputs[0])
    assert len(calls) > 250 and replaced > 250


@pytest.mark.parametrize("p_low, chosen", [(1, [3]), (2, [3, 7]), (0, [])])
def test_of_equally_far_points_the_lower_slots_are_used(paper_model, monkeypatch, p_low, chosen):
    """Eq. (13)'s choice among ties, by both branches of the generated selection (p <= 1: the first of the
    largest distance; p > 1: the rank of every point): a full stack whose slots 3, 7 and 11 hold the same Psi, far
    from the sample's; p = p_low (xi2 never above its threshold) points are used, the lowest slots first."""
    from spacecl.codegen.layout import field_slices
    last, _ = _recorded_calls(paper_model, BASE, monkeypatch)[-1]
    layouts = paper_model.manifest["layouts"]
    fields, params = field_slices(layouts["concurrent_state"]), field_slices(layouts["concurrent_parameters"])
    fn = paper_model.workspace().concurrent_step
    for buffer, value in zip(fn.inputs, last):
        buffer[...] = value
    state, p = fn.inputs[0], fn.inputs[7]
    assert state[fields["size"]][0] == 20
    fn.call_unchecked()
    far = 10 * fn.outputs[5].ravel(order="F")                  # 10 Psi: 81 ||Psi||^2 from the sample's Psi
    psi = state[fields["psi"]].reshape(20, 60)
    psi[[3, 7, 11]] = far
    p[params["xi2_threshold"]], p[params["p_low"]] = 1e300, p_low
    fn.call_unchecked()
    selected = np.flatnonzero(fn.outputs[3][dict(_diag_slices(paper_model))["selected"]])
    assert selected.tolist() == chosen


def stack_capacity(config):
    return config.capacity if config.law == "concurrent" else 0


def _diag_slices(model):
    from spacecl.codegen.layout import field_slices
    return field_slices(model.manifest["layouts"]["concurrent_diagnostics"]).items()


def test_a_stack_larger_than_generated_is_refused(paper_model):
    with pytest.raises(ScenarioError, match="stack slots"):
        simulation.simulate(paper_model, BASE.replace(duration=0.1, estimator={"capacity": 21}))


def test_the_paper_runs_through_the_generated_step(paper_model):
    from spacecl.runtime.estimator import make_estimator
    est = make_estimator(paper_model, PAPER.estimator, np.zeros((24, 24)), paper_model.h_true, 0.01, 1e-4)
    assert isinstance(est, GeneratedConcurrent)


@pytest.mark.parametrize("h0", [
    [1 / 30, -0.27, 0.0, 0.43, 13.98, -0.69, 0.13, 16.78, 0.51, 14.05],      # Table 1: consistent
    [-0.01, 0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 1.0, 0.0, 5.0],                   # 1/m < 0, triangle inequality broken
    [0.02, 0.0, 0.0, 0.0, 2.0, 1.5, 0.0, 2.0, 0.0, 1.0],                     # indefinite
])
def test_the_step_gives_the_consistent_estimate(paper_model, h0):
    """h_control of the concurrent step (codegen/estimation.py consistent_parameters, by Jacobi in the C) against
    the numpy projection (runtime/estimates.py, LAPACK's eigh), from the step's no-sample call at the start."""
    from spacecl.runtime.estimates import consistent_parameters
    h0 = np.array(h0)
    law = GeneratedConcurrent(paper_model, BASE.estimator, None, h0, BASE.dt, BASE.controller.inv_mass_floor)
    expected, projected = consistent_parameters(h0, BASE.controller.inv_mass_floor)
    np.testing.assert_allclose(law.h_control, expected, rtol=1e-10, atol=1e-12 * np.abs(expected).max())
    assert law.projected == projected and np.array_equal(law.h, h0)
