"""`spacecl campaign` on short campaigns: reproducible and paired draws, identical runs for any worker count and
on Dask (LocalCluster), resume after an interrupt (pool and Dask), failures recorded, physically valid targets,
refused campaign files, replays, the missing dask named."""

from __future__ import annotations

import dataclasses
import json
import logging
import sys

import distributed
import numpy as np
import pytest

from spacecl.runtime import simulation
from spacecl.codegen.spec import body_problem
from spacecl.runtime.campaign import QUIET_CLUSTER, TIMING, read_runs, run_campaign
from spacecl.runtime.campaign_file import load_campaign
from spacecl.runtime.cli import main as cli
from spacecl.runtime.scenario import load_scenario
from spacecl.errors import ScenarioError, SimulationDiverged

CAMPAIGN = """
runs = 3
seed = 7
attitude_bound_deg = 0.05

[base]
duration = 2.0

[targets]
mass = [10.0, 80.0]
com_low = [-0.4, -0.3, 0.2]
com_high = [0.4, 0.3, 0.7]
principal_moments = [2.0, 30.0]

[draws]
initial = [0.5, 1.5]
sensors = ["low", "nominal"]
base_rate = [0.0, 0.01]

[factors]
prioritization = ["pinv", "qp"]
"""
DRAW_COLUMNS = ("seed", "mass", "com_x", "com_y", "com_z", "moment_1", "moment_2", "moment_3", "initial",
                "sensors", "base_rate")


def _file(tmp_path, text=CAMPAIGN, name="c.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def _results(rows):
    """The rows without their timings (what must be identical between reruns)."""
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


def _counting(monkeypatch, fail=None):
    """Count simulate's calls; `fail(call_number, scenario)` may raise instead of running."""
    calls = []
    real = simulation.simulate

    def simulate(model, scenario, progress=False):
        calls.append(scenario.seed)
        if fail is not None:
            fail(len(calls), scenario)
        return real(model, scenario, progress)
    monkeypatch.setattr(simulation, "simulate", simulate)
    return calls


def test_runs_identical_for_one_and_two_workers_and_paired(tmp_path):
    campaign = load_campaign(_file(tmp_path))
    one = run_campaign(campaign, tmp_path / "one", jobs=1, progress=False)
    run_campaign(campaign, tmp_path / "two", jobs=2, progress=False)
    rows = read_runs(tmp_path / "one" / "runs.csv", ("prioritization",))
    assert len(rows) == 6 and {r["status"] for r in rows} == {"ok"}
    assert _results(rows) == _results(read_runs(tmp_path / "two" / "runs.csv", ("prioritization",)))
    for i in range(3):     # pinv and qp of draw i: the same target, guess, sensors, rate and noise seed
        pinv, qp = (r for r in rows if r["index"] == i)
        assert [pinv[c] for c in DRAW_COLUMNS] == [qp[c] for c in DRAW_COLUMNS]
        a, b = campaign.scenario(i, ("pinv",)).to_dict(), campaign.scenario(i, ("qp",)).to_dict()
        assert a.pop("controller") != b.pop("controller") and a == b
    assert len({r["seed"] for r in rows}) == 3 and len({r["mass"] for r in rows}) == 3
    assert one["paired"][0]["pairs"] == 3 and (tmp_path / "one" / "cdf.png").stat().st_size > 0
    saved = json.loads((tmp_path / "one" / "runs" / "0002-qp.json").read_text())
    assert saved["run"]["index"] == 2 and saved["units"]["t_1pct"] == "s"


def test_draw_depends_on_seed_and_index_alone(tmp_path):
    small = load_campaign(_file(tmp_path))
    large = load_campaign(_file(tmp_path, CAMPAIGN.replace("runs = 3", "runs = 50"), "large.toml"))
    assert small.draw(2) == large.draw(2) and small.draw(1) != small.draw(2)
    child = np.random.SeedSequence(7).spawn(3)[2].spawn(1)[0]      # the noise stream of the index's child
    assert small.draw(2).seed == np.random.default_rng(child).integers(2**31)
    fewer = load_campaign(_file(tmp_path, CAMPAIGN.replace("initial = [0.5, 1.5]\n", ""), "fewer.toml"))
    assert (fewer.draw(2).initial, fewer.draw(2).inertia, fewer.draw(2).seed) == \
        (None, small.draw(2).inertia, small.draw(2).seed)               # the other draws as they were
    assert small.scenario(2, ("qp",)).truth == small.scenario(2, ("pinv",)).truth
    other = load_campaign(_file(tmp_path, CAMPAIGN.replace("seed = 7", "seed = 8"), "other.toml"))
    assert other.draw(2) != small.draw(2)
    moving = load_campaign(_file(tmp_path, CAMPAIGN.replace("base_rate = [0.0, 0.01]\n", "base_rate = [0.0, 0.01]\n"
                                                            "linear_momentum = [1.0, 5.0]\n"), "moving.toml"))
    assert dataclasses.replace(moving.draw(2), linear_momentum=None) == small.draw(2)   # the other streams unchanged
    momentum = np.array(moving.draw(2).linear_momentum)
    assert 1.0 <= np.linalg.norm(momentum) <= 5.0
    capture = moving.scenario(2, ("qp",)).capture
    assert capture.linear_momentum == tuple(momentum) and capture.base_angular_velocity == small.draw(2).base_rate


def test_resume_after_interrupt_runs_only_the_missing(tmp_path, monkeypatch):
    campaign = load_campaign(_file(tmp_path))
    full = tmp_path / "full"
    run_campaign(campaign, full, jobs=1, progress=False)

    def interrupt(call, scenario):
        if call == 3:
            raise KeyboardInterrupt
    out = tmp_path / "resumed"
    _counting(monkeypatch, interrupt)
    with pytest.raises(KeyboardInterrupt):
        run_campaign(campaign, out, jobs=1, progress=False)
    kept = read_runs(out / "runs.csv", ("prioritization",))
    assert len(kept) == 2 and len(list((out / "runs").glob("*.json"))) == 2
    with open(out / "runs.csv", "a") as f:
        f.write("2,pinv,ok,,123")            # a row cut short by a crash: dropped, and its run redone
    calls = _counting(monkeypatch)
    run_campaign(campaign, out, jobs=1, progress=False)
    assert sorted(calls) == sorted(campaign.draw(i).seed for i in (1, 1, 2, 2))     # the 4 missing runs only
    assert _results(read_runs(out / "runs.csv", ("prioritization",))) == \
        _results(read_runs(full / "runs.csv", ("prioritization",)))
    calls = _counting(monkeypatch)
    run_campaign(campaign, out, jobs=2, progress=False)
    assert calls == [] and len(list((out / "runs").glob("*.json"))) == 6    # all recorded: nothing runs again
    with pytest.raises(ScenarioError, match="another campaign.*seed"):
        run_campaign(load_campaign(_file(tmp_path, CAMPAIGN.replace("seed = 7", "seed = 8"), "o.toml")), out,
                     progress=False)


def test_more_draws_extend_a_campaign(tmp_path, monkeypatch):
    run_campaign(load_campaign(_file(tmp_path, CAMPAIGN.replace("runs = 3", "runs = 1"), "one.toml")),
                 tmp_path / "out", jobs=1, progress=False)
    campaign = load_campaign(_file(tmp_path))
    calls = _counting(monkeypatch)
    run_campaign(campaign, tmp_path / "out", jobs=1, progress=False)
    assert sorted(calls) == sorted(campaign.draw(i).seed for i in (1, 1, 2, 2))
    fewer = run_campaign(load_campaign(tmp_path / "one.toml"), tmp_path / "out", jobs=1, progress=False)
    assert [c["runs"] for c in fewer["cells"]] == [1, 1]          # reported: the draws asked for
    assert len(read_runs(tmp_path / "out" / "runs.csv", ("prioritization",))) == 6     # kept: every run


def test_failing_runs_recorded_not_fatal(tmp_path, monkeypatch):
    campaign = load_campaign(_file(tmp_path))

    def fail(call, scenario):
        if scenario.seed == campaign.draw(0).seed and scenario.controller.prioritization == "qp":
            raise RuntimeError("solver exploded")
        if scenario.seed == campaign.draw(1).seed and scenario.controller.prioritization == "pinv":
            raise SimulationDiverged("paper6dof: the run diverged (forced)")
    _counting(monkeypatch, fail)
    report = run_campaign(campaign, tmp_path / "out", jobs=2, progress=False)
    rows = {(r["index"], r["prioritization"]): r for r in read_runs(tmp_path / "out" / "runs.csv", ("prioritization",))}
    assert len(rows) == 6
    assert rows[0, "qp"]["status"] == "error" and rows[0, "qp"]["reason"] == "RuntimeError: solver exploded"
    assert rows[1, "pinv"]["status"] == "diverged" and "forced" in rows[1, "pinv"]["reason"]
    assert sum(r["status"] == "ok" for r in rows.values()) == 4
    cells = {c["label"]: c for c in report["cells"]}
    assert cells["prioritization=qp"]["rates"]["finished"] == pytest.approx(2 / 3)
    assert cells["prioritization=qp"]["worst"][0]["run"] == "0000-qp"
    assert report["paired"][0]["pairs"] == 1
    assert "RuntimeError: solver exploded" in (tmp_path / "out" / "report.md").read_text()
    calls = _counting(monkeypatch)          # resumed: a failed run is a result (the same draw fails the same way)
    run_campaign(campaign, tmp_path / "out", jobs=1, progress=False)
    assert calls == []
    again = {(r["index"], r["prioritization"]): r for r in read_runs(tmp_path / "out" / "runs.csv", ("prioritization",))}
    assert _results(again.values()) == _results(rows.values())


def test_target_draws_are_physical_bodies(tmp_path):
    wide = CAMPAIGN.replace("principal_moments = [2.0, 30.0]", "principal_moments = [0.5, 60.0]")
    campaign = load_campaign(_file(tmp_path, wide))
    targets = campaign.spec.targets
    for i in range(2000):
        d = campaign.draw(i)
        xx, xy, xz, yy, yz, zz = d.inertia
        tensor = np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])
        moments = np.linalg.eigvalsh(tensor)
        assert moments[0] > 0 and moments[2] < moments[0] + moments[1]
        assert np.allclose(moments, d.moments, rtol=1e-9, atol=1e-12)
        assert 0.5 <= moments[0] and moments[2] <= 60.0
        assert body_problem(d.mass, tensor, {"com": d.com}) is None
        assert targets.mass[0] <= d.mass <= targets.mass[1]
        assert all(lo <= c <= hi for lo, c, hi in zip(targets.com_low, d.com, targets.com_high))
        assert 0.0 <= np.linalg.norm(d.base_rate) <= 0.01 and 0.5 <= d.initial <= 1.5


@pytest.mark.parametrize("change, message", [
    (("seed = 7", "seed = 7\nrepeats = 2"), "c.toml: repeats: unknown key; allowed in the top level: base, runs"),
    (("[targets]", "[targets]\ndensity = 3.0"), "c.toml: targets.density: unknown key"),
    (("[base]", "[base]\nspeed = 1"), "c.toml: base: speed: unknown key"),
    (("[base]", "[base]\ncapture = {joint_rates = [0.1]}"),
     "c.toml: base: capture.joint_rates: model paper6dof has 6 joints"),
    (('prioritization = ["pinv", "qp"]', 'prioritization = ["pinv", "lqr"]'), "c.toml: factors.prioritization[1]: "
                                                                            "must be one of 'pinv', 'qp'"),
    (('prioritization = ["pinv", "qp"]', 'estimator = ["reduced"]'), "c.toml: factors.estimator: unknown key"),
    (("mass = [10.0, 80.0]", "mass = [80.0, 10.0]"), "c.toml: targets.mass: must be [low, high] with low <= high"),
    (("runs = 3", "runs = 0"), "c.toml: runs: must be >= 1"),
    (('sensors = ["low", "nominal"]', 'sensors = ["perfect"]'), "c.toml: draws.sensors[0]: must be one of"),
    (("principal_moments = [2.0, 30.0]", "principal_moments = [1e-6, 30.0]"),
     "c.toml: targets.principal_moments: the range allows a body that is not physical"),
    (("com_high = [0.4, 0.3, 0.7]", "com_high = [40.0, 0.3, 0.7]"), "c.toml: targets.com_high: the range allows"),
    (("duration = 2.0", "duration = 2.5\ndt = 2.0"), "c.toml: base: dt: must be <= 1"),
])
def test_bad_campaign_files_are_refused_naming_the_key(tmp_path, change, message):
    with pytest.raises(ScenarioError) as err:
        load_campaign(_file(tmp_path, CAMPAIGN.replace(*change)))
    assert message in str(err.value)


def test_base_as_a_file_and_the_replay_reproduces_a_run(tmp_path):
    (tmp_path / "base.toml").write_text("duration = 2.0\n[sensors]\npreset = \"low\"\n")
    text = CAMPAIGN.replace("[base]\nduration = 2.0\n", "").replace("seed = 7", 'seed = 7\nbase = "base.toml"')
    campaign = load_campaign(_file(tmp_path, text.replace("runs = 3", "runs = 1")))
    out = tmp_path / "out"
    report = run_campaign(campaign, out, jobs=1, progress=False)
    worst = report["cells"][1]["worst"][0]
    replay = out / "replay" / f"{worst['run']}.toml"
    assert load_scenario(replay) == campaign.scenario(0, ("qp",))
    assert worst["command"] == f"spacecl simulate {replay} --out {out / 'replay' / worst['run']}"
    assert cli(["simulate", str(replay), "--out", str(tmp_path / "replayed"), "--no-plots", "--quiet"]) == 0
    summary = json.loads((tmp_path / "replayed" / "summary.json").read_text())["summary"]
    row = next(r for r in read_runs(out / "runs.csv", ("prioritization",)) if r["prioritization"] == "qp")
    assert summary["param_error_final_max"] == row["error_final_max"]


def test_cli_campaign_writes_the_report_and_resumes(tmp_path, capsys):
    path = _file(tmp_path)
    out = tmp_path / "out"
    args = ["campaign", str(path), "--out", str(out), "--runs", "1", "--duration", "1", "--jobs", "1", "--quiet"]
    assert cli(args) == 0
    text = capsys.readouterr().out
    assert "prioritization=pinv: 1 runs, success" in text and "report:" in text
    report = (out / "report.md").read_text()
    assert "| prioritization=qp | 1 |" in report and "pinv -> qp" in report and "spacecl simulate" in report
    assert json.loads((out / "campaign.json").read_text())["duration_s"] == 1.0
    assert cli(args[:-1]) == 0                   # resumed: nothing left to run, the same report
    assert (out / "report.md").read_text() == report
    assert "campaign:" not in capsys.readouterr().err     # the progress bar: silent when stderr is no terminal


@pytest.fixture(scope="module")
def cluster():
    """One silent LocalCluster of 2 workers for the module's tests that name a scheduler's address."""
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, **QUIET_CLUSTER,
                                  silence_logs=logging.ERROR) as local:
        yield local


def test_dask_local_cluster_gives_the_pool_s_runs(tmp_path):
    campaign = load_campaign(_file(tmp_path))
    run_campaign(campaign, tmp_path / "pool", jobs=2, progress=False)
    run_campaign(campaign, tmp_path / "dask", jobs=2, progress=False, scheduler="local")
    rows = read_runs(tmp_path / "pool" / "runs.csv", ("prioritization",))
    assert len(rows) == 6 and _results(rows) == _results(read_runs(tmp_path / "dask" / "runs.csv", ("prioritization",)))
    saved = [json.loads((tmp_path / engine / "runs" / "0002-qp.json").read_text()) for engine in ("pool", "dask")]
    assert saved[0]["scenario"] == saved[1]["scenario"] and _results([saved[0]["run"]]) == _results([saved[1]["run"]])


def test_dask_campaign_resumes_after_interrupt(tmp_path, monkeypatch, cluster):
    campaign = load_campaign(_file(tmp_path))
    submitted, real = [], distributed.as_completed

    def interrupted(futures):                  # Ctrl-C while waiting, after two runs have come back
        submitted.append(len(futures))
        for n, future in enumerate(real(futures)):
            if n == 2:
                raise KeyboardInterrupt
            yield future
    monkeypatch.setattr(distributed, "as_completed", interrupted)
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        run_campaign(campaign, out, progress=False, scheduler=cluster.scheduler_address)
    assert len(read_runs(out / "runs.csv", ("prioritization",))) == 2
    monkeypatch.setattr(distributed, "as_completed", lambda futures: submitted.append(len(futures)) or real(futures))
    run_campaign(campaign, out, progress=False, scheduler=cluster.scheduler_address)
    assert submitted == [6, 4] and len(list((out / "runs").glob("*.json"))) == 6      # the 4 missing runs only
    pool = run_campaign(campaign, tmp_path / "pool", jobs=2, progress=False)
    assert _results(read_runs(out / "runs.csv", ("prioritization",))) == \
        _results(read_runs(tmp_path / "pool" / "runs.csv", ("prioritization",))) and pool["runs"] == 6


def test_scheduler_without_dask_names_the_extra(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "distributed", None)          # import distributed: ImportError
    out = tmp_path / "out"
    assert cli(["campaign", str(_file(tmp_path)), "--out", str(out), "--scheduler", "local", "--quiet"]) == 1
    assert "--scheduler needs dask.distributed: pip install 'spacecl[campaign]'" in capsys.readouterr().err
    assert not (out / "runs.csv").exists()


def test_the_uncertainty_table_counts_the_runs_within_the_nees_bound():
    from spacecl.runtime.campaign_report import NEES_BOUND, _uncertainty
    rows = [{"h_nees": 5.0, "identified": 1}, {"h_nees": NEES_BOUND + 1.0, "identified": 1},
            {"h_nees": 12.0, "identified": 0}, {"h_nees": None, "identified": None}]
    u = _uncertainty(rows)
    assert (u["runs"], u["identified"], u["nees_within"], u["nees_median"], u["nees_worst"]) == \
        (3, 2, 2, 12.0, NEES_BOUND + 1.0)
    assert _uncertainty([])["nees_median"] is None


def test_a_row_cut_mid_field_is_dropped_though_it_has_every_field(tmp_path):
    """runs.csv's last row without its line end (a crash inside the last field): its field count is complete, its
    last number is not; read_runs drops it. The same row with its line end is read."""
    from spacecl.runtime.campaign import COLUMNS, write_runs
    names = ["index", "prioritization", *COLUMNS]
    row = {n: None for n in names} | {"index": 3, "prioritization": "qp", "status": "ok"}
    path = tmp_path / "runs.csv"
    write_runs(path, [row | {"index": 1}], ("prioritization",))
    whole = path.read_text()
    cells = ["3", "qp", *["" for _ in COLUMNS]]
    cells[names.index("status")] = "ok"
    cells[-1] = "0.00012"                                   # the last column's value, cut from 0.000123
    path.write_text(whole + ",".join(cells))
    assert [r["index"] for r in read_runs(path, ("prioritization",))] == [1]
    path.write_text(whole + ",".join(cells) + "\r\n")
    assert [r["index"] for r in read_runs(path, ("prioritization",))] == [1, 3]
