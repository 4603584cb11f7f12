"""Streamed results: a run written to --out chunk by chunk equals the run kept in memory, keeps every N-th row
with --every while its summary still counts every step, loads back, refuses a full disk after its first part,
names the file it could not write, and needs memory that does not grow with its duration."""

from __future__ import annotations

import errno
import json
import math
import tracemalloc

import numpy as np
import pytest

from conftest import PAPER, interrupt_plant
from spacecl.runtime import recording, results, run_summary
from spacecl.runtime.results import SimulationResult
from spacecl.runtime.cli import main as cli
from spacecl.runtime.simulation import simulate
from spacecl.errors import OutputError, SimulationInterrupted

NOISY = PAPER.replace(duration=12.0, sensors={"preset": "nominal"})
TIMING = ("wall_time_s", "time_share", "controller_step_us_median", "controller_step_us_p99")


def _untimed(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k not in TIMING and k != "P_estimate"}


@pytest.fixture(scope="module")
def in_memory(paper_model):
    return simulate(paper_model, NOISY)


def test_a_streamed_run_equals_the_run_in_memory(paper_model, in_memory, tmp_path, monkeypatch):
    monkeypatch.setattr(recording, "CHUNK_ROWS", 257)        # 1201 rows: 5 parts, the last one short
    streamed = simulate(paper_model, NOISY, out=tmp_path, csv=True)
    assert len(list((tmp_path / "series").glob("part-*.parquet"))) == 5
    assert _untimed(streamed.summary) == _untimed(in_memory.summary)
    # the linear-momentum test sums its rows chunk by chunk: the same to round-off
    np.testing.assert_allclose(streamed.summary["P_estimate"], in_memory.summary["P_estimate"], rtol=1e-12)
    streamed.save(tmp_path, csv=True)
    loaded = SimulationResult.load(tmp_path)
    assert set(loaded.series) == set(in_memory.series)
    for name in (name for name in in_memory.series if not name.endswith("_us")):     # not the step times
        np.testing.assert_array_equal(loaded.series[name], in_memory.series[name], err_msg=name)
    csv = np.loadtxt(tmp_path / "series.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(csv[:, 0], in_memory.series["t"])
    assert json.loads((tmp_path / "summary.json").read_text())["summary"]["t_converge"] == \
        in_memory.summary["t_converge"]


def test_every_keeps_the_multiples_and_the_last_row_and_the_summary_counts_every_step(paper_model, in_memory,
                                                                                       tmp_path, monkeypatch):
    monkeypatch.setattr(recording, "CHUNK_ROWS", 100)        # strides across chunk boundaries
    thinned = simulate(paper_model, NOISY, out=tmp_path, every=7, csv=False)
    t = thinned.series["t"]
    expected = np.append(np.arange(0, 1201, 7), 1200) * NOISY.dt
    np.testing.assert_allclose(t, expected, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(thinned.series["h"], in_memory.series["h"][np.round(expected / NOISY.dt).astype(int)])
    momentum_test = ("P_estimate_sigma", "linear_momentum_detected")
    assert {k: v for k, v in _untimed(thinned.summary).items() if k not in momentum_test} == \
        {k: v for k, v in _untimed(in_memory.summary).items() if k not in momentum_test}
    assert not (tmp_path / "series.csv").exists()
    # the momentum test averages the kept rows: an estimate of the same mean, within its own sigma
    assert thinned.summary["P_estimate_sigma"] == pytest.approx(in_memory.summary["P_estimate_sigma"], rel=0.02)
    assert np.all(np.abs(np.subtract(thinned.summary["P_estimate"], in_memory.summary["P_estimate"]))
                  < in_memory.summary["P_estimate_sigma"])


def test_saving_a_result_in_memory_with_every(in_memory, tmp_path):
    in_memory.save(tmp_path, every=500, csv=False)
    np.testing.assert_allclose(SimulationResult.load(tmp_path).series["t"], [0.0, 5.0, 10.0, 12.0])
    np.testing.assert_array_equal(SimulationResult.load(tmp_path, every=2).series["t"], [0.0, 10.0])


def test_an_interrupted_streamed_run_keeps_its_parts(paper_model, tmp_path, monkeypatch):
    monkeypatch.setattr(recording, "CHUNK_ROWS", 40)
    interrupt_plant(monkeypatch, 100)
    with pytest.raises(SimulationInterrupted) as err:
        simulate(paper_model, PAPER.replace(duration=20.0), out=tmp_path, stepwise=True)
    err.value.result.save(tmp_path)
    loaded = SimulationResult.load(tmp_path)
    assert loaded.summary["stopped"] == "interrupted" and len(loaded.series["t"]) == 100
    assert np.isfinite(loaded.series["ddtheta_cmd"]).all()


def test_a_disk_too_small_for_the_run_is_refused_after_the_first_part(paper_model, tmp_path, monkeypatch):
    monkeypatch.setattr(recording, "CHUNK_ROWS", 100)
    free = type("Usage", (), {"free": 200_000})
    monkeypatch.setattr(results.shutil, "disk_usage", lambda path: free)
    with pytest.raises(OutputError, match=r"series need about .* GiB more at \d+ bytes a row.*--every N"):
        simulate(paper_model, PAPER.replace(duration=20.0), out=tmp_path)
    assert [p.name for p in (tmp_path / "series").iterdir()] == ["part-00000.parquet"]


def _failing_write(monkeypatch, call: int, error: OSError) -> None:
    """The `call`-th part written raises `error` (a disk that filled up, an I/O error)."""
    save, writes = results.pq.write_table, {"n": 0}

    def failing(table, where, **options):
        writes["n"] += 1
        if writes["n"] == call:
            raise error
        save(table, where, **options)
    monkeypatch.setattr(results.pq, "write_table", failing)


def test_a_failed_write_names_the_file_and_the_complete_parts(paper_model, tmp_path, monkeypatch):
    monkeypatch.setattr(recording, "CHUNK_ROWS", 50)
    _failing_write(monkeypatch, 3, OSError(errno.ENOSPC, "No space left on device"))
    with pytest.raises(OutputError, match=r"could not write .*part-00002.parquet \(No space left on device\)"
                                          r"; parts 0..1 in .*series are complete"):
        simulate(paper_model, PAPER.replace(duration=5.0), out=tmp_path)
    assert sorted(p.name for p in (tmp_path / "series").iterdir()) == ["part-00000.parquet", "part-00001.parquet"]


def test_a_full_disk_at_summary_json_leaves_no_truncated_one(paper_model, tmp_path, monkeypatch, capsys):
    """summary.json is written beside itself and renamed: a write that fails (a full disk) names the file, raises
    OutputError (the CLI: an error line, exit 1, no traceback) and leaves no summary.json, whole or cut (the run's
    start removed the previous run's: none may pass for this one), and no temporary file."""
    path = tmp_path / "s.toml"
    path.write_text("duration = 1.0\n")
    out = tmp_path / "run"
    assert cli(["simulate", str(path), "--out", str(out), "--quiet", "--no-plots"]) == 0
    real = results.os.replace

    def full(src, dst):
        if str(dst).endswith("summary.json"):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(src, dst)
    monkeypatch.setattr(results.os, "replace", full)
    path.write_text("duration = 2.0\n")
    assert cli(["simulate", str(path), "--out", str(out), "--quiet", "--no-plots"]) == 1
    err = capsys.readouterr().err
    assert f"could not write {out / 'summary.json'} (No space left on device)" in err and "Traceback" not in err
    assert not (out / "summary.json").exists() and not list(out.glob(".summary.json*"))
    assert len(list((out / "series").glob("part-*.parquet"))) == 1      # the run's series itself is complete


def _peak_bytes(paper_model, duration: float, out) -> int:
    tracemalloc.start()
    try:
        simulate(paper_model, PAPER.replace(duration=duration), out=out, csv=False)
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_a_streamed_runs_memory_does_not_grow_with_its_duration(paper_model, tmp_path, monkeypatch):
    """Peak Python-heap memory (numpy's buffers included) of a 3 s and a 30 s streamed run with 100-step chunks:
    the longer run holds ten times the rows but only its summary's quantile columns more (16 bytes a step). In
    memory, the same 30 s run needs ~10x the 3 s one's."""
    monkeypatch.setattr(recording, "CHUNK_ROWS", 100)
    simulate(paper_model, PAPER.replace(duration=30.0), out=tmp_path / "warm", csv=False)   # one-time work (a loop
    # library built, a cache filled) out of the measurement: a 30 s run once peaked 3.9 MB above a 3 s one
    short, long = _peak_bytes(paper_model, 3.0, tmp_path / "a"), _peak_bytes(paper_model, 30.0, tmp_path / "b")
    assert long - short < 3000 * 16 * 2 + 200_000, (short, long)
    tracemalloc.start()
    simulate(paper_model, PAPER.replace(duration=30.0))
    in_memory = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert in_memory > 3 * long, (in_memory, long)


def test_the_statistics_of_chunks_are_those_of_the_whole_run(paper_model, in_memory):
    """RunStatistics fed the rows in three uneven chunks gives the one-chunk summary, on rows made to exercise
    every reduction: a drifting momentum, a limit passed late, an error that settles in the last chunk."""
    s = {name: np.array(values) for name, values in in_memory.series.items()}
    rows = len(s["t"])
    s["momentum"] += np.linspace(0.0, 3.0, rows)[:, None]
    s["theta"][900:950, 2] = 2.0
    s["param_error"][:1100], s["param_error"][1100:] = 0.5, 0.002

    def summary(cuts):
        stats = run_summary.RunStatistics(paper_model, NOISY)
        for a, b in zip([0, *cuts], [*cuts, rows]):
            stats.add({name: values[a:b] for name, values in s.items()})
        return stats.summary(0.0)
    whole = summary([])
    assert summary([1, 950, 1150]) == whole
    assert whole["momentum_drift_max"] == pytest.approx(3.0)
    assert whole["t_converge"] == pytest.approx(11.0) and whole["joint_time_outside_position_s"] == pytest.approx(0.5)


def test_the_cli_streams_thins_and_refuses_a_bad_every(paper_model, tmp_path, capsys):
    path = tmp_path / "s.toml"
    path.write_text("duration = 3.0\n")
    assert cli(["simulate", str(path), "--out", str(tmp_path / "bad"), "--every", "0", "--quiet"]) == 1
    assert "--every 0: keep every N-th step" in capsys.readouterr().err
    huge = str(10**30)                       # beyond numpy's int64: refused before anything is written
    assert cli(["simulate", str(path), "--out", str(tmp_path / "huge"), "--every", huge, "--quiet"]) == 1
    assert f"--every {huge}: keep every N-th step, N a whole number from 1 to 1e+08" in capsys.readouterr().err
    assert not (tmp_path / "huge").exists() and not (tmp_path / "bad").exists()
    out = tmp_path / "run"
    assert cli(["simulate", str(path), "--out", str(out), "--every", "10", "--quiet", "--no-plots"]) == 0
    loaded = SimulationResult.load(out)
    np.testing.assert_allclose(loaded.series["t"], np.arange(0, 301, 10) * 0.01)
    assert not (out / "series.csv").exists() and loaded.summary["steps"] == 300


@pytest.mark.parametrize("stepwise, kept", [(True, 100), (False, 150)])
def test_ctrl_c_during_a_chunks_write_waits_for_it(paper_model, tmp_path, monkeypatch, stepwise, kept):
    """A real SIGINT that arrives while a chunk is written is held until the chunk is done: its rows are counted
    once and the CSV has one header (an interrupt half way through the write counted the chunk twice). The second
    chunk (rows 50..99) is written when row 100 comes: the stepwise loop stops there; the in-process loop had
    computed the piece of rows 100..149 that came, and keeps it whole."""
    import os
    import signal
    monkeypatch.setattr(recording, "CHUNK_ROWS", 50)
    save, sent = results.pq.write_table, {"n": 0}

    def interrupting(table, where, **options):
        sent["n"] += 1
        if sent["n"] == 2:
            os.kill(os.getpid(), signal.SIGINT)
        save(table, where, **options)
    monkeypatch.setattr(results.pq, "write_table", interrupting)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)     # Python's own, whatever ran before
    try:
        with pytest.raises(SimulationInterrupted) as err:
            simulate(paper_model, PAPER.replace(duration=5.0), out=tmp_path, stepwise=stepwise, csv=True)
    finally:
        signal.signal(signal.SIGINT, previous)
    err.value.result.save(tmp_path, csv=True)
    loaded = SimulationResult.load(tmp_path)
    rows = len(loaded.series["t"])
    assert rows == kept and loaded.summary["steps"] == rows          # a control step a row, counted once
    lines = (tmp_path / "series.csv").read_text().splitlines()
    assert len(lines) == rows + 1 and sum(line.startswith("t [s]") for line in lines) == 1


def test_an_interrupt_at_a_chunk_boundary_keeps_the_last_row(paper_model, tmp_path, monkeypatch):
    monkeypatch.setattr(recording, "CHUNK_ROWS", 50)
    interrupt_plant(monkeypatch, 100)                 # rows 0..99 kept: the run ends on the second chunk's last row
    with pytest.raises(SimulationInterrupted) as err:
        simulate(paper_model, PAPER.replace(duration=5.0), out=tmp_path, every=7, stepwise=True)
    assert err.value.result.series["t"][-1] == pytest.approx(0.99)


def test_a_second_run_into_a_folder_leaves_nothing_of_the_first(paper_model, tmp_path, monkeypatch):
    simulate(paper_model, PAPER.replace(duration=1.0), out=tmp_path, csv=True).save(tmp_path, csv=True)
    simulate(paper_model, PAPER.replace(duration=1.0), out=tmp_path, every=10).save(tmp_path)
    assert not (tmp_path / "series.csv").exists() and len(SimulationResult.load(tmp_path).series["t"]) == 11
    monkeypatch.setattr(recording, "CHUNK_ROWS", 20)
    _failing_write(monkeypatch, 2, OSError(errno.EIO, "Input/output error"))
    with pytest.raises(OutputError):
        simulate(paper_model, PAPER.replace(duration=1.0), out=tmp_path)
    with pytest.raises(OutputError, match="cannot read summary.json"):     # not the first run's summary
        SimulationResult.load(tmp_path)
    assert not list((tmp_path / "series").glob(".*tmp"))


def test_every_beyond_the_run_keeps_the_momentum_tests_window(paper_model, tmp_path):
    short = NOISY.replace(duration=0.5)
    whole, thinned = simulate(paper_model, short), simulate(paper_model, short, out=tmp_path, every=1000)
    assert len(thinned.series["t"]) == 2
    assert thinned.summary["P_estimate_sigma"] == pytest.approx(whole.summary["P_estimate_sigma"], rel=1e-12)
    assert thinned.summary["linear_momentum_detected"] == whole.summary["linear_momentum_detected"]


def test_a_state_that_went_nan_has_nan_maxima_in_any_chunking(paper_model, in_memory):
    s = {name: np.array(values) for name, values in in_memory.series.items()}
    s["theta"][-3:, 2] = np.nan
    s["attitude_deg"][-3:] = np.nan
    s["momentum"][-3:] = np.nan
    for cuts in ([], [600]):
        stats = run_summary.RunStatistics(paper_model, NOISY)
        for a, b in zip([0, *cuts], [*cuts, len(s["t"])]):
            stats.add({name: values[a:b] for name, values in s.items()})
        summary = stats.summary(0.0)
        assert np.isnan(summary["joint_abs_max_rad"][2]) and np.isfinite(summary["joint_abs_max_rad"][1])
        assert math.isnan(summary["base_attitude_max_deg"]) and math.isnan(summary["momentum_drift_max"])


def test_a_folder_of_the_earlier_layout_loads(in_memory, tmp_path):
    """Before the parts, a result folder held one series.npz (with h_true in it)."""
    in_memory.save(tmp_path / "new", csv=False)
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "summary.json").write_text((tmp_path / "new" / "summary.json").read_text())
    np.savez_compressed(tmp_path / "old" / "series.npz", h_true=in_memory.h_true, **dict(in_memory.series))
    old = SimulationResult.load(tmp_path / "old")
    assert set(old.series) == set(in_memory.series)
    np.testing.assert_array_equal(old.series["h"], in_memory.series["h"])


def test_the_series_folder_is_one_table_to_pandas_polars_and_duckdb(paper_model, in_memory, tmp_path, monkeypatch):
    """The parts of a streamed run, read by three Parquet readers as one table: every row of the run in order, a
    column per entry (h's by parameter name), the values those of the run, the unit in each field's metadata."""
    import duckdb
    import pandas
    import polars
    import pyarrow.parquet as pq
    monkeypatch.setattr(recording, "CHUNK_ROWS", 257)
    simulate(paper_model, NOISY, out=tmp_path)
    series = tmp_path / "series"
    frame = pandas.read_parquet(series)
    np.testing.assert_array_equal(frame["t"], in_memory.series["t"])
    np.testing.assert_array_equal(frame["theta[2]"], in_memory.series["theta"][:, 2])
    np.testing.assert_array_equal(frame["h[I_xy]"], in_memory.series["h"][:, paper_model.parameter_names.index("I_xy")])
    assert frame.shape[1] == sum(int(np.prod(a.shape[1:])) for a in in_memory.series.values())
    table = polars.read_parquet(series / "*.parquet")
    np.testing.assert_array_equal(table["qb[6]"].to_numpy(), in_memory.series["qb"][:, 6])
    [(rows, last)] = duckdb.sql(f"SELECT count(*), max(t) FROM read_parquet('{series}/*.parquet')").fetchall()
    assert rows == len(in_memory.series["t"]) and last == in_memory.series["t"][-1]
    schema = pq.read_schema(series / "part-00000.parquet")
    units = {name: schema.field(name).metadata[b"unit"].decode() for name in ("t", "theta[0]", "h[inv_mass]",
                                                                             "h[a_x]", "attitude_deg")}
    assert units == {"t": "s", "theta[0]": "rad", "h[inv_mass]": "1/kg", "h[a_x]": "m", "attitude_deg": "deg"}


def test_a_folder_of_npz_parts_still_loads_and_a_foreign_part_is_refused(in_memory, tmp_path):
    """Result folders written as NPZ parts load as before; a series/ part that is not a spacecl one is refused
    naming it."""
    in_memory.save(tmp_path / "new")
    old = tmp_path / "old"
    (old / "series").mkdir(parents=True)
    (old / "summary.json").write_text((tmp_path / "new" / "summary.json").read_text())
    series = dict(in_memory.series)
    for j, rows in enumerate((slice(0, 500), slice(500, None))):
        np.savez_compressed(old / "series" / f"part-{j:05d}.npz", **{k: v[rows] for k, v in series.items()})
    loaded = SimulationResult.load(old)
    assert set(loaded.series) == set(series) and loaded.series.rows == len(series["t"])
    np.testing.assert_array_equal(loaded.series["measured_nu"], series["measured_nu"])
    import pyarrow as pa
    import pyarrow.parquet as pq
    foreign = tmp_path / "foreign"
    (foreign / "series").mkdir(parents=True)
    pq.write_table(pa.table({"t": [0.0]}), foreign / "series" / "part-00000.parquet")
    with pytest.raises(OutputError, match=r"part-00000.parquet: not a part of a spacecl result"):
        results.FileSeries(foreign)


def test_a_chunk_without_rows_is_a_table_without_rows():
    """series_table of a chunk with no rows (every series of any shape): the columns and their shapes kept."""
    chunk = {"t": np.zeros(0), "theta": np.zeros((0, 6)), "cube": np.zeros((0, 2, 3))}
    table = results.series_table(chunk, tuple(f"p{j}" for j in range(10)))
    assert table.num_rows == 0 and table.num_columns == 1 + 6 + 6


def test_csv_and_no_csv_together_are_refused(tmp_path, capsys):
    path = tmp_path / "s.toml"
    path.write_text("duration = 0.5\n")
    with pytest.raises(SystemExit):
        cli(["simulate", str(path), "--out", str(tmp_path / "run"), "--csv", "--no-csv", "--quiet", "--no-plots"])
    assert "not allowed with argument" in capsys.readouterr().err and not (tmp_path / "run").exists()
