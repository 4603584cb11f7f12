"""The C loop (runtime/engine.py, embedded/loop.c): the closed loop in C alone gives what the stepwise loop of
runtime/simulation.py gives, in this process (the default engine's loop where it covers the scenario), as an
executable on the host and under QEMU, noise-free and with sensor noise (every loop consumes the same noise
sequence); what it does not cover the C engines refuse by name and the default engine steps in Python."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from spacecl.runtime.cli import main as cli
from spacecl.runtime import engine
from spacecl.runtime.engine import simulate_engine
from spacecl.runtime.scenario import Scenario, load_scenario
from spacecl.runtime import recording, simulation
from spacecl.runtime.simulation import simulate
from spacecl.errors import LibraryError, ScenarioError
from spacecl.runtime.run_start import start_run
from spacecl.runtime import loop_data, loop_library
from conftest import CLOCKS, PAPER, assert_same_run
from test_embedded import require_cross_tools

NOISE_FREE = Scenario().replace(duration=3.0, sensors={"preset": "none"})
# the generated QP, its bounds active from the first step (the joints start near their rate limit)
QP = NOISE_FREE.replace(capture={"joint_rates": [0.45, -0.45, 0.4, -0.4, 0.45, 0.3]},
                        controller={"prioritization": "qp"})
AGREE = 1e-9        # relative, host C loop against the stepwise loop (the bound; they share every step)
C_LOOPS = ["in-process", "c"]     # the default engine's C loop, --engine c


def _c_loop(model, scenario, how: str):
    """The run by the C loop: in this process (the default engine) or as the host executable (--engine c)."""
    result = simulate(model, scenario) if how == "in-process" else simulate_engine(model, scenario, "c")
    assert result.summary["loop"] == "c" and result.summary["engine"] == ("python" if how == "in-process" else "c")
    return result
ATTITUDE = ("base_attitude_max_deg", "base_attitude_median_deg", "base_attitude_frac_below_2e-4deg",
            "base_attitude_max_after_10s_deg")


NOT_LOGGED = {"in-process": CLOCKS, "c": ("regressor_residual", *CLOCKS)}     # the executable keeps no rows, no clock
NOT_SUMMARIZED = {"in-process": (), "c": ("regressor_residual_max",)}


def _close(a, b, tol):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return np.all(np.abs(a - b) <= tol * np.maximum(np.abs(b), 1e-300)) or np.array_equal(a, b)


@pytest.mark.parametrize("how", C_LOOPS)
def test_the_c_loop_gives_what_the_stepwise_loop_gives(paper_model, how):
    ours, theirs = _c_loop(paper_model, NOISE_FREE, how), simulate(paper_model, NOISE_FREE, stepwise=True)
    assert _close(ours.series["h"][-1], theirs.series["h"][-1], AGREE)
    for key in ATTITUDE:
        if theirs.summary[key] is not None:
            assert _close(ours.summary[key], theirs.summary[key], AGREE), key
    assert ours.summary["t_converge"] == theirs.summary["t_converge"]
    np.testing.assert_allclose(ours.series["qb"], theirs.series["qb"], rtol=0, atol=1e-12)
    assert_same_run(ours, theirs, NOT_LOGGED[how], NOT_SUMMARIZED[how])      # the 1e-9, and in fact the bits


PAPER_RUNS = {"fifo": PAPER.replace(duration=3.0),
              "max_min_eig": PAPER.replace(duration=3.0, estimator={"stack": "max_min_eig"}),
              "gradient": PAPER.replace(duration=2.0, estimator={"law": "gradient"}),
              "differenced": PAPER.replace(duration=2.0, estimator={"accelerations": "differenced"})}


@pytest.mark.parametrize("how", C_LOOPS)
@pytest.mark.parametrize("run", sorted(PAPER_RUNS))
def test_the_c_loop_runs_the_concurrent_step_as_the_stepwise_loop_does(paper_model, run, how):
    """The paper's laws on the derivative form (the concurrent step after the plant step, with its accelerations):
    every logged channel of the two loops equal to the last bit."""
    scenario = PAPER_RUNS[run]
    ours, theirs = _c_loop(paper_model, scenario, how), simulate(paper_model, scenario, stepwise=True)
    assert_same_run(ours, theirs, NOT_LOGGED[how], NOT_SUMMARIZED[how])


NOISY_RUNS = {"nominal": Scenario().replace(duration=3.0),
              "high, differenced encoders": Scenario().replace(duration=3.0, sensors={
                  "preset": "high", "joint_rate_source": "encoders"}),
              # the encoder window's rows are exact to round-off here: an outlier test at 1e-4 sigma rejects them
              # in bursts, and the longer runs are alarms
              "noise-free, differenced encoders": NOISE_FREE.replace(sensors={"joint_rate_source": "encoders"},
                                                                     estimator={"outlier_sigma": 1e-4}),
              "concurrent, nominal": PAPER.replace(duration=2.0, sensors={"preset": "nominal"},
                                                   estimator={"accelerations": "differenced"}),
              "qp, low": QP.replace(sensors={"preset": "low"})}


@pytest.mark.parametrize("how", C_LOOPS)
@pytest.mark.parametrize("run", sorted(NOISY_RUNS))
def test_with_sensor_noise_the_c_loop_gives_what_the_stepwise_loop_gives(paper_model, run, how):
    """The same errors (drawn once, from the scenario's seed), the same generated sensor_sample: every logged
    channel equal to the last bit, the measured samples, outlier verdicts and alarms included (and, in process,
    the regressor residual of the rows each step used)."""
    scenario = NOISY_RUNS[run]
    ours, theirs = _c_loop(paper_model, scenario, how), simulate(paper_model, scenario, stepwise=True)
    assert np.abs(theirs.series["measured_theta"] - theirs.series["theta"]).max() > 0 or run.startswith("noise-free")
    assert_same_run(ours, theirs, NOT_LOGGED[how], NOT_SUMMARIZED[how])


@pytest.mark.parametrize("how", C_LOOPS)
@pytest.mark.parametrize("run, chunk", [("noise-free, differenced encoders", 77), ("concurrent, nominal", 77),
                                        ("concurrent, nominal", 67)])
def test_a_c_run_streamed_to_its_folder_equals_the_c_run_in_memory(paper_model, tmp_path, monkeypatch, run, how,
                                                                   chunk):
    """With --out: the loop's rows read back and streamed `chunk` at a time (in process, from calls of 33 rows; 67
    divides the run's 201 rows), every 7th kept (its estimator's counts summed over the chunks: the noise-free
    differenced run, with its outlier test at 1e-4 sigma, has outliers and alarms) give the in-memory run's result."""
    scenario = NOISY_RUNS[run]
    whole = _c_loop(paper_model, scenario, how)
    monkeypatch.setattr(recording, "CHUNK_ROWS", chunk)
    monkeypatch.setattr(engine, "PIECE_ROWS", 33)
    streamed = (simulate(paper_model, scenario, out=tmp_path, every=7) if how == "in-process"
                else simulate_engine(paper_model, scenario, "c", out=tmp_path, every=7))
    assert len(list((tmp_path / "series").glob("part-*.parquet"))) == -(-(scenario.steps + 1) // chunk)
    kept = np.r_[np.arange(0, scenario.steps + 1, 7), scenario.steps][:-1 if scenario.steps % 7 == 0 else None]
    # the linear-momentum test averages the kept rows, chunk by chunk; every other entry counts every step
    momentum_test = ("wall_time_s", "time_share", "P_estimate", "P_estimate_sigma", "linear_momentum_detected",
                     "controller_step_us_median", "controller_step_us_p99")     # and the clocks
    assert {k: v for k, v in streamed.summary.items() if k not in momentum_test} == \
        {k: v for k, v in whole.summary.items() if k not in momentum_test}
    assert run.startswith("concurrent") or whole.summary["residual_alarms"] > 0
    for name in whole.series:
        if name not in CLOCKS:
            assert np.array_equal(streamed.series[name], whole.series[name][kept], equal_nan=True), name


@pytest.mark.parametrize("how", C_LOOPS)
def test_the_c_loop_runs_the_generated_qp_as_the_stepwise_loop_does(paper_model, how):
    """prioritization = "qp": the loop calls controller_qp_step, as the stepwise loop does (qp_solver "generated")."""
    ours, theirs = _c_loop(paper_model, QP, how), simulate(paper_model, QP, stepwise=True)
    pinv = simulate(paper_model, QP.replace(controller={"prioritization": "pinv"}), stepwise=True)
    assert np.abs(theirs.series["ddtheta_cmd"][:-1] - pinv.series["ddtheta_cmd"][:-1]).max() > 0.1   # bounds acted
    assert_same_run(ours, theirs, NOT_LOGGED[how], NOT_SUMMARIZED[how])


SENSOR_FAULTS = {"nan_at": [0.5], "stale": [[0.8, 1.2]], "dropout": [[1.5, 1.9]], "outlier_at": [2.2, 2.5]}
FAULT_RUNS = {"sensor faults, nominal": Scenario().replace(duration=3.0, faults=SENSOR_FAULTS),
              # stale before any sample (the first one is NaN, then repeated), a saturated actuator, a locked joint
              "faults at the start, noise-free": NOISE_FREE.replace(duration=2.0, faults={
                  "nan_at": [0.0], "stale": [[0.0, 0.05], [1.0, 1.3]], "accel_limit": 0.05, "joint_lock": [2, 0.5]}),
              "actuator faults alone": Scenario().replace(duration=2.0, faults={"accel_limit": 0.05,
                                                                              "joint_lock": [2, 1.0]}),
              "joint lock alone": Scenario().replace(duration=1.5, faults={"joint_lock": [2, 1.0]}),
              "accel_limit alone": Scenario().replace(duration=1.5, faults={"accel_limit": 0.05}),
              # two different rejected samples in a row: the stale ones repeat the NaN one, never accepted
              "torque drive, NaN then stale": Scenario().replace(duration=1.2, drive="torque", faults={
                  "nan_at": [1.0], "stale": [[1.01, 1.05]]}),
              # a stale sample repeats one newer than the last accepted: an outlier, then a dropout between
              "outlier, dropout, stale": Scenario().replace(duration=2.4, faults={
                  "outlier_at": [2.2], "dropout": [[2.21, 2.23]], "stale": [[2.23, 2.26]]}),
              "concurrent, nominal, faults": PAPER.replace(duration=3.0, sensors={"preset": "nominal"},
                                                           estimator={"accelerations": "differenced"},
                                                           faults=SENSOR_FAULTS),
              "qp, differenced encoders, faults": QP.replace(duration=3.0, sensors={
                  "preset": "nominal", "joint_rate_source": "encoders"}, faults=SENSOR_FAULTS),
              "torque drive, faults": Scenario().replace(duration=2.0, drive="torque", faults={
                  "dropout": [[0.5, 0.7]], "stale": [[1.0, 1.1]], "nan_at": [1.5]})}


@pytest.mark.parametrize("how", C_LOOPS)
@pytest.mark.parametrize("run", sorted(FAULT_RUNS))
def test_with_faults_the_c_loop_gives_what_the_stepwise_loop_gives(paper_model, run, how):
    """The C loop injects the faults (generated sensor_fault, actuator_faults) and screens every sample (generated
    sample_screen) as the stepwise loop does: every logged channel equal to the last bit, the rejections by reason
    included; each run rejects samples."""
    scenario = FAULT_RUNS[run]
    ours, theirs = _c_loop(paper_model, scenario, how), simulate(paper_model, scenario, stepwise=True)
    rejected = theirs.summary["samples_rejected_by_reason"]
    assert sum(rejected.values()) > 0 or "alone" in run
    assert ours.summary["samples_rejected_by_reason"] == rejected
    actuators = scenario.faults.accel_limit is not None or scenario.faults.joint_lock is not None
    changed = (ours.series["ddtheta_applied"][:-1] != ours.series["ddtheta_cmd"][:-1]).any()
    assert changed == actuators              # the actuator faults acted, and only where there are some
    assert_same_run(ours, theirs, NOT_LOGGED[how], NOT_SUMMARIZED[how])


def test_with_faults_the_m7_board_computes_what_the_host_computes(paper_model):
    """Every fault in the first 0.3 s, nominal sensors: the board's loop is the host's to the last bit."""
    require_cross_tools()
    short = Scenario().replace(duration=0.3, faults={"nan_at": [0.05], "stale": [[0.08, 0.12]],
                                                     "dropout": [[0.15, 0.2]], "outlier_at": [0.25],
                                                     "joint_lock": [3, 0.1]})
    host = simulate_engine(paper_model, short, "c")
    board = simulate_engine(paper_model, short, "qemu-m7")
    assert sum(host.summary["samples_rejected_by_reason"].values()) >= 10
    assert board.summary["samples_rejected_by_reason"] == host.summary["samples_rejected_by_reason"]
    for name in ("qb", "theta", "dtheta", "measured_qb", "measured_nu", "h", "ddtheta_cmd", "ddtheta_applied"):
        assert np.array_equal(board.series[name], host.series[name], equal_nan=True), name


def test_the_m7_board_in_double_computes_what_the_host_computes(paper_model, tmp_path, monkeypatch):
    """The board's loop is the host's to the last bit, with sensor noise (the errors read from the host's file by
    semihosting): the generated double C uses its own sin and cos (codegen/portable_trig.c) instead of newlib's and
    glibc's, which differ by an ulp on some arguments (an ulp that the information law's first samples, condition
    numbers up to 1e8, amplified to 1e-3 in h). The board's run streamed to a folder in 7-row chunks (as
    `spacecl simulate --engine qemu-m7 --out` streams it in 5000-row ones)."""
    require_cross_tools()
    short = NOISY_RUNS["high, differenced encoders"].replace(duration=0.3)
    host = simulate_engine(paper_model, short, "c")
    monkeypatch.setattr(recording, "CHUNK_ROWS", 7)
    board = simulate_engine(paper_model, short, "qemu-m7", out=tmp_path)
    for name in ("qb", "theta", "dtheta", "measured_qb", "measured_nu", "h", "L_estimate", "ddtheta_cmd", "dw_b",
                 "sigma_min"):
        assert np.array_equal(board.series[name], host.series[name], equal_nan=True), name


@pytest.mark.parametrize("preset", ["none", "nominal"])
def test_the_m4f_board_in_float_stays_finite_and_bounded(paper_model, preset):
    """Single precision: the estimator's normal equations lose their digits (docs/embedded.md; with noise its
    estimate leaves the float range of a sane command within 0.1 s); the loop must still run, finite, the
    controller holding where its command is not finite, the base near its attitude."""
    require_cross_tools()
    result = simulate_engine(paper_model, NOISE_FREE.replace(duration=0.3, sensors={"preset": preset}), "qemu-m4f")
    for name in ("h", "qb", "theta", "dtheta"):
        assert np.isfinite(result.series[name]).all(), name
    assert result.summary["base_attitude_max_deg"] < 1.0


@pytest.mark.parametrize("change, key", [
    ({"estimator": {"form": "momentum"}}, "estimator"), ({"controller": {"prioritization": "qp", "qp_solver": "clarabel"}}, "qp_solver"),
])
def test_what_the_loop_does_not_cover_is_refused_by_name(paper_model, change, key):
    with pytest.raises(ScenarioError, match=key):
        simulate_engine(paper_model, NOISE_FREE.replace(**change), "c")


def test_simulate_cli_takes_the_engine(tmp_path, paper_model):
    scenario = tmp_path / "s.toml"
    scenario.write_text('duration = 0.5\n[sensors]\npreset = "none"\n')
    assert cli(["simulate", str(scenario), "--out", str(tmp_path / "out"), "--engine", "c", "--no-plots"]) == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())["summary"]
    assert summary["engine"] == "c" and summary["h_final"]


@pytest.mark.parametrize("change, key", [
    ({"estimator": {"form": "momentum"}}, "estimator"), ({"controller": {"prioritization": "qp", "qp_solver": "clarabel"}}, "qp_solver"),
])
def test_what_the_c_loop_does_not_cover_the_default_engine_steps_in_python(paper_model, change, key):
    scenario = NOISE_FREE.replace(duration=0.2, **change)
    assert key in engine.not_covered(scenario)
    assert simulate(paper_model, scenario).summary["loop"] == "python"


def test_the_in_process_loop_times_each_part_of_each_step(paper_model):
    """The library's rows carry each step's controller, estimator and plant seconds: positive on every step's row,
    NaN on the final one; the summary's step count and controller quantiles are the stepwise loop's kind."""
    result = simulate(paper_model, PAPER.replace(duration=1.0))
    for name in CLOCKS:
        values = result.series[name]
        assert (values[:-1] > 0).all() and (values[:-1] < 1e5).all() and np.isnan(values[-1]), name
    # the concurrent step executes ~3x the controller step's instructions (callgrind, benchmarks/bench_loop.py)
    assert np.median(result.series["estimator_us"][:-1]) > np.median(result.series["controller_us"][:-1])
    s = result.summary
    assert s["steps"] == 100 and s["controller_step_us_median"] > 0
    assert s["time_share"]["estimator"]["total_s"] > 0


def test_runs_in_threads_take_turns_at_the_in_process_loop(paper_model):
    """The library's state is static: runs in two threads (the same variant) wait for each other, each its own."""
    import threading
    scenarios = [NOISY_RUNS["nominal"].replace(duration=1.0, seed=seed) for seed in (1, 2)]
    alone = [simulate(paper_model, s).series["h"] for s in scenarios]
    together = [None, None]

    def run(i):
        together[i] = simulate(paper_model, scenarios[i]).series["h"]
    threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    for ours, theirs in zip(together, alone):
        assert np.array_equal(ours, theirs)
    assert not np.array_equal(alone[0], alone[1])


def test_the_in_process_loop_is_built_once_clean_and_kept(paper_model):
    """Built into the model's cache folder with the strict warnings and none of them (its log: the command alone),
    loaded again from there; another variant (the QP step) is another library."""
    run = start_run(paper_model, PAPER, None, 1, True, rows=True)
    loop = loop_library.LoopLibrary.load(paper_model, loop_data.loop_header(paper_model, run))
    path = Path(loop.lib._name)
    assert path.parent == paper_model.library.parent and path.is_file()
    command, warnings = path.with_suffix(".log").read_text().split("\n", 1)
    assert "-Wall" in command and "-pedantic" in command and warnings == ""
    again = loop_library.LoopLibrary.load(paper_model, loop_data.loop_header(paper_model, run))
    assert again is loop
    qp = start_run(paper_model, PAPER.replace(controller={"prioritization": "qp"}), None, 1, True, rows=True)
    other = loop_library.LoopLibrary.load(paper_model, loop_data.loop_header(paper_model, qp))
    assert Path(other.lib._name) != path
    files = dict(paper_model.manifest["files"], **{"paper6dof.h": "0" * 64})      # a regenerated model, same path
    regenerated = dataclasses.replace(paper_model, manifest=dict(paper_model.manifest, files=files))
    built = loop_library.LoopLibrary.load(regenerated, loop_data.loop_header(regenerated, run))
    assert Path(built.lib._name) not in (path, Path(other.lib._name))


def test_stepwise_is_an_option_of_the_default_engine_only(tmp_path, paper_model, capsys):
    scenario = tmp_path / "s.toml"
    scenario.write_text('duration = 0.5\n[sensors]\npreset = "none"\n')
    assert cli(["simulate", str(scenario), "--out", str(tmp_path / "out"), "--engine", "c", "--stepwise"]) == 1
    assert "--stepwise" in capsys.readouterr().err
    assert cli(["simulate", str(scenario), "--out", str(tmp_path / "out"), "--stepwise", "--no-plots"]) == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())["summary"]
    assert summary["engine"] == "python" and summary["loop"] == "python"


def test_a_loop_call_beyond_the_run_is_an_error_not_a_silent_stop(paper_model):
    """The library's loop state is its last run's: rows asked of a run that has ended (another run's state, had the
    lock failed) are refused, not returned as zero rows that the reader would wait on."""
    scenario = PAPER.replace(duration=0.05)
    simulate(paper_model, scenario)
    run = start_run(paper_model, scenario, None, 1, True, rows=True)
    loop = loop_library.LoopLibrary.load(paper_model, loop_data.loop_header(paper_model, run))
    with pytest.raises(LibraryError, match="wrote 0 rows where the run has 1 more"):
        loop.rows(1, np.empty((1, loop.row)), None)


@pytest.mark.parametrize("stepwise", [True, False], ids=["stepwise", "in-process"])
def test_the_progress_bar_ends_at_the_runs_steps(paper_model, monkeypatch, stepwise):
    """Both loops advance the bar by steps, pieces of 37 rows or 100 steps, to the run's steps and no further."""
    import io
    from tqdm import tqdm
    bars = []

    def bar(steps, enabled):
        bars.append(tqdm(total=steps, file=io.StringIO(), disable=False))
        return bars[-1]
    monkeypatch.setattr(engine, "progress_bar", bar)
    monkeypatch.setattr(simulation, "progress_bar", bar)
    monkeypatch.setattr(engine, "PIECE_ROWS", 37)
    simulate(paper_model, PAPER.replace(duration=2.5), progress=True, stepwise=stepwise)
    assert [b.n for b in bars] == [250]


def test_the_sensor_faults_scenario_runs_in_the_c_loop(paper_model):
    """scenarios/sensor_faults.toml (its NaN sample at 50 s, 10 s stale, a 10 s dropout, outliers at 100 and 120 s)
    runs by the C loop, every logged channel and summary entry equal to the stepwise loop's."""
    scenario = load_scenario(Path(__file__).resolve().parents[1] / "scenarios" / "sensor_faults.toml")
    scenario = scenario.replace(duration=125.0)
    ours, theirs = simulate(paper_model, scenario), simulate(paper_model, scenario, stepwise=True)
    assert ours.summary["loop"] == "c" and theirs.summary["loop"] == "python"
    assert ours.summary["samples_rejected_by_reason"] == {"dropout": 1000, "non_finite": 1, "quaternion": 0,
                                                          "stale": 1000, "outlier": 2}
    assert_same_run(ours, theirs, NOT_LOGGED["in-process"], ("loop",))
