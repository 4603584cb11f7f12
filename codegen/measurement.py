"""The sensors' measurement model on CasADi SX: one sample of what the spacecraft measures, from the true state
and the sample's errors, as one pure function that the Python runtime and the C loop both run.

    sensor_sample(qb, theta, nu, sensor_errors, encoder, sensor_p) -> (sample, encoder_next)

with the vectors of codegen/layout.py (SENSOR_ERRORS, SENSOR_PARAMETERS). The errors are drawn outside (their
statistics, the gyro bias and the Gauss-Markov velocity error are runtime/sensors.py's); `encoder` is the
previous encoder reading (differenced rates) and `encoder_next` this sample's. The sample (qb, theta, nu) is:
- r0,m = r0 + dr0; theta_m = theta + dtheta; v_b,m = v_b + dv_b;
- star tracker: q_m = q (x) (1, dphi/2), normalized; the gyro measures omega_m = R0^T w_b + b_g + n_g in the base
  frame and the runtime reports w_b,m = R0,m omega_m (with attitude_noise = 0: q_m = q, w_b,m = w_b + R0 (b_g + n_g));
- joint rates: the tachometers' dtheta + n_r, or differenced encoders (theta_m - encoder) / dt.
"""

from __future__ import annotations

import casadi as ca

from spacecl.codegen.layout import SENSOR_ERRORS, SENSOR_PARAMETERS, dimensions
from spacecl.codegen.spatial import quaternion_to_rotation

INPUTS = ("qb", "theta", "nu", "sensor_errors", "encoder", "sensor_p")
OUTPUTS = ("sample", "encoder_next")


def quaternion_product(p: ca.SX, q: ca.SX) -> ca.SX:
    """p (x) q for scalar-first quaternions."""
    return ca.vertcat(p[0] * q[0] - ca.dot(p[1:4], q[1:4]),
                      p[0] * q[1:4] + q[0] * p[1:4] + ca.cross(p[1:4], q[1:4]))


def sensor_sample(name: str, n: int) -> ca.Function:
    """The Function `name` of the module docstring."""
    dims = dimensions(n)
    qb, theta, nu = ca.SX.sym("qb", 7), ca.SX.sym("theta", n), ca.SX.sym("nu", 6 + n)
    errors, encoder = ca.SX.sym("sensor_errors", SENSOR_ERRORS.size(dims)), ca.SX.sym("encoder", n)
    p = ca.SX.sym("sensor_p", SENSOR_PARAMETERS.size(dims))
    E = {k: errors[v] for k, v in SENSOR_ERRORS.slices(dims).items()}
    P = {k: p[v] for k, v in SENSOR_PARAMETERS.slices(dims).items()}
    quat, w_b = qb[3:7], nu[3:6]
    R = quaternion_to_rotation(quat[0], quat[1:4])
    turned = quaternion_product(quat, ca.vertcat(1, 0.5 * E["attitude"]))
    quat_m = turned / ca.sqrt(ca.dot(turned, turned))
    w_turned = ca.mtimes(quaternion_to_rotation(quat_m[0], quat_m[1:4]), ca.mtimes(R.T, w_b) + E["gyro"])
    attitude = P["attitude_noise"] > 0
    theta_m = theta + E["encoder"]
    rates = ca.if_else(P["differenced"] > 0, (theta_m - encoder) / P["dt"], nu[6:] + E["joint_rate"])
    sample = ca.vertcat(qb[0:3] + E["base_position"], ca.if_else(attitude, quat_m, quat), theta_m,
                        nu[0:3] + E["base_velocity"], ca.if_else(attitude, w_turned, w_b + ca.mtimes(R, E["gyro"])),
                        rates)
    return ca.Function(name, [qb, theta, nu, errors, encoder, p], [sample, theta_m], list(INPUTS), list(OUTPUTS),
                       {"cse": True})
