"""The independent oracle of the estimator's encoder window (codegen/estimation.py `window_sample`): the joint angle
and rate at the centre of a window of encoder readings, knowing the accelerations commanded between them.

Derived another way than codegen/layout.py `rate_window` (closed-form weights): the commanded accelerations' part of
each reading is found by running the double integrator step by step from the centre (forwards and backwards, with
zero angle and rate there), and the parabola through what is left is fitted by numpy's least squares."""

from __future__ import annotations

import numpy as np


def commanded_part(commands: np.ndarray, dt: float) -> np.ndarray:
    """(W, n): the angle each sample of the window would have from the commands alone, with the centre at angle 0
    and rate 0. commands (W - 1, n): commands[i] held from sample i to sample i + 1."""
    steps, n = commands.shape
    half = steps // 2
    out = np.zeros((steps + 1, n))
    angle, rate = np.zeros(n), np.zeros(n)
    for i in range(half, steps):                  # forwards: exact for an acceleration held over dt
        angle = angle + dt * rate + 0.5 * dt * dt * commands[i]
        rate = rate + dt * commands[i]
        out[i + 1] = angle
    angle, rate = np.zeros(n), np.zeros(n)
    for i in range(half - 1, -1, -1):             # backwards from the centre
        rate = rate - dt * commands[i]
        angle = angle - dt * rate - 0.5 * dt * dt * commands[i]
        out[i] = angle
    return out


def window_fit(angles: np.ndarray, commands: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(angle, rate) at the centre of the window: the least-squares parabola through the readings (W, n) less the
    commanded part."""
    steps = len(angles)
    tau = (np.arange(steps) - steps // 2) * dt
    design = np.column_stack([np.ones(steps), tau, tau * tau])
    coefficients, *_ = np.linalg.lstsq(design, angles - commanded_part(commands, dt), rcond=None)
    return coefficients[0], coefficients[1]


def window_sample(samples: list, commands: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(qb, theta, nu) of the rows for a window of samples (each with .qb, .theta, .nu): the centre sample's qb and
    base velocities, the fitted joint angles and rates."""
    centre = samples[len(samples) // 2]
    angle, rate = window_fit(np.array([s.theta for s in samples]), np.asarray(commands), dt)
    return np.array(centre.qb), angle, np.concatenate([centre.nu[0:6], rate])
