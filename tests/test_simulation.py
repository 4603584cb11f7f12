"""Closed-loop runs, as short as they can be and still mean something; the 200 s runs live in
`spacecl reproduce` (docs/reproduce/report.md)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from spacecl.runtime import engine, run_summary, simulation
from spacecl.runtime.cli import main as cli
from spacecl.errors import SimulationDiverged, SimulationInterrupted
from conftest import PAPER, assert_same_run, interrupt_loop, interrupt_plant, with_limits
from spacecl.runtime.scenario import Scenario, load_scenario
from spacecl import paths
from spacecl.runtime.results import SimulationResult
from spacecl.runtime.simulation import simulate
from spacecl.runtime import run_start
from spacecl.runtime import loop_data, loop_library

TIMING_KEYS = {"wall_time_s", "controller_step_us_median", "controller_step_us_p99", "time_share"}
TIMING_SERIES = {"controller_us", "estimator_us", "plant_us"}


@pytest.fixture(scope="module")
def runs(paper_model):
    """The 50 s runs several tests read (about a second each): with the generated step's backward Euler the
    paper's run stays below 1 % from 44.9 s (37.7 s with the exact step of the numpy reference)."""
    base = PAPER.replace(duration=50.0)
    return {
        "paper": simulate(paper_model, base),
        "gradient": simulate(paper_model, base.replace(estimator={"law": "gradient"})),
        "no_feedback": simulate(paper_model, base.replace(controller={"joint_feedback": False})),
    }


def test_identification_model_holds_along_the_closed_loop(runs):
    s = runs["paper"].summary
    assert s["regressor_residual_max"] <= 1e-6          # Psi h* = z, relative, noise-free
    assert s["momentum_drift_max"] <= 1e-8              # from rest: P = L = 0 throughout (N s, N m s)


def test_concurrent_learning_converges_and_beats_the_gradient_law(runs):
    cl, grad = runs["paper"].summary, runs["gradient"].summary
    assert cl["t_converge"] is not None and cl["t_converge"] <= 50.0
    assert grad["t_converge"] is None or grad["t_converge"] >= 2 * cl["t_converge"]
    assert grad["param_error_final_max"] >= 10 * cl["param_error_final_max"]
    # the first sample alone: Thetabar of rank 6 in 10, singular to round-off (its computed lambda_min was exactly
    # 0.0 with the regressor by AD, 1.7e-17 with the closed form), then positive
    assert abs(cl["lambda_min_theta_min"]) <= 1e-12 and np.nanmin(runs["paper"].series["lambda_min"][100:-1]) > 0.0


def test_base_attitude_stays_still(runs):
    s = runs["paper"].summary
    assert s["base_attitude_median_deg"] <= 2e-4
    assert s["base_attitude_frac_below_2e-4deg"] >= 0.5
    assert s["base_attitude_max_after_10s_deg"] <= 0.05


def test_joint_feedback_prevents_drift(runs):
    assert max(runs["paper"].summary["joint_abs_max_rad"]) < 2.5
    assert max(runs["no_feedback"].summary["joint_abs_max_rad"]) > 5.0


@pytest.mark.parametrize("scenario", [PAPER.replace(duration=2.0), Scenario(duration=2.0)], ids=["paper", "default"])
def test_the_regressor_residual_is_that_of_each_steps_rows(paper_model, monkeypatch, scenario):
    """The channel, computed after the run from the logged rows, is ||A x* - b|| / ||b|| of the rows each step used
    (recorded as its commit made them), NaN where a step used none; x* the truth in the form's unknowns."""
    recorded, made = [], []
    make = run_start.make_estimator

    def recording(*args):
        estimator = make(*args)
        commit = estimator.commit

        def spy(dnu=None):
            step = commit(dnu)
            rows = estimator.rows_used
            recorded.append(None if rows is None else (rows.A.copy(), rows.b.copy()))
            return step

        estimator.commit = spy
        made.append(estimator)
        return estimator

    monkeypatch.setattr(run_start, "make_estimator", recording)
    result = simulate(paper_model, scenario, stepwise=True)     # the loop that calls the spy
    x_true = made[0].form.from_h(result.h_true)
    x_true[10:] = result.summary["L_true"][:len(x_true) - 10]
    expected = np.array([np.nan if rows is None else np.linalg.norm(rows[0] @ x_true - rows[1]) /
                         np.linalg.norm(rows[1]) for rows in recorded] + [np.nan])
    assert len(expected) == len(result.series["t"]) and np.isfinite(expected).sum() >= 0.9 * len(expected)
    np.testing.assert_allclose(result.series["regressor_residual"], expected, rtol=1e-9, atol=1e-13)   # round-off


def test_max_min_eig_stack_converges_within_20s(paper_model):
    s = simulate(paper_model, PAPER.replace(duration=20.0, estimator={"stack": "max_min_eig"})).summary
    assert s["t_converge"] is not None and s["t_converge"] <= 20.0


def test_other_target_is_identified(paper_model):
    scenario = PAPER.replace(duration=60.0, truth={"mass": 80.0, "com": (0.1, -0.2, 0.6),
                                                      "inertia": (40.0, 2.0, -1.5, 35.0, 0.8, 30.0)},
                             estimator={"initial": 0.5})
    result = simulate(paper_model, scenario)
    assert result.h_true[0] == 1 / 80.0
    assert result.summary["t_converge"] is not None
    assert result.summary["regressor_residual_max"] <= 1e-6


def test_torque_drive_runs_the_same_loop(paper_model):
    result = simulate(paper_model, PAPER.replace(duration=10.0, drive="torque"))
    s = result.summary
    assert np.isfinite(result.series["h"]).all() and s["momentum_drift_max"] <= 1e-8
    assert s["param_error_final_max"] < 0.05 and s["base_attitude_max_after_10s_deg"] is not None


def deterministic_part(result: SimulationResult):
    summary = {k: v for k, v in result.summary.items() if k not in TIMING_KEYS}
    series = {k: v for k, v in result.series.items() if k not in TIMING_SERIES}
    return summary, series


@pytest.mark.parametrize("preset", ["none", "nominal"])
def test_same_scenario_and_seed_give_identical_results(paper_model, preset):
    scenario = Scenario(duration=3.0).replace(sensors={"preset": preset})
    noise = preset != "none"
    (s1, x1), (s2, x2) = (deterministic_part(simulate(paper_model, scenario)) for _ in range(2))
    assert json.dumps(s1, sort_keys=True) == json.dumps(s2, sort_keys=True)
    for name in x1:
        np.testing.assert_array_equal(x1[name], x2[name], err_msg=name)
    if noise:
        s3, _ = deterministic_part(simulate(paper_model, scenario.replace(seed=1)))
        assert s3["h_final"] != s1["h_final"]


_PLANT_STEP = simulation.Plant.step


def _diverging_plant(monkeypatch, after: int = 150) -> None:
    """The plant's velocities become NaN after `after` steps (what a diverging run looks like to the loop; a dt that
    makes the sampled loop unstable is refused before the run, runtime/preflight.py)."""
    step, calls = _PLANT_STEP, {"n": 0}

    def failing(self, u):
        dnu = step(self, u)
        calls["n"] += 1
        if calls["n"] > after:
            self.nu[0] = np.nan
        return dnu
    monkeypatch.setattr(simulation.Plant, "step", failing)


def _diverging_loop(monkeypatch, after: int = 150) -> None:
    """The in-process C loop's rows after step `after` with NaN velocities (what the plant's NaN gives them)."""
    rows, n = loop_library.LoopLibrary.rows, 6

    def failing(self, count, out, errors):
        written = rows(self, count, out, errors)
        late = np.flatnonzero(out[:written, 0] > after)
        out[late, 1 + 7 + n:1 + 13 + 2 * n] = np.nan      # the row's true nu (after its step index and qb, theta)
        return written
    monkeypatch.setattr(loop_library.LoopLibrary, "rows", failing)


@pytest.mark.parametrize("stepwise", [True, False], ids=["stepwise", "in-process C loop"])
def test_divergence_stops_with_a_clear_error_and_keeps_the_log(paper_model, tmp_path, capsys, monkeypatch, stepwise):
    """Both loops stop at the step whose update made the state non-finite, keep the rows before it, say when."""
    diverge = _diverging_plant if stepwise else _diverging_loop
    diverge(monkeypatch)
    scenario = PAPER.replace(duration=20.0)
    with pytest.raises(SimulationDiverged, match=r"paper6dof: the run diverged \(non-finite state or estimate at t = 1.51 s"
                       r"\); 151 rows kept") as err:
        simulate(paper_model, scenario, stepwise=stepwise)
    partial = err.value.result
    assert len(partial.series["t"]) == 151 and partial.summary["stopped"] == "diverged"
    assert partial.summary["loop"] == ("python" if stepwise else "c")
    assert np.isfinite(partial.series["theta"][:-1]).all() and np.isfinite(partial.series["dtheta"]).all()
    path = tmp_path / "diverging.toml"
    path.write_text("duration = 20.0\n")
    diverge(monkeypatch)
    assert cli(["simulate", str(path), "--out", str(tmp_path / "out"), "--quiet", *(["--stepwise"] * stepwise)]) == 1
    assert "the run diverged" in capsys.readouterr().err
    assert SimulationResult.load(tmp_path / "out").series["t"].size == 151


def _failing_commit(monkeypatch, step: int) -> None:
    """The stepwise estimator's update of step `step` fails (the commit after that step's plant step raises)."""
    from spacecl.runtime.generated_estimators import GeneratedConcurrent, GeneratedEstimator
    plant_steps = {"n": 0}

    def counted(self, u):
        plant_steps["n"] += 1
        return _PLANT_STEP(self, u)

    def failing(commit):
        def commit_or_fail(self, dnu=None):
            if plant_steps["n"] == step + 1:
                raise FloatingPointError(self.FAILURE)
            return commit(self, dnu)
        return commit_or_fail
    monkeypatch.setattr(simulation.Plant, "step", counted)
    for cls in (GeneratedConcurrent, GeneratedEstimator):
        monkeypatch.setattr(cls, "commit", failing(cls.commit))


def _failing_loop(monkeypatch, model, scenario, step: int) -> None:
    """The in-process C loop's row of step `step` says that its estimator update failed (and, as a failed update's
    row may, that it projected and raised an alarm: the stepwise loop counts neither)."""
    rows = loop_library.LoopLibrary.rows
    run = run_start.start_run(model, scenario, None, 1, True, rows=True)
    layout = loop_data.RowLayout(model, run, in_process=True)
    flags = [layout.blocks["est"].start + f["offset"] for f in layout.estimator_layout
             if f["name"] in ("failed", "projected", "alarm")]

    def failing(self, count, out, errors):
        written = rows(self, count, out, errors)
        out[np.flatnonzero(out[:written, 0] == step)[:, None], flags] = 1.0
        return written
    monkeypatch.setattr(loop_library.LoopLibrary, "rows", failing)


STOPPED_RUNS = {"concurrent": PAPER.replace(duration=3.0),
                "information, nominal sensors": Scenario().replace(duration=3.0)}


@pytest.mark.parametrize("stop", ["diverged", "interrupted", "failed update"])
@pytest.mark.parametrize("run", sorted(STOPPED_RUNS))
def test_both_loops_end_a_stopped_run_alike(paper_model, monkeypatch, run, stop):
    """A run stopped by a divergence (after step 150), Ctrl-C (before step 100's update) or a failed estimator
    update (step 42): the in-process C loop keeps the rows the stepwise loop keeps, logged alike (a failed step's
    row without its command, accelerations and diagnostics), and the same summary: the estimate the run ends with
    (L, P, the projections and alarms counted) that of the stepwise loop's estimator when it stopped."""
    scenario = STOPPED_RUNS[run]
    results = []
    for stepwise in (True, False):
        with monkeypatch.context() as patch:
            if stop == "diverged":
                (_diverging_plant if stepwise else _diverging_loop)(patch)
            elif stop == "interrupted":
                (interrupt_plant if stepwise else interrupt_loop)(patch, 100)
            elif stepwise:
                _failing_commit(patch, 42)
            else:
                _failing_loop(patch, paper_model, scenario, 42)
            with pytest.raises((SimulationDiverged, SimulationInterrupted)) as err:
                simulate(paper_model, scenario, stepwise=stepwise)
        results.append(err.value.result)
    theirs, ours = results
    assert ours.summary["loop"] == "c" and theirs.summary["loop"] == "python"
    assert len(ours.series["t"]) == {"diverged": 151, "interrupted": 100, "failed update": 43}[stop]
    assert_same_run(ours, theirs)


def test_a_signal_during_the_first_piece_keeps_that_piece(paper_model, monkeypatch):
    """A real SIGINT while the in-process loop computes its first rows waits for them: the run stops with them
    kept, not with nothing to show."""
    import os
    import signal
    rows = loop_library.LoopLibrary.rows

    def interrupted(self, count, out, errors):
        os.kill(os.getpid(), signal.SIGINT)
        return rows(self, count, out, errors)
    monkeypatch.setattr(engine, "PIECE_ROWS", 30)
    monkeypatch.setattr(loop_library.LoopLibrary, "rows", interrupted)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(SimulationInterrupted, match="30 rows kept") as err:
            simulate(paper_model, PAPER.replace(duration=2.0))
    finally:
        signal.signal(signal.SIGINT, previous)
    assert len(err.value.result.series["t"]) == 30 and err.value.result.summary["stopped"] == "interrupted"


def test_save_load_and_cli_outputs(paper_model, tmp_path):
    path = tmp_path / "short.toml"
    path.write_text("duration = 2.0\n")
    assert cli(["simulate", str(path), "--out", str(tmp_path / "run"), "--quiet", "--csv"]) == 0
    out = tmp_path / "run"
    for name in ("summary.json", "series/part-00000.parquet", "series.csv", "parameters.png", "parameter_errors.png",
                 "momentum.png", "screening.png", "base_attitude.png", "joints.png"):   # the default law's plots
        assert (out / name).is_file(), name
    header = (out / "series.csv").read_text().splitlines()[0].split(",")
    assert header[0] == "t [s]" and "h[inv_mass] [1/kg]" in header and "h[I_xy] [kg m^2]" in header
    assert "d[a_x] [m]" in header and "h_bar[a_x] [1]" in header
    assert json.loads((out / "summary.json").read_text())["parameter_units"]["a_x"] == "m"
    assert "attitude_deg [deg]" in header and "theta[5] [rad]" in header
    loaded = SimulationResult.load(out)
    rows = np.loadtxt(out / "series.csv", delimiter=",", skiprows=1)
    assert rows.shape == (201, len(header))
    np.testing.assert_allclose(rows[:, 0], loaded.series["t"])
    summary = json.loads((out / "summary.json").read_text())["summary"]
    for key in ("t_converge", "t_converge_5pct", "t_converge_01pct", "param_error_final", "base_attitude_max_deg",
                "base_attitude_max_after_10s_deg", "base_attitude_median_deg", "base_attitude_frac_below_2e-4deg",
                "joint_abs_max_rad", "joint_limit_violation_max_rad", "joint_rate_violation_max",
                "joint_accel_violation_max", "lambda_min_theta_min", "momentum_drift_max", "wall_time_s"):
        assert key in summary, key
    assert len(summary["param_error_final"]) == 10 and len(summary["joint_abs_max_rad"]) == 6


def test_reproduce_writes_the_report(tmp_path, capsys):
    """The whole `spacecl reproduce` pipeline on 3 s runs (the committed report uses 200 s)."""
    assert cli(["reproduce", "--out", str(tmp_path), "--duration", "3", "--no-series"]) == 0
    report = (tmp_path / "report.md").read_text()
    claims = json.loads((tmp_path / "claims.json").read_text())
    assert len(claims) == 12 and all(set(c) == {"source", "claim", "measured", "holds", "twin_measured",
                                                "twin_holds"} for c in claims)
    for name in ("paper_80pct", "paper_10pct", "paper_no_feedback", "paper_gradient", "paper_max_min_eig",
                 "other_target"):
        assert f"![parameter_errors]({name}/parameter_errors.png)" in report
        assert (tmp_path / name / "parameter_errors.png").is_file() and (tmp_path / name / "summary.json").is_file()
        assert not (tmp_path / name / "series.csv").exists()
    assert "3 s, the scenario files" in report and "holds" in capsys.readouterr().out
    assert "twin: 1 % at" in report and all(c["twin_measured"] for c in claims)


def test_a_verdict_that_its_twin_does_not_share_is_flagged():
    """runtime/reproduce.py: a claim judged otherwise on the twin run (initial estimate x (1 + 1e-12)) is reported
    as steered by round-off, with the twin's measurement; agreeing verdicts read as one."""
    from spacecl.runtime.reproduce import Claim, verdict
    assert verdict(Claim("s", "c", "m", True, "t", True)) == "yes"
    assert verdict(Claim("s", "c", "m", False, "t", False)) == "**no**"
    assert verdict(Claim("s", "c", "m", False, "t", True)) == "**no**; yes in the twin: steered by round-off"
    from spacecl.runtime.reproduce import _steered
    run = {"param_error_final_max": 1e-5, "t_converge": 44.9, "joint_abs_max_rad": [2.24]}
    assert _steered(run, dict(run, param_error_final_max=1.9e-5)) == ""
    assert "largest final error" in _steered(run, dict(run, param_error_final_max=2.1e-5))
    assert "1 % at 44.9 s against never" in _steered(run, dict(run, t_converge=None))
    assert "max |theta|" in _steered(run, dict(run, joint_abs_max_rad=[2.5]))


def test_noise_reaches_the_loop_but_not_the_momentum_monitor(paper_model):
    """The log and the summary describe the true plant; only the controller and estimator see the noise."""
    noisy = simulate(paper_model, PAPER.replace(duration=3.0, sensors={"preset": "high"}))
    clean = simulate(paper_model, PAPER.replace(duration=3.0))
    assert noisy.summary["momentum_drift_max"] <= 1e-8
    assert noisy.summary["h_final"] != clean.summary["h_final"]


def test_zero_com_truth_keeps_errors_finite(paper_model):
    result = simulate(paper_model, PAPER.replace(duration=2.0, truth={"com": (0.0, 0.0, 0.0)}))
    assert np.isfinite(result.series["param_error"]).all()


@pytest.mark.parametrize("stepwise", [True, False], ids=["stepwise", "in-process C loop"])
def test_an_interrupted_run_keeps_its_complete_steps(paper_model, tmp_path, capsys, monkeypatch, stepwise):
    """Ctrl-C in the loop (the stepwise loop's plant step, between two calls of the in-process C loop): the steps
    before it are kept, summary.stopped says so, the CLI saves them and exits 130."""
    calls = (interrupt_plant if stepwise else interrupt_loop)(monkeypatch, 100)
    with pytest.raises(SimulationInterrupted, match=r"interrupted at t = 1 s; 100 rows kept") as err:
        simulate(paper_model, PAPER.replace(duration=20.0), stepwise=stepwise)
    result = err.value.result
    assert len(result.series["t"]) == 100 and result.summary["stopped"] == "interrupted"
    assert np.isfinite(result.series["ddtheta_cmd"]).all()      # every kept step complete
    path = tmp_path / "s.toml"
    path.write_text("duration = 20.0\n")
    calls["n"] = 0
    assert cli(["simulate", str(path), "--out", str(tmp_path / "out"), "--quiet", "--no-plots",
                *(["--stepwise"] * stepwise)]) == 130
    assert "interrupted at t = 1 s" in capsys.readouterr().err
    loaded = SimulationResult.load(tmp_path / "out")
    assert loaded.summary["stopped"] == "interrupted" and len(loaded.series["t"]) == 100


@pytest.mark.parametrize("stepwise, duration", [(True, 2000.0), (False, 20000.0)],
                         ids=["stepwise", "in-process C loop"])
def test_sigterm_stops_a_run_and_leaves_a_readable_result(tmp_path, stepwise, duration):
    """A real SIGTERM to `spacecl simulate` in its loop (3 s after it made its --out folder, just before the model
    loads; the stepwise 2000 s run takes ~15 s here, the in-process 20000 s one ~40 s): exit 130, the folder loads."""
    import signal
    import subprocess
    import sys
    import time
    path = tmp_path / "long.toml"
    path.write_text(f"duration = {duration}\n[sensors]\npreset = \"none\"\n")
    out = tmp_path / "out"
    process = subprocess.Popen([sys.executable, "-m", "spacecl.runtime.cli", "simulate", str(path), "--out", str(out),
                                "--no-plots", *(["--stepwise"] * stepwise)], stderr=subprocess.PIPE, text=True)
    while not out.is_dir() and process.poll() is None:
        time.sleep(0.05)
    time.sleep(3.0)
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=120)
    assert process.returncode == 130, err
    loaded = SimulationResult.load(out)
    assert loaded.summary["stopped"] == "interrupted" and 1 < len(loaded.series["t"]) < duration / 0.01 + 1
    assert loaded.summary["loop"] == ("python" if stepwise else "c")


def test_no_progress_redraws_when_stderr_is_not_a_terminal(paper_model, capsys):
    simulate(paper_model, PAPER.replace(duration=2.0), progress=True)
    assert capsys.readouterr().err == ""


TRUE_EXCESS = 1e-6     # rad, rad/s: the true joints keep the QP's limits under nominal sensors (issue thresholds)
QP_RUNS = {"paper": PAPER.replace(sensors={"preset": "nominal"}, controller={"prioritization": "qp"}),
           "tumbling": load_scenario(paths.SCENARIOS_DIR / "tumbling_capture.toml").replace(
               controller={"prioritization": "qp"})}


@pytest.mark.parametrize("run", sorted(QP_RUNS))
def test_the_qp_holds_the_true_joints_not_only_the_measured_ones(paper_model, run):
    """Its bounds lie bound_margin_sigma sensor sigmas inside the limits: under nominal sensors the true joints
    keep them over the whole run (200 s). Without the margin (0 sigma) the measured joints are held and the true
    ones pass by about 4 sigma of the encoders; the summary gives the true and the measured excess apart."""
    scenario = QP_RUNS[run]
    s = simulate(paper_model, scenario).summary
    assert s["joint_limit_violation_max_rad"] <= TRUE_EXCESS and s["joint_rate_violation_max"] <= TRUE_EXCESS
    assert s["joint_time_outside_position_s"] == 0.0 and s["joint_time_outside_rate_s"] == 0.0
    bare = simulate(paper_model, scenario.replace(controller={"bound_margin_sigma": 0.0})).summary
    assert bare["joint_limit_violation_max_rad"] > 30 * TRUE_EXCESS     # measured: 1.1e-4 and 1.3e-4 rad
    assert bare["joint_limit_violation_measured_max_rad"] > bare["joint_limit_violation_max_rad"] / 2
    assert s["limit_tolerance"] == run_summary.LIMIT_TOL    # no sensor allowance


def test_the_qp_margins_follow_the_sensors(paper_model):
    """position_margin = k (sigma_theta + dt sigma_dtheta), rate_margin = k sigma_dtheta; sqrt(2) sigma_theta / dt
    for differenced encoders; none noise-free (the paper's runs unchanged)."""
    from spacecl.runtime.controller import bound_margins
    nominal = Scenario()
    s = nominal.sensors
    position, rate = bound_margins(paper_model, nominal.controller, s, nominal.dt)
    k, st, sr = nominal.controller.bound_margin_sigma, s.sigma("encoder"), s.sigma("joint_rate")
    np.testing.assert_allclose(position, k * (st + nominal.dt * sr), rtol=1e-15)
    np.testing.assert_allclose(rate, k * sr, rtol=1e-15)
    encoders = nominal.replace(sensors={"joint_rate_source": "encoders"})
    _, rate = bound_margins(paper_model, encoders.controller, encoders.sensors, encoders.dt)
    np.testing.assert_allclose(rate, k * np.sqrt(2) * st / nominal.dt, rtol=1e-15)
    quiet = PAPER.sensors
    assert not np.any(bound_margins(paper_model, nominal.controller, quiet, 0.01)[0])


# ranges of the paper's widths (2.1 rad), two of them without 0 inside; a capture pose bent near the limits
ASYMMETRIC = ([-0.5, 0.1, -1.8, -2.3, -0.2, -1.2], [1.6, 2.2, 0.3, -0.2, 1.9, 0.9])
BENT = [1.4, 0.3, -1.5, -0.5, 1.7, 0.6]


@pytest.mark.parametrize("seed", [0, 3])
def test_asymmetric_limits_captured_bent_the_qp_keeps_the_true_joints_inside(paper_model, seed):
    """Limits as the arm has them ([lower, upper]), the capture pose inside them: the reference starts there and
    moves about the middle of each range; under nominal sensors the QP keeps every true joint in [lower, upper]
    and the rates within theirs for 200 s, and the target is identified."""
    model = with_limits(paper_model, *ASYMMETRIC)
    scenario = Scenario().replace(seed=seed, capture={"theta": BENT}, controller={"prioritization": "qp"})
    r = simulate(model, scenario)
    s = r.summary
    np.testing.assert_array_equal(r.series["theta"][0], BENT)
    assert s["joint_limit_violation_max_rad"] <= TRUE_EXCESS and s["joint_rate_violation_max"] <= TRUE_EXCESS
    assert np.all(np.array(s["joint_min_rad"]) >= np.array(ASYMMETRIC[0]) - TRUE_EXCESS)
    assert np.all(np.array(s["joint_max_rad"]) <= np.array(ASYMMETRIC[1]) + TRUE_EXCESS)
    assert s["identified"] and s["t_converge"] is not None and max(s["param_error_final"]) < 2e-3


@pytest.mark.xfail(strict=True, reason="the QP rides the limits of these ranges with the paper's reference: over "
                   "seeds 0-9, 1 % from 11-29 s (4 after 20 s), 3.0e-4 .. 1.1e-3 at 200 s; seed 3 misses both. "
                   "runtime/excitation.design finds no excitation for this arm whose verification runs (h0 x "
                   "1.5^+-1) keep the 0.01 deg attitude bound (least excess 9.0); at 0.1 deg the one it finds does "
                   "worse (seeds 0-9: 1 % from 15.5-29.9 s, 4.9e-4 .. 2.9e-3 at 200 s)")
def test_asymmetric_limits_captured_bent_meet_the_identification_thresholds(paper_model):
    model = with_limits(paper_model, *ASYMMETRIC)
    s = simulate(model, Scenario().replace(seed=3, capture={"theta": BENT},
                                           controller={"prioritization": "qp"})).summary
    assert s["t_converge"] <= 20.0 and max(s["param_error_final"]) < 1e-3


def test_the_paper_limits_seen_as_a_range_give_the_paper_run(paper_model):
    """[-p, p] written as a range is the symmetric limit: the same run to the bit."""
    lim = paper_model.limits
    ours = simulate(with_limits(paper_model, lim.lower.copy(), lim.upper.copy()), PAPER.replace(duration=20.0))
    theirs = simulate(paper_model, PAPER.replace(duration=20.0))
    np.testing.assert_array_equal(ours.series["h"], theirs.series["h"])


def test_an_unbounded_joint_runs_under_the_qp(paper_model):
    """A continuous joint (-inf, inf): its bounds are the rate and acceleration limits alone (no conflict, no
    excess); a capture angle beyond a turn is taken, and its home is 0: the joint task (secondary to the
    attitude) takes it from 9 rad to about 4.4 rad in 100 s."""
    lower, upper = paper_model.limits.lower.copy(), paper_model.limits.upper.copy()
    lower[3], upper[3] = -np.inf, np.inf
    r = simulate(with_limits(paper_model, lower, upper),
                 Scenario().replace(duration=100.0, capture={"theta": [0, 0, 0, 9.0, 0, 0]},
                                    controller={"prioritization": "qp"}))
    s = r.summary
    assert s["stopped"] is None and s["qp_bound_conflict_steps"] == 0
    assert s["joint_limit_violation_max_rad"] <= TRUE_EXCESS and s["joint_rate_violation_max"] <= TRUE_EXCESS
    assert r.series["theta"][0, 3] == 9.0 and abs(r.series["theta"][-1, 3]) < 6.0
