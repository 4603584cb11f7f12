"""Screening a sample before the steps use it, and the faults a simulation injects, on CasADi SX: pure functions
that the stepwise loop and the C loop (embedded/loop.c) both run.

    sample_screen(t, sample, present, last_t, last_sample, has_last, screen_p) -> (reason)

is the verdict on one sample (qb, theta, nu) of time t against the last accepted one: -1 usable, else the index
in REJECTION_REASONS (codegen/layout.py) of the first reason that holds, in this order:
- dropout: no sample arrived (`present` 0);
- non_finite: a NaN, an infinity or a channel beyond max_reading (a comparison with NaN is false, so every test
  is written to fail on NaN);
- quaternion: |norm(q) - 1| > quaternion_tol (a zero quaternion included);
- stale: a time stamp not newer than the last accepted sample's, or, with noisy sensors (which never repeat a
  reading), the very same joint readings again: a frozen sensor.
The outlier test is the estimator's (codegen/estimation.py).

    sensor_fault(t, sample, previous_t, previous, has_previous, fault, fault_p) -> (t_out, sample_out)
    actuator_faults(t, command, dtheta, fault_p) -> (applied)

inject the scenario's `[faults]` (FAULT_CODES): a dropout or a NaN sample is all NaN; a stale sample repeats the
previous sample produced and its time stamp (when there is one; otherwise the sample is unchanged); an outlier
adds outlier_size to every channel, the quaternion turned by it about the base x axis. The actuators saturate
the commanded accelerations at accel_limit and hold a locked joint's rate at 0 from lock_time on (its
acceleration -dtheta / dt over the step).
"""

from __future__ import annotations

import casadi as ca

from spacecl.codegen.layout import FAULT_CODES, FAULT_PARAMETERS, REJECTION_REASONS, SCREEN_PARAMETERS, dimensions
from spacecl.codegen.measurement import quaternion_product

SCREEN_INPUTS = ("t", "sample", "present", "last_t", "last_sample", "has_last", "screen_p")
SCREEN_OUTPUTS = ("reason",)
FAULT_INPUTS = ("t", "sample", "previous_t", "previous", "has_previous", "fault", "fault_p")
FAULT_OUTPUTS = ("t_out", "sample_out")
ACTUATOR_INPUTS = ("t", "command", "dtheta", "fault_p")
ACTUATOR_OUTPUTS = ("applied",)
_DEFAULTS = {f.name: f.default for f in SCREEN_PARAMETERS.fields}


def _all(conditions) -> ca.SX:
    out = conditions[0]
    for c in conditions[1:]:
        out = ca.logic_and(out, c)
    return out


def sample_screen(name: str, n: int) -> ca.Function:
    """The Function `name` of the module docstring."""
    dims, width = dimensions(n), 13 + 2 * n
    t, last_t = ca.SX.sym("t"), ca.SX.sym("last_t")
    sample, last = ca.SX.sym("sample", width), ca.SX.sym("last_sample", width)
    present, has_last = ca.SX.sym("present"), ca.SX.sym("has_last")
    p = ca.SX.sym("screen_p", SCREEN_PARAMETERS.size(dims))
    P = {k: p[v] for k, v in SCREEN_PARAMETERS.slices(dims).items()}
    finite = _all([ca.fabs(sample[i]) <= P["max_reading"] for i in range(width)] + [ca.fabs(t) <= P["max_reading"]])
    quat = sample[3:7]
    unit = ca.fabs(ca.sqrt(ca.dot(quat, quat)) - 1.0) <= P["quaternion_tol"]
    frozen = _all([sample[i] == last[i] for i in range(7, width)])
    newer = t > last_t
    stale = ca.logic_and(has_last > 0, ca.logic_or(ca.logic_not(newer), ca.logic_and(P["noisy"] > 0, frozen)))
    code = {reason: float(j) for j, reason in enumerate(REJECTION_REASONS)}
    reason = ca.if_else(ca.logic_not(present > 0), code["dropout"],
                        ca.if_else(ca.logic_not(finite), code["non_finite"],
                                   ca.if_else(ca.logic_not(unit), code["quaternion"],
                                              ca.if_else(stale, code["stale"], -1.0))))
    return ca.Function(name, [t, sample, present, last_t, last, has_last, p], [reason], list(SCREEN_INPUTS),
                       list(SCREEN_OUTPUTS), {"cse": True})


def sensor_fault(name: str, n: int) -> ca.Function:
    """The Function `name` of the module docstring."""
    dims, width = dimensions(n), 13 + 2 * n
    t, previous_t = ca.SX.sym("t"), ca.SX.sym("previous_t")
    sample, previous = ca.SX.sym("sample", width), ca.SX.sym("previous", width)
    has_previous, fault = ca.SX.sym("has_previous"), ca.SX.sym("fault")
    p = ca.SX.sym("fault_p", FAULT_PARAMETERS.size(dims))
    size = p[FAULT_PARAMETERS.slices(dims)["outlier_size"]]
    turned = quaternion_product(sample[3:7], ca.vertcat(1.0, 0.5 * size, 0.0, 0.0))
    outlier = ca.vertcat(sample[0:3] + size, turned / ca.sqrt(ca.dot(turned, turned)), sample[7:] + size)
    code = {fault_name: float(j) for j, fault_name in enumerate(FAULT_CODES)}
    nan = ca.SX.nan(width, 1)
    stale = ca.logic_and(fault == code["stale"], has_previous > 0)
    out = ca.if_else(ca.logic_or(fault == code["dropout"], fault == code["nan"]), nan,
                     ca.if_else(stale, previous, ca.if_else(fault == code["outlier"], outlier, sample)))
    return ca.Function(name, [t, sample, previous_t, previous, has_previous, fault, p],
                       [ca.if_else(stale, previous_t, t), out], list(FAULT_INPUTS), list(FAULT_OUTPUTS), {"cse": True})


def actuator_faults(name: str, n: int) -> ca.Function:
    """The Function `name` of the module docstring."""
    dims = dimensions(n)
    t, command, dtheta = ca.SX.sym("t"), ca.SX.sym("command", n), ca.SX.sym("dtheta", n)
    p = ca.SX.sym("fault_p", FAULT_PARAMETERS.size(dims))
    P = {k: p[v] for k, v in FAULT_PARAMETERS.slices(dims).items()}
    limit, dt = P["accel_limit"], P["dt"]
    saturated = ca.if_else(command > limit, limit, ca.if_else(command < -limit, -limit, command))   # NaN stays NaN
    locked = ca.logic_and(P["lock"] > 0, t >= P["lock_time"] - 0.5 * dt)
    applied = ca.if_else(locked, -dtheta / dt, saturated, True)
    return ca.Function(name, [t, command, dtheta, p], [applied], list(ACTUATOR_INPUTS), list(ACTUATOR_OUTPUTS),
                       {"cse": True})


def step_guard(name: str, n: int, state_size: int, p_size: int, initial_state) -> ca.Function:
    """The guard a step runs on its own inputs, SX: (state, qb, theta, nu, usable, p) -> (state, usable,
    state_reset, input_fault). A state with an entry that is not finite or beyond max_reading is replaced by
    `initial_state(p)` (the step starts over, state_reset 1); a sample marked usable whose readings fail the
    screen's non_finite or quaternion test (at SCREEN_PARAMETERS' defaults) is not used (input_fault 1). So a
    caller that skips sample_screen, or a state corrupted in memory, cannot poison the step."""
    state, p = ca.SX.sym("state", state_size), ca.SX.sym("p", p_size)
    qb, theta, nu, usable = ca.SX.sym("qb", 7), ca.SX.sym("theta", n), ca.SX.sym("nu", 6 + n), ca.SX.sym("usable")
    finite = _all([ca.fabs(state[i]) <= _DEFAULTS["max_reading"] for i in range(state_size)])
    used, input_fault = _readings(qb, theta, nu, usable)
    return ca.Function(name, [state, qb, theta, nu, usable, p],
                       [ca.if_else(finite, state, initial_state(p)), used, ca.logic_not(finite), input_fault],
                       ["state", "qb", "theta", "nu", "usable", "p"],
                       ["state_used", "usable_used", "state_reset", "input_fault"], {"cse": True})


def sample_guard(name: str, n: int) -> ca.Function:
    """step_guard's sample check alone, SX: (qb, theta, nu, usable) -> (usable, input_fault), for the concurrent
    step (whose history stack it runs in place: a reset would copy it every step)."""
    qb, theta, nu, usable = ca.SX.sym("qb", 7), ca.SX.sym("theta", n), ca.SX.sym("nu", 6 + n), ca.SX.sym("usable")
    return ca.Function(name, [qb, theta, nu, usable], list(_readings(qb, theta, nu, usable)),
                       ["qb", "theta", "nu", "usable"], ["usable_used", "input_fault"], {"cse": True})


def _readings(qb, theta, nu, usable) -> tuple[ca.SX, ca.SX]:
    """(usable and the sample readable, usable but not): the screen's non_finite and quaternion tests at
    SCREEN_PARAMETERS' defaults."""
    sample = ca.vertcat(qb, theta, nu)
    readable = _all([ca.fabs(sample[i]) <= _DEFAULTS["max_reading"] for i in range(sample.numel())])
    unit = ca.fabs(ca.sqrt(ca.dot(qb[3:7], qb[3:7])) - 1.0) <= _DEFAULTS["quaternion_tol"]
    good = ca.logic_and(readable, unit)
    return ca.logic_and(usable > 0, good), ca.logic_and(usable > 0, ca.logic_not(good))
