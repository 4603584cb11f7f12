"""Checks before a run starts, so that a long run does not fail at its end: the output folder, the memory the
logs will take, and the control step dt against the sampled closed loop's stability.

- Output (`check_output`): --out must be a folder that can be created and written (not an existing file).
- Memory (`check_memory`): a run kept in memory preallocates its logs (runtime/recording.py RawLog), one row per
  step; a run streamed to --out holds one chunk of them and the summary's quantile columns (STREAMED_BYTES a
  step). A run that would take more than MEMORY_SHARE of the memory available now is refused, naming the steps.
  (Its disk is checked once the first chunk is written, from that chunk's size: runtime/results.py.)
- Sampling (`check_sampling`): the commands are held over dt (zero-order hold), and both tasks make an error a
  double integrator under PD feedback, e'' = -k_1 e' - k_2 e, held over dt: the map [e, e']_{k+1} = A [e, e']_k,
  A = [[1 - k_2 dt^2/2, dt - k_1 dt^2/2], [-k_2 dt, 1 - k_1 dt]]. The joint task (Eq. 30): k_1 = k_theta1,
  k_2 = k_theta2. The attitude task (Eq. 20, 28), per axis for a small angle phi (delta_eps = phi/2, the base
  accelerating at deta_ref): w_ref = K_o1 phi/2, deta_ref = K_o1 dphi/dt / 2 + K_o2 (w_ref - w), so k_1 = K_o1/2 +
  K_o2 and k_2 = K_o1 K_o2 / 2 (the slow Lambda_1 term left out). A spectral radius of 1 or more diverges: refused,
  with the largest stable dt. Measured on the paper's gains (largest stable dt 0.16 s by this rule): 60 s runs at
  dt = 0.15 s held, at 0.18 s and above diverged. A loop fast against the sampling (its natural rate x dt above
  SAMPLING_WARN) behaves unlike its continuous design: warned (InputWarning).
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np

from spacecl.runtime.scenario import MAX_STEPS, Scenario
from spacecl.errors import InputWarning, ScenarioError

MEMORY_SHARE = 0.5      # of MemAvailable that one run's logs and result may take
RESULT_FACTOR = 3.0     # the result's series, the CSV's stacked columns and the logs, against the logs alone
STREAMED_BYTES = 16     # a streamed run's memory per step: the attitude and controller-time columns of the summary
SAMPLING_WARN = 0.5     # rate x dt above which the sampled loop is warned about
DT_MARGIN = 0.9         # dt may be at most this share of the largest dt at which the sampled loops are stable: the
                        # margin for what this model of the loops leaves out (the paper's gains, limit 0.16 s, 200 s
                        # runs noise-free and nominal: 0.153 s held, 0.156 s diverged at 189 s and 24 s, 0.1599 s
                        # at 12 s)


def check_output(out: Path) -> None:
    """Refuse (ScenarioError) an --out that is an existing file or cannot be created and written."""
    out = Path(out)
    try:
        if out.exists() and not out.is_dir():
            raise ScenarioError(f"--out {out}: is an existing file, not a folder")
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".spacecl-write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise ScenarioError(f"--out {out}: cannot write there ({err.strerror or err})") from None


LOCK_NAME = ".spacecl-run.lock"    # in an output folder: held (POSIX flock) by the command writing there


def lock_output(out: Path):
    """Take the output folder's lock for the calling command (POSIX flock on out/LOCK_NAME, released when the
    returned file is closed, or the process ends: a crashed run leaves nothing locked); ScenarioError when another
    process holds it (a second run into a folder a run is writing). None where flock is not available."""
    try:
        import fcntl
    except ImportError:
        return None
    handle = open(Path(out) / LOCK_NAME, "w")
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.close()
        raise ScenarioError(f"--out {out}: another spacecl run is writing there (it holds {LOCK_NAME}); wait for "
                            "it to end or name another folder") from None
    return handle


def log_bytes_per_step(n: int, torque: bool = False) -> int:
    """Bytes one step adds to the preallocated logs (the largest identification rows: the momentum form's; with
    `torque`, the torque drive's two torques)."""
    from spacecl.runtime.recording import RawLog
    log = RawLog(1, n, (6, 13), torque)
    return sum(a.nbytes for a in vars(log).values() if isinstance(a, np.ndarray) and a.base is None) + \
        log.A.base.nbytes


def check_memory(scenario: Scenario, n: int, available: int | None = None, streamed: bool = False) -> None:
    """Refuse a run whose logs and result would not fit in MEMORY_SHARE of the available memory."""
    available = _available_memory() if available is None else available
    if available is None:
        return
    need = (STREAMED_BYTES if streamed else RESULT_FACTOR * log_bytes_per_step(n, scenario.drive == "torque")) * (scenario.steps + 1)
    if need > MEMORY_SHARE * available:
        raise ScenarioError(
            f"duration = {scenario.duration:g} s at dt = {scenario.dt:g} s is {scenario.steps:,} steps, whose logs and "
            f"result need about {need / 2**30:.1f} GiB; {available / 2**30:.1f} GiB are available (at most "
            f"{MEMORY_SHARE:.0%} of it is used): shorten the run or raise dt")


def _loops(scenario: Scenario) -> dict[str, tuple[float, float]]:
    """The PD gains (k_1, k_2) of each sampled loop of the module docstring."""
    c = scenario.controller
    loops = {"attitude (k_o1, k_o2)": (c.k_o1 / 2 + c.k_o2, c.k_o1 * c.k_o2 / 2)}
    if c.joint_feedback:
        loops["joint task (k_theta1, k_theta2)"] = (c.k_theta1, c.k_theta2)
    return loops


def sampled_radius(scenario: Scenario, dt: float | None = None) -> dict[str, float]:
    """Spectral radius of each sampled loop of the module docstring at the scenario's gains and dt."""
    dt = scenario.dt if dt is None else dt
    radius = {}
    for name, (k1, k2) in _loops(scenario).items():
        A = np.array([[1 - k2 * dt * dt / 2, dt - k1 * dt * dt / 2], [-k2 * dt, 1 - k1 * dt]])
        radius[name] = float(max(abs(np.linalg.eigvals(A))))
    return radius


def check_sampling(scenario: Scenario) -> None:
    """Refuse a dt beyond DT_MARGIN of the largest dt at which the sampled loops are stable (naming the loop, its
    spectral radius and the bound); warn if a loop is fast against the sampling."""
    # a sampled PD loop is stable on an interval of dt: dt is within DT_MARGIN of its end when dt / DT_MARGIN is in it
    beyond = sampled_radius(scenario, scenario.dt / DT_MARGIN)
    if max(beyond.values()) >= 1.0:
        radius, limit = sampled_radius(scenario), _largest_stable_dt(scenario)
        name = max(beyond, key=beyond.get)
        raise ScenarioError(f"dt = {scenario.dt:g} s: the sampled {name} loop diverges or nearly so (spectral "
                            f"radius {radius[name]:.3g}, stable below {limit:.3g} s); with these gains dt must stay "
                            f"below {DT_MARGIN:g} x {limit:.3g} = {DT_MARGIN * limit:.3g} s")
    rates = {name: _fastest_root(k1, k2) for name, (k1, k2) in _loops(scenario).items()}
    name, rate = max(rates.items(), key=lambda item: item[1])
    if rate * scenario.dt > SAMPLING_WARN:
        warnings.warn(InputWarning(f"dt = {scenario.dt:g} s: the {name} loop's rate {rate:.3g} 1/s is fast against "
                                   f"the sampling (rate x dt = {rate * scenario.dt:.2f} > {SAMPLING_WARN}): the "
                                   f"sampled loop behaves unlike its continuous design"), stacklevel=2)


def check_every(every) -> None:
    """Refuse (ScenarioError) a row stride that is not a whole number from 1 to MAX_STEPS (one beyond the run's
    steps keeps its first and last rows)."""
    if not (isinstance(every, int) and 1 <= every <= MAX_STEPS):
        raise ScenarioError(f"--every {every}: keep every N-th step, N a whole number from 1 to {MAX_STEPS:.0e}")


def check_run(scenario: Scenario, n: int, out: Path | None = None, every: int = 1) -> None:
    """Everything a run needs that can be checked before its first step (sampling, memory; with `out`, a run
    streamed there: the folder and the row stride `every`)."""
    check_sampling(scenario)
    check_memory(scenario, n, streamed=out is not None)
    if out is not None:
        check_every(every)
        check_output(out)


def _fastest_root(k1: float, k2: float) -> float:
    """The largest |root| of s^2 + k1 s + k2 (the continuous loop's fastest rate)."""
    return float(max(abs(np.roots([1.0, k1, k2]))))


def _largest_stable_dt(scenario: Scenario) -> float:
    """The largest dt at which every sampled loop is stable (bracketed by doubling from the scenario's, then
    bisection; inf when every dt up to 1e3 s is)."""
    def stable(dt):
        return max(sampled_radius(scenario, dt).values()) < 1.0
    lo, hi = 0.0, scenario.dt
    while stable(hi):
        lo, hi = hi, 2.0 * hi
        if hi > 1e3:
            return math.inf
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if stable(mid) else (lo, mid)
    return lo


def _available_memory() -> int | None:
    """MemAvailable of /proc/meminfo in bytes (None where there is none)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None
