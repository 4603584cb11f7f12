"""A run's result and its files: named time series with units, the summary, save and load.

Layout of a result folder:
- `summary.json`: the summary, the scenario, h*, the units of every series;
- `series/part-NNNNN.npz`: the time series in row chunks (each part a complete NPZ of every series, written
  to a temporary name and renamed, so a run that is killed leaves complete parts only);
- `series.csv` (optional): the same rows, one column per entry, `name [unit]` headers.

A run with `--out` streams its chunks into the folder as it goes (runtime/simulation.py), so its memory does not
grow with its duration; `SimulationResult.series` then reads a series from the parts when it is asked for
(`FileSeries`). NPZ parts because each one is complete the moment it is renamed (a Parquet or HDF5 file is
readable only once closed, or needs a journal), and because numpy alone reads them: `np.load(part)[name]`, or
`SimulationResult.load(folder).series[name]` for the whole run.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import threading
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from codegen.spec import PARAMETER_UNITS
from spacecl.errors import OutputError

UNITS = {
    "t": "s", "h": "parameter_units", "h_bar": "1", "d": "parameter_units", "param_error": "1",
    "h_sigma": "parameter_units", "L_sigma": "N m s",
    "L_estimate": "N m s", "measured_qb": "m | 1", "measured_theta": "rad", "measured_nu": "m/s | rad/s",
    "ddtheta_applied": "rad/s^2", "tau_cmd": "N m", "tau_applied": "N m", "rejected": "index in rejection_reasons (-1: accepted)", "outlier_distance": "sigma",
    "projected": "1", "well_posed": "1",
    "lambda_min": "1", "p_used": "1", "xi2": "units of z (absolute) or 1 (relative)", "attitude_deg": "deg", "qb": "m | 1", "theta": "rad",
    "dtheta": "rad/s", "ddtheta_cmd": "rad/s^2", "dw_b": "rad/s^2", "momentum": "N s | N m s",
    "regressor_residual": "1", "sigma_min": "kg m^2", "damped": "1", "hbo_indefinite": "1",
    "qp_slack": "N m", "qp_fallback": "1", "qp_almost": "1", "qp_bound_conflict": "1", "non_finite": "1",
    "controller_us": "us", "estimator_us": "us", "plant_us": "us",
}
_PER_PARAMETER = ("h", "h_bar", "d", "param_error", "h_sigma")    # series whose columns are the entries of h


@contextlib.contextmanager
def deferred_interrupts():
    """SIGINT and SIGTERM held back while the block runs and handed to their handlers when it ends (the handlers
    swapped for one that notes them: masking the signal would not do, since any thread of the process may take
    it). Only the main thread can set handlers; elsewhere the block runs as it is."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    noted = []
    previous = {number: signal.signal(number, lambda signum, frame: noted.append(signum))
                for number in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)
        for number in dict.fromkeys(noted):      # each held signal to its own handler, at once (a signal sent
            handler = previous[number]           # again could land in a __del__, where Python drops the error)
            if callable(handler):
                handler(number, None)
            elif handler == signal.SIG_DFL:
                os.kill(os.getpid(), number)


class MemorySeries(Mapping):
    """A run's series held in memory: name -> array (first axis time)."""

    def __init__(self, series: dict[str, np.ndarray]):
        self._series = series

    def __getitem__(self, name: str) -> np.ndarray:
        return self._series[name]

    def __iter__(self):
        return iter(self._series)

    def __len__(self) -> int:
        return len(self._series)

    def chunks(self, names=None) -> Iterator[dict[str, np.ndarray]]:
        """The rows in chunks, each a dict of the series `names` (default: all): here one chunk."""
        yield {name: self._series[name] for name in (names or self._series)}


class MemorySink:
    """Keeps a run's chunks in memory: its series are a MemorySeries."""

    every = 1

    def __init__(self):
        self.chunks = []

    def append(self, chunk: dict, last: bool = False) -> None:
        self.chunks.append(chunk)

    def series(self) -> MemorySeries:
        if len(self.chunks) == 1:
            return MemorySeries(self.chunks[0])
        return MemorySeries({name: np.concatenate([c[name] for c in self.chunks]) for name in self.chunks[0]})


class FileSeries(Mapping):
    """A run's series in a result folder's parts, read on demand; `every` keeps every every-th row of them."""

    def __init__(self, folder: str | Path, every: int = 1):
        self.folder, self.every = Path(folder), int(every)
        self.parts = sorted((self.folder / "series").glob("part-*.npz"))
        if not self.parts and (self.folder / "series.npz").is_file():
            self.parts = [self.folder / "series.npz"]      # a folder of the layout before the parts (one file)
        if not self.parts:
            raise OutputError(f"{self.folder}: no series/part-*.npz (was the run saved without its series?)")
        with np.load(self.parts[0]) as first:
            self._names = [name for name in first.files if name != "h_true"]   # h_true: in the old series.npz

    @property
    def rows(self) -> int:
        """The rows the parts hold (before `every`)."""
        total = 0
        for path in self.parts:
            with np.load(path) as part:
                total += len(part["t"])
        return total

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self._names:
            raise KeyError(name)
        return np.concatenate([chunk[name] for chunk in self.chunks([name])])

    def __iter__(self):
        return iter(self._names)

    def __len__(self) -> int:
        return len(self._names)

    def chunks(self, names=None) -> Iterator[dict[str, np.ndarray]]:
        """The parts in order, each a dict of the series `names` (default: all), thinned by `every`."""
        start = 0
        for path in self.parts:
            with np.load(path) as part:
                chunk = {name: part[name] for name in (names or self._names)}
            rows = len(next(iter(chunk.values())))
            keep = slice((-start) % self.every, None, self.every)
            start += rows
            yield {name: array[keep] for name, array in chunk.items()}


def write_atomically(path: Path, text: str) -> None:
    """`text` into `path` whole or not at all: written to a temporary file beside it, then renamed over it (a full
    disk or an interrupt leaves the old file, or none, never a truncated one); an OSError is an OutputError that
    names the file."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise OutputError(f"could not write {path} ({err.strerror or err}); nothing of it was written") from None


class SeriesWriter:
    """Writes a run's series into `folder`, a chunk at a time: series/part-NNNNN.npz and, with `csv`, series.csv.
    `every` keeps the rows whose index in the run is a multiple of it, and the run's last row (`append(...,
    last=True)`). An OSError is an OutputError that names the file and says which parts are complete. With the
    run's `rows`, the first part's size tells whether the whole run fits on the disk: if not, OutputError then."""

    def __init__(self, folder: str | Path, parameter_names: tuple[str, ...], every: int = 1, csv: bool = True,
                 rows: int | None = None):
        self.folder, self.every, self.csv, self.rows = Path(folder), int(every), csv, rows
        self.parameter_names = parameter_names
        self.start = 0          # the run's index of the next row handed in
        self.parts = 0
        self._unkept = None     # the last row handed in, when `every` did not keep it (the run may end there)
        (self.folder / "series").mkdir(parents=True, exist_ok=True)
        _remove_previous(self.folder)

    def append(self, chunk: dict[str, np.ndarray], last: bool = False) -> None:
        rows = len(chunk["t"])
        keep = np.arange((-self.start) % self.every, rows, self.every)
        if last and rows and (keep.size == 0 or keep[-1] != rows - 1):
            keep = np.append(keep, rows - 1)
        self.start += rows
        if last and rows == 0 and self._unkept is not None:     # the run ended at the previous chunk's last row
            chunk, keep = self._unkept, np.array([0])
        if rows:
            self._unkept = None if keep.size and keep[-1] == rows - 1 else \
                {name: array[-1:] for name, array in chunk.items()}
        if keep.size:
            self._write({name: array[keep] for name, array in chunk.items()})

    def _write(self, chunk: dict[str, np.ndarray]) -> None:
        path = self.folder / "series" / f"part-{self.parts:05d}.npz"
        try:
            with open(path.with_suffix(".tmp"), "wb") as f:
                np.savez_compressed(f, **chunk)
            os.replace(path.with_suffix(".tmp"), path)
        except OSError as err:
            path.with_suffix(".tmp").unlink(missing_ok=True)
            raise OutputError(f"could not write {path} ({err.strerror or err}); parts 0..{self.parts - 1} in "
                              f"{path.parent} are complete") from None
        try:
            if self.csv:
                self._csv(chunk)
        except OSError as err:
            raise OutputError(f"could not write {self.folder / 'series.csv'} ({err.strerror or err}); parts "
                              f"0..{self.parts} in {path.parent} are complete, the CSV is not") from None
        self.parts += 1
        if self.parts == 1 and self.rows is not None:
            self._check_disk(path, len(chunk["t"]))

    def _check_disk(self, first: Path, kept: int) -> None:
        """Refuse (OutputError) a run whose parts and CSV, at the first part's bytes per row, exceed the free disk."""
        written = first.stat().st_size + ((self.folder / "series.csv").stat().st_size if self.csv else 0)
        remaining = written / kept * (self.rows / self.every - kept)
        free = shutil.disk_usage(self.folder).free
        if remaining > free:
            raise OutputError(f"{self.folder}: the run's series need about {remaining / 2**30:.1f} GiB more at "
                              f"{written / kept:.0f} bytes a row, and {free / 2**30:.1f} GiB are free: keep fewer "
                              f"rows (--every N), drop the CSV (--no-csv) or write elsewhere")

    def series(self) -> "FileSeries":
        return FileSeries(self.folder)

    def _csv(self, chunk: dict[str, np.ndarray]) -> None:
        columns = [array.reshape(len(array), -1) for array in chunk.values()]
        with open(self.folder / "series.csv", "a") as f:
            if self.parts == 0:
                f.write(",".join(self._headers(chunk)) + "\n")
            np.savetxt(f, np.hstack(columns), fmt="%.10g", delimiter=",")

    def _headers(self, chunk: dict[str, np.ndarray]) -> list[str]:
        headers = []
        for name, array in chunk.items():
            width = int(np.prod(array.shape[1:]))
            for j in range(width):
                label = name if array.ndim == 1 else \
                    f"{name}[{self.parameter_names[j] if name in _PER_PARAMETER else j}]"
                unit = PARAMETER_UNITS[j] if UNITS.get(name) == "parameter_units" else UNITS.get(name, "")
                headers.append(f"{label} [{unit}]")
        return headers


def _remove_previous(folder: Path) -> None:
    """A previous run's summary and series in `folder` removed: none may pass for the run written now."""
    for old in [*(folder / "series").glob("part-*"), folder / "series.npz", folder / "series.csv",
                folder / "summary.json"]:
        old.unlink(missing_ok=True)


@dataclass
class SimulationResult:
    """Time series (name -> array, first axis time: MemorySeries or FileSeries), their units, the summary and
    the run's inputs."""

    series: Mapping
    summary: dict
    scenario: dict
    h_true: np.ndarray
    parameter_names: tuple[str, ...]
    limits: dict = field(default_factory=dict)

    def save(self, out_dir: str | Path, series: bool = True, csv: bool = True, every: int = 1) -> Path:
        """Write summary.json (with the scenario and units) and, with `series`, the series (series/ parts and,
        with `csv`, series.csv; every every-th row and the last); series already streamed into `out_dir` are left
        as they are."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        streamed = isinstance(self.series, FileSeries) and self.series.folder.resolve() == out.resolve()
        if not series and not streamed:
            _remove_previous(out)
        if series and not streamed:
            writer = SeriesWriter(out, self.parameter_names, every, csv)
            chunks = self.series.chunks()
            chunk = next(chunks, None)
            while chunk is not None:          # one chunk ahead: the writer keeps the last row
                following = next(chunks, None)
                writer.append(chunk, last=following is None)
                chunk = following
        meta = {"summary": self.summary, "scenario": self.scenario, "h_true": self.h_true.tolist(),
                "parameter_units": dict(zip(self.parameter_names, PARAMETER_UNITS)),
                "parameter_names": list(self.parameter_names), "limits": self.limits, "units": UNITS}
        write_atomically(out / "summary.json", json.dumps(meta, indent=2, sort_keys=True) + "\n")
        return out

    @staticmethod
    def load(out_dir: str | Path, every: int = 1) -> "SimulationResult":
        """The result in `out_dir`, its series read from the parts on demand (every every-th row)."""
        out = Path(out_dir)
        try:
            meta = json.loads((out / "summary.json").read_text())
        except (OSError, ValueError) as err:
            raise OutputError(f"{out}: cannot read summary.json ({getattr(err, 'strerror', None) or err}); a run "
                              "that did not finish writes none") from None
        return SimulationResult(FileSeries(out, every), meta["summary"], meta["scenario"], np.array(meta["h_true"]),
                                tuple(meta["parameter_names"]), meta.get("limits", {}))
