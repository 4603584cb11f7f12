"""The excitation designed for the arm (runtime/excitation.py, `spacecl excite`): the Fourier series' limits,
the criterion and its penalties, the design and the scenario file it writes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from spacecl.codegen.layout import FOURIER_TERMS
from spacecl.runtime import excitation
from spacecl.runtime.cli import main
from spacecl.runtime.controller import REFERENCE_SHARE, fourier_basis, joint_reference, series_extent
from spacecl.runtime.scenario import load_scenario, truth_parameters
from spacecl.errors import ScenarioError
from tests.conftest import PAPER

SHORT = """\
# a short design case on the paper's arm
model = "paper6dof"
duration = 30.0
seed = 3

[sensors]
preset = "nominal"         # the sensors the Cramer-Rao bound is taken under

[controller]
prioritization = "qp"
amplitude = 0.4            # the reference the design replaces
"""


@pytest.fixture
def short(tmp_path):
    path = tmp_path / "short.toml"
    path.write_text(SHORT)
    return path


def test_the_basis_is_the_series_and_its_derivatives():
    """fourier_basis against central differences of its own series (the generated series is tested against the
    direct formula in tests/test_controller.py): the rate and acceleration columns are the derivatives."""
    t, h = np.linspace(0.0, 9.0, 7), 1e-4
    for d in (1, 2):
        numeric = (fourier_basis(9.0, t + h, d - 1) - fourier_basis(9.0, t - h, d - 1)) / (2 * h)
        np.testing.assert_allclose(fourier_basis(9.0, t, d), numeric, rtol=1e-6, atol=1e-7)
    assert fourier_basis(9.0, np.zeros(1)).shape == (1, 2 * FOURIER_TERMS) and not fourier_basis(9.0, np.zeros(1)).any()


def test_the_design_space_keeps_each_joint_within_its_share_of_the_limits(paper_model):
    """Any candidate maps to a series whose position, rate and acceleration stay within REFERENCE_SHARE of each
    joint's room and limits (checked on a grid four times finer than series_extent's), and a candidate already
    within them is kept as it is."""
    space = excitation._Space(paper_model, PAPER, 20.0, 3, math.inf)
    rng = np.random.default_rng(5)
    lim = paper_model.limits
    t = np.linspace(0.0, 20.0, 4 * 64 * FOURIER_TERMS)
    for scale in (0.01, 1.0, 6.0):
        a, b = space.coefficients(scale * rng.standard_normal(space.start().size))
        c = np.hstack([a, b]).T
        for d, bound in enumerate((lim.upper, lim.rate, lim.acceleration)):
            assert np.all(np.abs(fourier_basis(20.0, t, d) @ c).max(axis=0) <= REFERENCE_SHARE * bound * 1.01)
    small = 1e-3 * rng.standard_normal(space.start().size)
    a, b = space.coefficients(small)
    np.testing.assert_array_equal(np.hstack([a[:, :3], b[:, :3]]).reshape(6, 2, 3).ravel(),
                                  small.reshape(6, 2, 3).ravel())


def test_the_criterion_penalises_what_the_run_passes(paper_model, short):
    """The predicted run is at the prior mean (the estimator starts at its truth); a reference the pseudoinverse
    cannot keep within the rate limits, or a base attitude bound below what the run turns, adds PENALTY and the
    excess; the QP's run within its bounds adds nothing."""
    scenario = load_scenario(short)
    predicted = excitation.prior_scenario(scenario, paper_model, 6.0)
    assert predicted.duration == 6.0 and predicted.estimator.initial == 1.0
    np.testing.assert_allclose(truth_parameters(predicted, paper_model.h_true),
                               0.8 * truth_parameters(scenario, paper_model.h_true), rtol=1e-14)
    fine = excitation.evaluate(paper_model, predicted)
    assert fine.excess == 0.0 and 0.0 < fine.sigma < 1.0 and fine.objective == math.log10(fine.sigma)
    tight = excitation.evaluate(paper_model, predicted, attitude_bound=1e-9)
    assert tight.excess > 0 and tight.objective > fine.objective + excitation.PENALTY
    assert tight.passed == ("attitude bound",) and fine.passed == ()
    fast = predicted.replace(controller={"prioritization": "pinv", "amplitude": 1.0, "period": 8.0})
    passes = excitation.evaluate(paper_model, fast)
    assert passes.excess > 0 and passes.objective >= math.log10(passes.sigma) + excitation.PENALTY
    assert "rate limit" in passes.passed


def test_a_design_improves_on_its_start_writes_the_scenario_and_predicts_what_it_wrote(paper_model, short,
                                                                                        tmp_path):
    """A short design (1 harmonic, 30 predicted runs): never worse than its start, the same with 1 and 2 worker
    processes, within every bound; the file written keeps the comments and the other keys, replaces the
    reference (recording the keys it replaced), loads, and its predicted run gives the design's criterion."""
    scenario = load_scenario(short)
    kwargs = dict(window=6.0, period=3.0, terms=1, evaluations=30, seed=1)
    one = excitation.design(paper_model, scenario, workers=1, **kwargs)
    two = excitation.design(paper_model, scenario, workers=2, **kwargs)
    assert one.result == two.result and np.array_equal(one.fourier_sin, two.fourier_sin)
    space = excitation._Space(paper_model, excitation.prior_scenario(scenario, paper_model, 6.0), 3.0, 1, 0.01)
    predicted = excitation.prior_scenario(scenario, paper_model, 6.0)
    start = excitation.evaluate(paper_model, excitation._with(predicted, *space.coefficients(space.start()), 3.0),
                                0.01)
    assert one.result.objective <= start.objective and one.result.excess == 0.0
    assert one.fourier_sin.shape == (6, 1) and one.evaluations >= 30

    out = tmp_path / "excited.toml"
    excitation.write_design(short, out, one)
    text = out.read_text()
    assert "# a short design case on the paper's arm" in text and "the sensors the Cramer-Rao bound" in text
    assert "replaced amplitude = 0.4" in text and text.count("excitation by `spacecl excite`") == 2
    written = load_scenario(out)
    assert written.controller.amplitude == (0.0,) and written.controller.period == 3.0
    assert written.seed == 3 and written.controller.prioritization == "qp"
    np.testing.assert_allclose(np.array(written.controller.fourier_sin), one.fourier_sin, rtol=1e-5)
    ref = joint_reference(paper_model, written)
    assert np.all(series_extent(ref.fourier_sin, ref.fourier_cos, 3.0)[1] <= paper_model.limits.rate)
    again = excitation.evaluate(paper_model, excitation.prior_scenario(written, paper_model, 6.0), 0.01)
    assert again.sigma == pytest.approx(one.result.sigma, rel=1e-3)

    excitation.write_design(out, out, one)     # a rewrite replaces the design and its comment, keeps the record
    rewritten = out.read_text()
    assert rewritten.count("excitation by `spacecl excite`: predicted") == 1 and "replaced amplitude = 0.4" in rewritten
    assert load_scenario(out) == written


def test_a_design_that_does_not_load_leaves_the_target_alone(paper_model, short, tmp_path):
    """The file is written aside and read back before it replaces the target: coefficients for another number of
    joints, or more harmonics than FOURIER_TERMS, are refused naming the key, and the target keeps its text."""
    target = tmp_path / "target.toml"
    target.write_text("# mine\n" + SHORT)
    for rows, columns, message in ((5, 1, "controller.fourier_sin: one list per joint of the model \\(6\\), got 5"),
                                   (6, 9, "controller.fourier_sin: joint 1 has 9 coefficients, at most "
                                          "FOURIER_TERMS = 5")):
        design = excitation.Design(np.zeros((rows, columns)), np.zeros((rows, columns)), 3.0, 6.0,
                                   excitation.Evaluation(0.1, 0.0), excitation.Evaluation(0.2, 0.0), 1,
                                   excitation.Evaluation(0.1, 0.0))
        with pytest.raises(ScenarioError, match=message):
            excitation.write_design(short, target, design)
        assert target.read_text() == "# mine\n" + SHORT and not list(tmp_path.glob("*.partial.toml"))


@pytest.mark.parametrize("arguments, message", [
    (["--out", "x.txt"], "a scenario file (.toml)"),
    (["--out", "missing/x.toml"], "is not a folder this user can write to"),
    (["--window", "-1"], "--window and --period must be positive and finite"),
    (["--window", "nan"], "--window and --period must be positive and finite"),
    (["--period", "inf"], "--window and --period must be positive and finite"),
    (["--attitude-bound", "nan"], "--attitude-bound must be positive"),
    (["--terms", "6"], "--terms must be 1..5"),
    (["--spread", "0.5"], "--spread must be 1..10"),
    (["--evaluations", "0"], "--evaluations and --jobs must be at least 1")])
def test_the_command_line_refuses_bad_options_before_the_design(short, tmp_path, capsys, monkeypatch, arguments,
                                                                message):
    """Each refused with exit 2 and a message naming the option, before any predicted run."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(excitation, "design", lambda *a, **k: pytest.fail("the design ran"))
    out = [] if "--out" in arguments else ["--out", "x.toml"]
    assert main(["excite", str(short), *out, *arguments]) == 2
    assert message in capsys.readouterr().err


def test_the_command_line(short, tmp_path, capsys):
    assert main(["excite", str(short), "--out", str(tmp_path / "x.toml"), "--window", "4", "--period", "2",
                 "--terms", "1", "--evaluations", "8", "--jobs", "1", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "the design: largest relative Cramer-Rao sigma" in out and "the scenario's reference" in out
    assert load_scenario(tmp_path / "x.toml").controller.fourier_sin is not None


def test_the_verification_runs_bracket_the_prior(paper_model, short):
    """verification_scenarios: the target at h0, h0 x spread and h0 / spread, the estimate starting at h0 in each;
    judge_whole runs each design's three and stops at the first design within every bound in all of them."""
    scenario = load_scenario(short)
    h0 = 0.8 * truth_parameters(scenario, paper_model.h_true)
    runs = excitation.verification_scenarios(scenario, paper_model, 1.5)
    assert [run.duration for run in runs] == [30.0] * 3
    for run, s in zip(runs, (1.0, 1.5, 1 / 1.5)):
        np.testing.assert_allclose(truth_parameters(run, paper_model.h_true), s * h0, rtol=1e-12)
        np.testing.assert_allclose(run.estimator.initial * truth_parameters(run, paper_model.h_true), h0, rtol=1e-12)
    assert len(excitation.verification_scenarios(scenario, paper_model, 1.0)) == 1
    space = excitation._Space(paper_model, scenario, 3.0, 1, 0.01)
    passes, fails = excitation.Evaluation(0.1, 0.0), excitation.Evaluation(0.1, 0.5, ("rate limit",))
    batches, seen = iter([[fails, passes, passes], [passes, passes, passes]]), []

    def judge_runs(batch):
        seen.append([np.round(run.estimator.initial, 6) for run in batch])
        return next(batches)
    designs = [space.coefficients(space.start())] * 3
    checks = excitation.judge_whole(paper_model, designs, runs, space, judge_runs)
    assert seen == [[1.0, 0.666667, 1.5]] * 2
    assert checks[1].excess == 0.0 and checks[2].passed == ("not run",) and checks[0].passed == ("rate limit",)
