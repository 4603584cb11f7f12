"""Checks before a run (runtime/preflight.py): the output folder, the memory of the logs, and dt against the
sampled closed loop, whose stability bound is checked against closed-loop runs on either side of it."""

from __future__ import annotations

import warnings

import pytest

from spacecl.runtime import preflight
from spacecl.runtime.cli import main as cli
from spacecl.runtime.scenario import Scenario
from spacecl.runtime.recording import RawLog
from spacecl.runtime.simulation import simulate
from spacecl.errors import InputWarning, ScenarioError, SimulationDiverged

# an attitude-limited and a joint-limited gain set: the rule must find the bound of either loop
GAINS = {"attitude": {"k_o1": 10.0, "k_o2": 20.0},
         "joint": {"k_o1": 2.0, "k_o2": 4.0, "k_theta1": 20.0, "k_theta2": 100.0}}


def _at(controller: dict, dt: float) -> Scenario:
    dt = round(dt, 3)
    return Scenario().replace(sensors={"preset": "none"}, controller=controller, dt=dt, duration=round(400 * dt, 10))


@pytest.mark.parametrize("limited", sorted(GAINS))
def test_the_stability_bound_of_dt_is_the_closed_loops(paper_model, limited, monkeypatch):
    """400 steps at 0.85x the bound hold, at 1.15x they diverge, and that dt is refused naming the bound."""
    gains = GAINS[limited]
    bound = preflight._largest_stable_dt(_at(gains, 0.5))
    radius = preflight.sampled_radius(_at(gains, 1.15 * bound))
    assert max(radius, key=radius.get).startswith(limited)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", InputWarning)
        simulate(paper_model, _at(gains, 0.85 * bound))
        unstable = _at(gains, 1.15 * bound)
        with pytest.raises(ScenarioError, match=rf"dt = {unstable.dt:g} s: the sampled {limited}.* below {bound:.3g} s"):
            simulate(paper_model, unstable)
        monkeypatch.setattr(preflight, "check_sampling", lambda scenario: None)     # the run itself, past the check
        with pytest.raises(SimulationDiverged):
            simulate(paper_model, unstable)


def test_a_fast_loop_against_the_sampling_is_warned():
    with pytest.warns(InputWarning, match="fast against the sampling"):
        preflight.check_sampling(_at({}, 0.1))
    with warnings.catch_warnings():
        warnings.simplefilter("error", InputWarning)
        preflight.check_sampling(Scenario())          # the paper's dt: quiet


def test_the_memory_estimate_is_the_logs_allocation_and_refuses_what_does_not_fit():
    n, rows = 6, 1000
    log = RawLog(rows, n, (6, 13))
    allocated = sum(a.nbytes for a in (log.x, log.meas, log.h, log.L, log.applied, log.ddtheta, log.dnu, log.d,
                                       log.h_sigma, log.L_sigma, log.h_covariance, log.scalars, log.b)) + log.A.base.nbytes
    assert preflight.log_bytes_per_step(n) * rows == allocated
    torque = RawLog(rows, n, (6, 13), torque=True)       # the torque drive's logs add its two torques
    assert preflight.log_bytes_per_step(n, torque=True) * rows == allocated + torque.tau_cmd.nbytes * 2
    long = Scenario().replace(duration=1e5)
    preflight.check_memory(long, n, available=1000 * 2**30)
    with pytest.raises(ScenarioError, match=r"duration = 100000 s at dt = 0.01 s is 10,000,000 steps.* GiB"):
        preflight.check_memory(long, n, available=2**30)


def test_out_must_be_a_writable_folder(tmp_path, capsys):
    existing = tmp_path / "a_file"
    existing.write_text("x")
    with pytest.raises(ScenarioError, match="is an existing file"):
        preflight.check_output(existing)
    with pytest.raises(ScenarioError, match="cannot write there"):
        preflight.check_output(existing / "below")
    preflight.check_output(tmp_path / "new" / "folder")
    assert (tmp_path / "new" / "folder").is_dir() and not list((tmp_path / "new" / "folder").iterdir())
    scenario = tmp_path / "s.toml"
    scenario.write_text("duration = 1.0\n")
    assert cli(["simulate", str(scenario), "--out", str(existing), "--quiet", "--no-plots"]) == 1
    assert "is an existing file" in capsys.readouterr().err and existing.read_text() == "x"
    long_name = tmp_path / ("x" * 300)       # beyond NAME_MAX (255): the OS refuses even to look it up
    with pytest.raises(ScenarioError, match=r"--out .*x{300}: cannot write there \(File name too long\)"):
        preflight.check_output(long_name)


def test_an_empty_out_is_refused_not_the_working_folder(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "s.toml").write_text("duration = 1.0\n")
    with pytest.raises(SystemExit) as stop:
        cli(["simulate", "s.toml", "--out", "", "--quiet", "--no-plots"])
    assert stop.value.code == 2
    assert "argument --out: an empty path" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml"]


def test_a_second_run_into_a_folder_a_run_is_writing_is_refused(tmp_path, capsys):
    """The output folder's lock (runtime.preflight.lock_output): while one command holds it, `spacecl simulate`
    into the same folder is refused naming it, and writes nothing there; once released the run goes through and
    leaves no lock file behind."""
    scenario = tmp_path / "s.toml"
    scenario.write_text("duration = 1.0\n")
    out = tmp_path / "run"
    out.mkdir()
    held = preflight.lock_output(out)
    try:
        assert cli(["simulate", str(scenario), "--out", str(out), "--quiet", "--no-plots"]) == 1
        assert f"--out {out}: another spacecl run is writing there" in capsys.readouterr().err
        assert sorted(p.name for p in out.iterdir()) == [preflight.LOCK_NAME]
    finally:
        held.close()
    assert cli(["simulate", str(scenario), "--out", str(out), "--quiet", "--no-plots"]) == 0
    assert (out / "summary.json").is_file() and not (out / preflight.LOCK_NAME).exists()
