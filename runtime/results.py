"""A run's result and its files: named time series with units, the summary, save and load.

Layout of a result folder:
- `summary.json`: the summary, the scenario, h*, the units of every series;
- `series/part-NNNNN.parquet`: the time series in row chunks, one column per entry (`theta[2]`, `h[inv_mass]`; a
  scalar series is one column of its own name), float64, the unit of each column in its field's metadata
  (`unit`), the series' shapes in the schema's (`spacecl.series`). Each part is written under a hidden name and
  renamed, so it is complete the moment it appears, and a run that is killed leaves complete parts only;
- `series.csv` (with `--csv`): the same rows, one column per entry, `name [unit]` headers.

The folder series/ is one table to any Parquet reader: `pandas.read_parquet(DIR / "series")`,
`polars.read_parquet(DIR / "series/*.parquet")`, DuckDB's `read_parquet('DIR/series/*.parquet')`. Within the
project, `SimulationResult.load(DIR).series[name]` gives a series as one array (first axis time), read from the
parts when asked for (`FileSeries`). A run with `--out` streams its chunks into the folder as it goes
(runtime/simulation.py), so its memory does not grow with its duration. Folders written as NPZ parts
(`series/part-NNNNN.npz`) or as one `series.npz` are still read.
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
import pyarrow as pa
import pyarrow.parquet as pq

from spacecl.codegen.spec import PARAMETER_UNITS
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
# zstd without dictionaries: a chunk of the paper run (142 columns, 20,001 rows) in 0.05 s and 16 MB, the size of
# the zlib NPZ (0.61 s); snappy 0.03 s and 17 MB; none 0.02 s and 23 MB (benchmarks/bench_results.py)
COMPRESSION = "zstd"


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
        self.parts = sorted((self.folder / "series").glob("part-*.parquet"))
        self._npz = not self.parts
        if self._npz:       # a folder written as NPZ parts, or as one series.npz before them
            self.parts = sorted((self.folder / "series").glob("part-*.npz"))
            if not self.parts and (self.folder / "series.npz").is_file():
                self.parts = [self.folder / "series.npz"]
        if not self.parts:
            raise OutputError(f"{self.folder}: no series/part-*.parquet (was the run saved without its series?)")
        self._shapes = self._read_shapes(self.parts[0])

    def _read_shapes(self, path: Path) -> dict[str, tuple[list[str], tuple[int, ...]]]:
        """name -> (its columns, the shape of one row) from the first part; an OutputError names a part that is
        not one of a result folder."""
        try:
            if self._npz:
                with np.load(path) as first:      # h_true: in the old series.npz
                    return {name: ([name], first[name].shape[1:]) for name in first.files if name != "h_true"}
            meta = json.loads(pq.read_schema(path).metadata[SCHEMA_KEY])
        except (OSError, ValueError, KeyError, TypeError, pa.ArrowException) as err:
            raise OutputError(f"{path}: not a part of a spacecl result ({err})") from None
        return {name: (entry["columns"], tuple(entry["shape"])) for name, entry in meta.items()}

    @property
    def rows(self) -> int:
        """The rows the parts hold (before `every`)."""
        if not self._npz:
            return sum(pq.ParquetFile(path).metadata.num_rows for path in self.parts)
        total = 0
        for path in self.parts:
            with np.load(path) as part:
                total += len(part["t"])
        return total

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self._shapes:
            raise KeyError(name)
        return np.concatenate([chunk[name] for chunk in self.chunks([name])])

    def __iter__(self):
        return iter(self._shapes)

    def __len__(self) -> int:
        return len(self._shapes)

    def chunks(self, names=None) -> Iterator[dict[str, np.ndarray]]:
        """The parts in order, each a dict of the series `names` (default: all), thinned by `every`."""
        start = 0
        for path in self.parts:
            chunk = self._read_part(path, list(names or self._shapes))
            rows = len(next(iter(chunk.values())))
            keep = slice((-start) % self.every, None, self.every)
            start += rows
            yield {name: array[keep] for name, array in chunk.items()}

    def _read_part(self, path: Path, names: list[str]) -> dict[str, np.ndarray]:
        if self._npz:
            with np.load(path) as part:
                return {name: part[name] for name in names}
        table = pq.read_table(path, columns=[column for name in names for column in self._shapes[name][0]])
        chunk = {}
        for name in names:
            columns, shape = self._shapes[name]
            values = [table.column(column).to_numpy() for column in columns]
            chunk[name] = values[0] if not shape else np.stack(values, axis=1).reshape(-1, *shape)
        return chunk


SCHEMA_KEY = b"spacecl.series"     # a part's schema metadata: {name: {"columns": [...], "shape": [...]}}


def series_table(chunk: dict[str, np.ndarray], parameter_names: tuple[str, ...]) -> pa.Table:
    """A chunk of series as one Arrow table: a column per entry (float64), its unit in the field's metadata, the
    series' shapes in the schema's."""
    fields, columns, shapes = [], [], {}
    for name, array in chunk.items():
        width = int(np.prod(array.shape[1:]))
        flat = np.ascontiguousarray(array.reshape(len(array), width).T, dtype=np.float64)   # one entry a row
        labels = _labels(name, array, parameter_names)
        shapes[name] = {"columns": labels, "shape": list(array.shape[1:])}
        for j, label in enumerate(labels):
            fields.append(pa.field(label, pa.float64(), metadata={"unit": _unit(name, j)}))
            columns.append(flat[j])
    schema = pa.schema(fields, metadata={SCHEMA_KEY: json.dumps(shapes)})
    return pa.Table.from_arrays(columns, schema=schema)


def _labels(name: str, array: np.ndarray, parameter_names: tuple[str, ...]) -> list[str]:
    """The column names of a series: its name, or `name[entry]` (h's entries by parameter name)."""
    if array.ndim == 1:
        return [name]
    width = int(np.prod(array.shape[1:]))
    return [f"{name}[{parameter_names[j] if name in _PER_PARAMETER else j}]" for j in range(width)]


def _unit(name: str, j: int) -> str:
    return PARAMETER_UNITS[j] if UNITS.get(name) == "parameter_units" else UNITS.get(name, "")


def write_atomically(path: Path, text: str) -> None:
    """`text` into `path` whole or not at all: written to a temporary file beside it, then renamed over it (a full
    disk or an interrupt leaves the old file, or none, never a truncated one); an OSError is an OutputError that
    names the file."""
    replace_atomically(path, lambda tmp: tmp.write_text(text), "nothing of it was written")


def replace_atomically(path: Path, write, lost: str) -> None:
    """`write(tmp)` into a hidden temporary file beside `path` (Parquet readers of a folder skip it), then renamed
    over `path`; an OSError removes the temporary file and is an OutputError naming `path`, then `lost` (what
    the failure leaves)."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise OutputError(f"could not write {path} ({err.strerror or err}); {lost}") from None


class SeriesWriter:
    """Writes a run's series into `folder`, a chunk at a time: series/part-NNNNN.parquet and, with `csv`, series.csv.
    `every` keeps the rows whose index in the run is a multiple of it, and the run's last row (`append(...,
    last=True)`). An OSError is an OutputError that names the file and says which parts are complete. With the
    run's `rows`, the first part's size tells whether the whole run fits on the disk: if not, OutputError then."""

    def __init__(self, folder: str | Path, parameter_names: tuple[str, ...], every: int = 1, csv: bool = False,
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
        path = self.folder / "series" / f"part-{self.parts:05d}.parquet"
        table = series_table(chunk, self.parameter_names)
        done = f"parts 0..{self.parts - 1} in {path.parent} are complete" if self.parts else "no part is complete"
        replace_atomically(path, lambda tmp: pq.write_table(table, tmp, compression=COMPRESSION,
                                                            use_dictionary=False), done)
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
                              f"rows (--every N), write no CSV (no --csv) or write elsewhere")

    def series(self) -> "FileSeries":
        return FileSeries(self.folder)

    def _csv(self, chunk: dict[str, np.ndarray]) -> None:
        columns = [array.reshape(len(array), -1) for array in chunk.values()]
        with open(self.folder / "series.csv", "a") as f:
            if self.parts == 0:
                f.write(",".join(self._headers(chunk)) + "\n")
            np.savetxt(f, np.hstack(columns), fmt="%.10g", delimiter=",")

    def _headers(self, chunk: dict[str, np.ndarray]) -> list[str]:
        return [f"{label} [{_unit(name, j)}]" for name, array in chunk.items()
                for j, label in enumerate(_labels(name, array, self.parameter_names))]


def _remove_previous(folder: Path) -> None:
    """A previous run's summary and series in `folder` removed: none may pass for the run written now."""
    for old in [*(folder / "series").glob("part-*"), *(folder / "series").glob(".part-*"), folder / "series.npz",
                folder / "series.csv",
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

    def save(self, out_dir: str | Path, series: bool = True, csv: bool = False, every: int = 1) -> Path:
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
