"""The vectors the generated steps take and return, described field by field (no CasADi here).

A step keeps its state, gains and diagnostics in flat real vectors so that a C caller needs nothing but
arrays; a `Layout` names each field, its size (a number, or a dimension: "n" for one entry per joint), unit, default
and meaning, and gives the offsets. The manifest carries every layout (runtime and C users lay the vectors
out from it), and the scenario's defaults for these gains are the ones written here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Field:
    name: str
    size: int | str                 # an int, or a dimension's name ("n": one entry per joint)
    unit: str
    default: float | None           # None: from the model or the run (`doc` says which)
    doc: str

    def length(self, dims: dict[str, int]) -> int:
        return dims[self.size] if isinstance(self.size, str) else self.size


@dataclass(frozen=True)
class Layout:
    fields: tuple[Field, ...]

    def size(self, dims: dict[str, int]) -> int:
        return sum(f.length(dims) for f in self.fields)

    def slices(self, dims: dict[str, int]) -> dict[str, slice]:
        """Field name -> its slice of the vector, for the dimensions `dims` (name -> size)."""
        out, offset = {}, 0
        for f in self.fields:
            out[f.name] = slice(offset, offset + f.length(dims))
            offset += f.length(dims)
        return out

    def default(self, name: str) -> float:
        """The default of a scalar field (what the scenario defaults to)."""
        value = next(f.default for f in self.fields if f.name == name)
        if value is None:
            raise KeyError(f"{name}: no fixed default (it comes from the model or the run)")
        return value

    def describe(self, dims: dict[str, int]) -> list[dict]:
        """The manifest's entry: name, offset, size, unit, default, doc of every field."""
        slices = self.slices(dims)
        return [{"name": f.name, "offset": slices[f.name].start, "size": f.length(dims), "unit": f.unit,
                 "default": f.default, "doc": f.doc} for f in self.fields]


# s: a joint measured beyond its position limit is brought back at (excess / RETURN_TIME), not within one step.
# Measured on encoders (sigma 3e-5 rad) a joint riding its limit is "beyond" every other sample; a one-step
# return then demands ~0.6 rad/s^2 jerks that the attitude task has to absorb (the base took 0.3 deg).
RETURN_TIME = 1.0


COM_SCALE_FLOOR = 1e-3  # m: the CoM entries' scale is |a|, at least this (a CoM at the joint is measured against 1 mm)
DRIVE_CONFIDENCE = 1.0  # the torque drive's model is the estimate once every h_sigma is within this share of its scale
                        # (1: an estimate not known to its own size, 1/m = 3.1 +- 13, is not used; 0.1 and 0.3 also
                        # kept the Kinova from diverging but slowed the UR5's and the Panda's own runs to 1 %: 33.5 ->
                        # 37.5 s and 9.6 -> 13.4 s at 0.1, where 1 leaves them to the bit)

FOURIER_TERMS = 5      # harmonics k = 1..K of the joint reference's Fourier series (base frequency 2 pi / period)


def dimensions(n: int) -> dict[str, int]:
    """The sizes the layouts name: joints n, measurement errors ne = 12 + 2n, unknowns x = 13 of the reduced form
    (hr and L_c), xp = 13 * 14 / 2 (a symmetric 13x13 packed: its upper triangle column by column, (0,0), (0,1),
    (1,1), (0,2), ...), nv = 6 + n velocities, the estimator's encoder window (wt, wu, wq, wv: below) and nf =
    FOURIER_TERMS n coefficients of the joint reference's Fourier series (joint-major: joint i's k-th at i K + k)."""
    return {"n": n, "nf": FOURIER_TERMS * n, "ne": 12 + 2 * n, "x": 13, "xp": 91, "nv": 6 + n, "wt": (RATE_WINDOW - 1) * n,
            "wu": (RATE_WINDOW - 2) * n, "wq": RATE_HALF * 7, "wv": RATE_HALF * (6 + n)}


def vector(entries: list[dict], values: dict) -> np.ndarray:
    """A step's vector from its manifest description (`Layout.describe`): each field from `values`, else its
    default; a field with neither raises KeyError naming it."""
    out = np.empty(sum(e["size"] for e in entries))
    for e in entries:
        value = values.get(e["name"], e["default"])
        if value is None:
            raise KeyError(f"{e['name']} ({e['doc']}): no default, a value is needed")
        out[e["offset"]:e["offset"] + e["size"]] = value
    return out


def field_slices(entries: list[dict]) -> dict[str, slice]:
    """Field name -> slice of a step's vector, from its manifest description (`Layout.describe`)."""
    return {e["name"]: slice(e["offset"], e["offset"] + e["size"]) for e in entries}


UNBOUNDED_POSITION = 1e30   # rad: the C parameters' position limit of an unbounded joint (finite in float too)
NO_EFFORT = 1e30            # N m: the C parameters' effort limit of a joint without one (finite in float too)


def joint_limit_parameters(lower, upper) -> dict[str, np.ndarray]:
    """position_lower, position_upper of the controller parameters from a model's position limits (None or
    infinite, an unbounded joint: -+UNBOUNDED_POSITION)."""
    def finite(values, sign):
        return np.array([sign * UNBOUNDED_POSITION if v is None or not math.isfinite(v) else v for v in values])
    return {"position_lower": finite(lower, -1.0), "position_upper": finite(upper, 1.0)}


def example_inputs(manifest: dict, q_d: np.ndarray) -> dict[str, np.ndarray]:
    """Plausible values of the steps' own inputs (states, t, usable, parameter vectors) for parity tests and
    benchmarks: the default gains (but the QP's slack weight and tolerance of codegen.cross.qp_inputs: these
    states' attitude tasks are far beyond the bounds, and single precision must meet the tolerance), the desired
    attitude q_d, the model's limits, unit sensor variances; t inside the joint reference's blend from a capture
    pose to a home pose, and bound margins, so that every term of the joint task is exercised."""
    layouts, n, limits = manifest["layouts"], manifest["dimensions"]["n"], manifest["joint_limits"]
    ne = 12 + 2 * n
    x0 = np.r_[manifest["parameters"]["h_true"], np.zeros(3)]
    sample = np.r_[0.1, -0.2, 0.3, q_d, 0.3 * np.sin(np.arange(1.0, n + 1.0)), 0.01 * np.cos(np.arange(6.0 + n))]
    lock = np.zeros(n)
    lock[n // 2] = 1.0
    return {"sample": sample, "present": np.array([1.0]), "last_t": np.array([1.24]), "has_last": np.array([1.0]),
            "last_sample": sample + 1e-4, "screen_p": vector(layouts["screen_parameters"], {}),
            "previous_t": np.array([1.24]), "previous": sample - 1e-4, "has_previous": np.array([1.0]),
            "fault": np.array([4.0]), "command": np.linspace(-0.5, 0.5, n), "dtheta": np.linspace(0.2, -0.1, n),
            "fault_p": vector(layouts["fault_parameters"], {"accel_limit": 0.3, "lock": lock, "lock_time": 1.0}),
            "controller_state": vector(layouts["controller_state"], {}), "t": np.array([1.25]),
            "usable": np.array([1.0]),
            "controller_p": vector(layouts["controller_parameters"], {
                "harmonic": np.arange(1.0, n + 1.0), "q_d": q_d, "acceleration_limit": limits["acceleration"],
                **joint_limit_parameters(limits["lower"], limits["upper"]), "rate_limit": limits["rate"],
                "qp_slack_weight": 1.0, "qp_rel_tol": 1e-3,      # as codegen.cross.qp_inputs (see there)
                "theta_home": 0.1 * np.sin(np.arange(1.0, n + 1.0)), "theta_capture": 0.2 * np.cos(np.arange(n)),
                "home_time": 2.0, "position_margin": np.full(n, 1e-3), "rate_margin": np.full(n, 1e-3),
                "effort_limit": np.full(n, 20.0), "qp_effort": 1.0}),
            "estimator_state": vector(layouts["estimator_state"], {"x": x0}),
            "concurrent_state": vector(layouts["concurrent_state"], {"h": x0[:10]}),
            "concurrent_p": vector(layouts["concurrent_parameters"], {}),
            "sensor_errors": 1e-4 * np.sin(np.arange(1.0, ne + 1.0)), "encoder": np.full(n, 0.01),
            "sensor_p": vector(layouts["sensor_parameters"], {"differenced": 1.0}),
            "estimator_p": vector(layouts["estimator_parameters"], {
                "x0": x0, "prior": np.ones(13), "error_variance": np.full(ne, 1e-8), "error_cross": np.zeros(n),
                "weight_variance": np.full(ne, 1e-8), "weight_cross": np.zeros(n), "mu_floor": 1e-6})}


# Adaptive reactionless control, Eq. (19)-(33), with the gains of Eq. (35)-(37).
CONTROLLER_PARAMETERS = Layout((
    Field("dt", 1, "s", 0.01, "control step (the command is held over it)"),
    Field("q_d", 4, "1", None, "desired base attitude (eta, eps); the run sets the attitude at capture"),
    Field("k_o1", 1, "1/s", 5.0, "K_o1 of eta_ref = K_o1 delta_eps (Eq. 19)"),
    Field("k_o2", 1, "1/s", 10.0, "K_o2 of deta_ref (Eq. 20)"),
    Field("xi3", 1, "kg m^2", 1e-5, "xi_3 of Lambda_2 (Eq. 26)"),
    Field("xi4", 1, "kg m^2/s", 0.1, "xi_4 of Lambda_1 = Hbo/2 + xi_4 E (after Eq. 28)"),
    Field("k_theta1", 1, "1/s", 5.0, "k_1 of the joint task (Eq. 30)"),
    Field("k_theta2", 1, "1/s^2", 10.0, "k_2 of the joint task (Eq. 30)"),
    Field("amplitude", "n", "rad", math.pi / 4, "A_i of theta_d,i = home_i + A_i sin(w_i t), w_i = 2 pi harmonic_i "
                                               "/ period (Eq. 30, about theta_home)"),
    Field("theta_home", "n", "rad", 0.0, "the centre of the joint reference (the paper: 0)"),
    Field("theta_capture", "n", "rad", 0.0, "the joints at the capture: the reference starts there"),
    Field("home_time", 1, "s", 0.0, "the reference blends from theta_capture to its sinusoids about theta_home "
                                    "over this time (quintic; 0: no blend, the paper's reference)"),
    Field("period", 1, "s", 100.0, "T of w_i = 2 pi harmonic_i / T (Eq. 30: harmonic_i = i, T_i = T / i)"),
    Field("harmonic", "n", "1", None, "harmonic_i of w_i (the run sets them; the paper's: 1, 2, ..., n)"),
    Field("fourier_sin", "nf", "rad", 0.0, "a_ik of the reference's Fourier series sum_k a_ik sin(k w_0 t) + b_ik "
                                           "(cos(k w_0 t) - 1), w_0 = 2 pi / period, k = 1..FOURIER_TERMS, added "
                                           "to A_i sin(w_i t) (0: the paper's reference)"),
    Field("fourier_cos", "nf", "rad", 0.0, "b_ik of the same series"),
    Field("joint_feedback", 1, "1", 1.0, "1: Eq. (30) with feedback; 0: the reference acceleration alone"),
    Field("sigma_min", 1, "kg m^2", 1e-2, "Hbmo singular value below which the pseudoinverse is damped"),
    Field("inv_mass_floor", 1, "1/kg", 1e-4, "1/m of the estimate is used at least at this value"),
    Field("fault_hold", 1, "s", 0.1, "without a usable sample the last command is held this long, then the "
                                     "joints brake"),
    Field("braking", 1, "1", 0.5, "braking deceleration as a fraction of the acceleration limit (fault "
                                   "braking; the QP's braking curve)"),
    Field("hold_reactionless", 1, "1", 1.0, "1: a hold's braking is kept reactionless (codegen.control.hold_command); "
                                            "0: each joint brakes on its own"),
    Field("k_hold", 1, "1/s", 5.0, "a reactionless hold takes the base's rate into the arm at this rate"),
    Field("rate_time", 1, "s", 0.1, "time constant of the correction of the dead-reckoned joint rates by the "
                                    "measured ones (dt: the measured ones alone)"),
    Field("momentum_time", 1, "s", 1.0, "time constant of the controller's average of the base rows' momentum "
                                        "(conserved: the average only takes out the sensors' noise)"),
    Field("acceleration_limit", "n", "rad/s^2", None, "joint acceleration limits (the model's)"),
    Field("position_lower", "n", "rad", None, "joint position lower limits (the model's, -1e30: unbounded; the QP "
                                              "only)"),
    Field("position_upper", "n", "rad", None, "joint position upper limits (the model's, 1e30: unbounded; the QP "
                                              "only)"),
    Field("rate_limit", "n", "rad/s", None, "joint rate limits (the model's; the QP only)"),
    Field("position_margin", "n", "rad", 0.0, "the QP keeps the measured joints this far inside their position "
                                              "limits (the run sets it from the sensors' sigma)"),
    Field("rate_margin", "n", "rad/s", 0.0, "the QP keeps the measured joint rates this far inside their rate "
                                            "limits (the run sets it from the sensors' sigma)"),
    Field("effort_limit", "n", "N m", None, "joint effort limits (the model's, 1e30: none; the QP with qp_effort "
                                            "only)"),
    Field("qp_effort", 1, "1", 0.0, "1: the QP's bounds keep every joint torque at the estimate within effort_limit "
                                    "(codegen.qp.effort_bounds)"),
    Field("qp_slack_weight", 1, "(rad/s^2)^2/(N m)", 1e5, "QP: weight w of the L1 slack on the attitude task"),
    Field("qp_rel_tol", 1, "1", 1e-14, "QP: tolerance of the dual optimality test relative to the round-off "
                                       "scale of the dual gradient (codegen/qp.py); in single precision 1e-14 is "
                                       "never met (every step falls back): use 1e-6 there"),
))
CONTROLLER_STATE = Layout((
    Field("dw_prev", 3, "rad/s^2", 0.0, "base angular acceleration differenced from the last two usable samples"),
    Field("w_prev", 3, "rad/s", 0.0, "base angular velocity of the last usable sample"),
    Field("t_prev", 1, "s", 0.0, "time of the last usable sample"),
    Field("has_prev", 1, "1", 0.0, "1 once a usable sample was seen"),
    Field("last", "n", "rad/s^2", 0.0, "the last command"),
    Field("rates", "n", "rad/s", 0.0, "joint rates dead-reckoned from the commands, corrected by the usable "
                                      "samples' (rate_time)"),
    Field("held", 1, "s", 0.0, "time since the last usable sample"),
    Field("momentum", 3, "N m s", 0.0, "the base rows' momentum Hbo w_b + Hbmo dtheta at the estimate, averaged "
                                       "over the usable samples (momentum_time): what a hold keeps"),
))
CONTROLLER_DIAGNOSTICS = Layout((
    Field("sigma_min", 1, "kg m^2", None, "smallest singular value of Hbmo_hat when the pseudoinverse command was "
                                          "issued (NaN while holding, and when the QP's was)"),
    Field("damped", 1, "1", None, "1: the pseudoinverse command was issued, damped"),
    Field("hbo_indefinite", 1, "1", None, "1: Hbo_hat had a negative eigenvalue (Lambda_2 active)"),
    Field("holding", 1, "1", None, "1: no usable sample or a non-finite command; the command was held or braked"),
    Field("non_finite", 1, "1", None, "1: the law's command was not finite (NaN, or beyond 1e30); held instead"),
    Field("state_reset", 1, "1", None, "1: the step's state had an entry not finite (or beyond 1e30): it started "
                                       "over from the initial state"),
    Field("input_fault", 1, "1", None, "1: a sample marked usable failed the screen's non_finite or quaternion "
                                       "test: not used (held)"),
))
# controller_qp_step's: controller_step's fields (same offsets), then the QP's.
CONTROLLER_QP_DIAGNOSTICS = Layout(CONTROLLER_DIAGNOSTICS.fields + (
    Field("qp_slack", 1, "N m", None, "max |Hbmo ddtheta - b| of the QP's command when it was issued, else 0"),
    Field("qp_fallback", 1, "1", None, "1: usable sample, but the QP did not converge: the pseudoinverse command "
                                       "was issued"),
    Field("qp_bound_conflict", 1, "1", None, "1: some joint's bounds crossed and were collapsed to braking"),
    Field("qp_iterations", 1, "1", None, "dual Newton steps the QP took (0 while holding)"),
))


# The information law on the reduced form (codegen/estimation.py); sizes: x = 13 unknowns (hr, L_c), x2 = 13^2
# (a matrix, column-major), ne = 12 + 2n measurement errors; the encoder window (rate_window): wt = (RATE_WINDOW - 1)
# n angles, wu = (RATE_WINDOW - 2) n commanded accelerations, wq = RATE_HALF 7 and wv = RATE_HALF (6 + n) of the
# samples since the window's centre.
RATE_WINDOW = 21            # samples of the encoder window (odd), fixed at generation
RATE_HALF = RATE_WINDOW // 2


def rate_window() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(a, b, c, d): the encoder window's estimate at its centre t_c of the joint angle, sum_j a_j theta_m,(c+j) -
    dt^2 sum_i c_i u_(c+i), and rate, (sum_j b_j theta_m,(c+j)) / dt - dt sum_i d_i u_(c+i), for j = -RATE_HALF ..
    RATE_HALF (the samples) and i = -RATE_HALF .. RATE_HALF - 1 (u_(c+i): the commanded joint accelerations, held
    over [t_(c+i), t_(c+i+1)]).

    With the accelerations known, theta(t_c + j dt) = theta_c + j dt omega_c + D_j exactly, D_j = dt^2 sum_i
    K_ji u_(c+i) (K_ji = j - i - 1/2 for 0 <= i < j, i - j + 1/2 for j <= i < 0); the estimates are the
    least-squares parabola through theta_m,(c+j) - D_j at the centre: a_j = (S4 - j^2 S2) / (W S4 - S2^2), b_j =
    j / S2 (S2 = sum j^2, S4 = sum j^4; b is also the line's). The parabola leaves the estimates unbiased by an
    acceleration the commands miss that is constant over the window (the torque drive's: the estimated model's
    torques do not realise the command exactly), which moves the line's angle by dt^2 S2 / (2 W) per rad/s^2
    (1.8e-3 rad at dt = 0.01 s); it costs the angle's variance, sigma_e^2 |a|^2 = 0.108 sigma_e^2 against 1 / W =
    0.048 (W = 21). The errors, of variances sigma_e^2 |a|^2 and sigma_e^2 / (dt^2 S2), are uncorrelated (a
    even, b odd in j)."""
    j = np.arange(-RATE_HALF, RATE_HALF + 1, dtype=float)
    i = np.arange(-RATE_HALF, RATE_HALF, dtype=float)
    J, I = np.meshgrid(j, i, indexing="ij")
    K = np.where((I >= 0) & (I < J), J - I - 0.5, 0.0) + np.where((I >= J) & (I < 0), I - J + 0.5, 0.0)
    j2, j4 = j @ j, j**2 @ j**2
    a, b = (j4 - j**2 * j2) / (RATE_WINDOW * j4 - j2 * j2), j / j2
    return a, b, a @ K, b @ K


ESTIMATOR_PARAMETERS = Layout((
    Field("x0", "x", "kg | kg m | kg m^2 | N m s", None, "prior mean: the initial estimate (hr, L_c)"),
    Field("prior", "x", "1/unit^2", None, "prior precision 1/sigma0^2 per unknown"),
    Field("error_variance", "ne", "error units^2", None,
          "diagonal of Sigma_e, the covariance of one sample's error e = (dr0, dphi, dtheta, dv_b, dw_b, ddtheta)"),
    Field("error_cross", "n", "rad^2/s", None, "Sigma_e's covariance of the angle and rate errors of each joint "
                                             "(differenced encoders); its only off-diagonal entries"),
    Field("weight_variance", "ne", "error units^2", None,
          "diagonal of Sigma_w: Sigma_e with time-correlated errors at their long-run variance (the weights)"),
    Field("weight_cross", "n", "rad^2/s", None, "Sigma_w's angle-rate covariance of each joint"),
    Field("decay", 1, "1", 1.0, "forgetting factor exp(-dt / forgetting_time); 1: no forgetting"),
    Field("residual_floor", 1, "1", 1e-6, "relative floor of a row's noise (model and integration error)"),
    Field("outlier_sigma", 1, "1", 8.0, "a residual beyond this many sigma is an outlier"),
    Field("outlier_burst", 1, "samples", 10.0, "a longer run of outliers is a mismatch: the sample used, counted"),
    Field("alarm_discount", 1, "1", 0.1, "after such a run the data so far count this much (the update's "
                                          "forgetting factor)"),
    Field("bias_compensation", 1, "1", 1.0, "1: errors-in-variables compensation once well posed"),
    Field("well_posed_ratio", 1, "1", 100.0, "well posed: Info - 2B outweighs this times the prior everywhere"),
    Field("mu_floor", 1, "kg", None, "mu is mapped back to h with at least this (1e-9 x the known mass)"),
    Field("inv_mass_floor", 1, "1/kg", 1e-4, "1/m of h_control is at least this"),
    Field("inertia_margin", 1, "1", 1e-6, "eigenvalues of tr(I)/2 E - I at least this times the largest"),
    Field("rate_window", 1, "1", 0.0, f"1: the rows at the centre of the last {RATE_WINDOW} consecutive usable samples, "
                                      "the joint angles and rates fitted to the encoder angles and the commanded "
                                      "accelerations (differenced encoders); 0: the rows at each sample"),
    Field("dt", 1, "s", 0.01, "sample period (the encoder window's rates divide by it)"),
))
ESTIMATOR_STATE = Layout((
    Field("x", "x", "kg | kg m | kg m^2 | N m s", None, "the estimate (hr, L_c); starts at x0"),
    Field("info", "xp", "1/unit^2", 0.0, "accumulated information sum (T A)^T (T A), packed"),
    Field("rhs", "x", "1/unit", 0.0, "accumulated sum (T A)^T (T b)"),
    Field("bias", "xp", "1/unit^2", 0.0, "errors-in-variables term B, packed"),
    Field("bias_rhs", "x", "1/unit", 0.0, "errors-in-variables term beta"),
    Field("well_posed", 1, "1", 0.0, "1: the data outweigh the prior (compensation active)"),
    Field("burst", 1, "samples", 0.0, "current run of samples beyond outlier_sigma"),
    Field("alarms", 1, "samples", 0.0, "samples used although beyond outlier_sigma (runs longer than the burst)"),
    Field("projections", 1, "samples", 0.0, "updates whose h needed the consistency projection"),
    Field("window_theta", "wt", "rad", 0.0, f"rate_window: theta of the last {RATE_WINDOW - 1} samples, oldest first"),
    Field("window_u", "wu", "rad/s^2", 0.0, f"rate_window: the {RATE_WINDOW - 2} commanded accelerations before the "
                                             "last, oldest first"),
    Field("window_qb", "wq", "m | 1", 0.0, f"rate_window: qb of the last {RATE_HALF} samples (the first: the centre)"),
    Field("window_nu", "wv", "m/s | rad/s", 0.0, f"rate_window: nu of the last {RATE_HALF} samples"),
    Field("window_count", 1, "samples", 0.0, "rate_window: consecutive usable samples kept (at most "
                                             f"{RATE_WINDOW - 1}; a rejected one or an outlier row empties the window)"),
))
ESTIMATOR_DIAGNOSTICS = Layout((
    Field("xi2", 1, "N m s", None, "||A x - b|| before the update"),
    Field("distance", 1, "sigma", None, "Mahalanobis distance of the residual (NaN before well posed)"),
    Field("outlier", 1, "1", None, "1: the sample was rejected as an outlier"),
    Field("accepted", 1, "1", None, "1: the sample updated the estimate"),
    Field("alarm", 1, "1", None, "1: used although beyond outlier_sigma (the run is longer than the burst; counted)"),
    Field("well_posed", 1, "1", None, "1: well posed after the step"),
    Field("projected", 1, "1", None, "1: h_control is the projection of h"),
    Field("failed", 1, "1", None, "1: the normal matrix lost positive definiteness (stop the run)"),
    Field("h_sigma", 10, "h's units", None, "1-sigma of each parameter of h: sqrt(diag(J M^-1 J^T)), J = dh/dx"),
    Field("L_sigma", 3, "N m s", None, "1-sigma of each entry of the angular momentum estimate L"),
    Field("h_covariance", 55, "products of h's units", None, "the covariance of h, J M^-1 J^T, packed (upper "
                                                             "triangle, column by column)"),
    Field("state_reset", 1, "1", None, "1: the state had an entry not finite (or beyond 1e30): the step started "
                                       "over from the initial state (x0, no data)"),
    Field("input_fault", 1, "1", None, "1: a sample marked usable failed the screen's non_finite or quaternion "
                                       "test: not used"),
))


# Concurrent learning, Eq. (8)-(18), and the gradient law Eq. (7), on the derivative form z = Psi h
# (codegen/concurrent.py). The history stack has CAPACITY slots, fixed at generation (the scenario default);
# `capacity` below makes fewer of them active. Slot k's entries are at k * size within each stack field.
CAPACITY = 20
PARAMETER_COUNT = 10
CONCURRENT_PARAMETERS = Layout((
    Field("dt", 1, "s", 0.01, "estimation step (the data are held over it)"),
    Field("gamma", 1, "1/s", 1.0, "Gamma = gamma E (Eq. 35)"),
    Field("xi1", 1, "1", 0.01, "Eq. (13): a point is new if ||Psi - Psi_k||_F > xi1 ||Psi||_F"),
    Field("xi2_threshold", 1, "units of z, or 1", 0.001, "Eq. (14): p = p_high if xi2 > this else p_low"),
    Field("p_high", 1, "points", 20.0, "past points used while xi2 > xi2_threshold (Eq. 14)"),
    Field("p_low", 1, "points", 1.0, "past points used once xi2 <= xi2_threshold (Eq. 14)"),
    Field("scaling", 1, "1", 1.0, "1: the parameter scaling D(t) of Eq. (15)-(18); 0: D = E"),
    Field("xi2_relative", 1, "1", 0.0, "1: xi2 = ||Psi h - z|| / ||z||; 0: ||Psi h - z|| (Eq. 14 as it reads)"),
    Field("select_recent", 1, "1", 0.0, "1: use the p points recorded last; 0: the p farthest (Eq. 13 distance)"),
    Field("max_min_eig", 1, "1", 0.0, "stack rule when full. 0: FIFO (overwrite the oldest). 1: replace the point "
                                      "whose removal costs least along the stack's weakest direction, if that "
                                      "raises lambda_min of the scaled stack (see codegen/concurrent.py)"),
    Field("concurrent", 1, "1", 1.0, "1: concurrent learning (Eq. 8); 0: the gradient law (Eq. 7, no stack)"),
    Field("differenced", 1, "1", 0.0, "1: dnu differenced from the last usable sample, the regressor at the "
                                      "midpoint; 0: the dnu input (the plant's accelerations)"),
    Field("capacity", 1, "points", float(CAPACITY), f"active stack slots (1 .. {CAPACITY}, fixed at generation)"),
    Field("z_floor", 1, "units of z", 1e-12, "||z|| below this: no instantaneous data (the stack still acts)"),
    Field("inv_mass_floor", 1, "1/kg", 1e-4, "1/m of h_control is at least this"),
    Field("inertia_margin", 1, "1", 1e-6, "eigenvalues of tr(I)/2 E - I at least this times the largest"),
))
CONCURRENT_STATE = Layout((
    Field("h", PARAMETER_COUNT, "1/kg | m | kg m^2", None, "the estimate; starts at the initial guess"),
    Field("gram", CAPACITY * PARAMETER_COUNT * (PARAMETER_COUNT + 1) // 2, "1", 0.0,
          "W_k^T W_k per slot, packed: its upper triangle column by column, (0,0), (0,1), (1,1), (0,2), ... (55)"),
    Field("rhs", CAPACITY * PARAMETER_COUNT, "1", 0.0, "W_k^T zbar_k per slot"),
    Field("psi", CAPACITY * 6 * PARAMETER_COUNT, "units of Psi", 0.0, "raw Psi_k per slot (6x10, column-major), "
                                                                     "for Eq. (13)"),
    Field("order", CAPACITY, "1", 0.0, "recording counter of each slot (0: empty)"),
    Field("size", 1, "points", 0.0, "stored points"),
    Field("count", 1, "points", 0.0, "points recorded so far"),
    Field("last_psi", 6 * PARAMETER_COUNT, "units of Psi", 0.0, "Psi of the most recent recording"),
    Field("has_last", 1, "1", 0.0, "1 once a point was recorded"),
    Field("stack_vector", PARAMETER_COUNT, "1", 0.0, "warm start of the inverse iteration for the scaled "
                                                     "stack's weakest direction (0: none yet)"),
    Field("theta_vector", PARAMETER_COUNT, "1", 0.0, "warm start of the inverse iteration for lambda_min(Thetabar)"),
    Field("t_prev", 1, "s", 0.0, "time of the last usable sample (differenced)"),
    Field("qb_prev", 7, "m | 1", 0.0, "qb of the last usable sample (differenced)"),
    Field("theta_prev", "n", "rad", 0.0, "theta of the last usable sample (differenced)"),
    Field("nu_prev", "nv", "m/s | rad/s", 0.0, "nu of the last usable sample (differenced)"),
    Field("has_prev", 1, "1", 0.0, "1 once a usable sample was seen"),
))
CONCURRENT_DIAGNOSTICS = Layout((
    Field("updated", 1, "1", None, "1: the estimate was stepped (usable, and a previous sample when differenced)"),
    Field("has_data", 1, "1", None, "1: ||z|| > z_floor (the instantaneous point enters)"),
    Field("xi2", 1, "units of z, or 1", None, "Eq. (14) before the update"),
    Field("p_used", 1, "points", None, "past points used"),
    Field("selected", CAPACITY, "1", None, "1: the slot's point was used"),
    Field("recorded", 1, "1", None, "1: the point entered the stack"),
    Field("slot", 1, "1", None, "the slot it entered (-1: not recorded)"),
    Field("lambda_min", 1, "1", None, "lambda_min(Thetabar) by inverse iteration (an upper bound)"),
    Field("stack_lambda", 1, "1", None, "lambda_min of the scaled stack by inverse iteration (max_min_eig, full "
                                        "stack; else NaN)"),
    Field("d", PARAMETER_COUNT, "1", None, "the scaling D(t)"),
    Field("failed", 1, "1", None, "1: E + gamma dt Thetabar was not positive definite (non-finite data)"),
    Field("projected", 1, "1", None, "1: h_control is the projection of h"),
    Field("input_fault", 1, "1", None, "1: a sample marked usable failed the screen's non_finite or quaternion "
                                       "test: not used"),
))


# The sensors' measurement model (codegen/measurement.py): one sample from the true state and its errors, which the
# runtime draws (runtime/sensors.py) and a target takes from its own sensors' error model or from a recording.
SENSOR_ERRORS = Layout((
    Field("base_position", 3, "m", 0.0, "relative navigation's position error (inertial frame)"),
    Field("attitude", 3, "rad", 0.0, "star tracker: the small rotation dphi of the base frame, q_m = q (x) (1, dphi/2)"),
    Field("encoder", "n", "rad", 0.0, "encoder errors"),
    Field("base_velocity", 3, "m/s", 0.0, "relative navigation's velocity error (the Gauss-Markov process's value)"),
    Field("gyro", 3, "rad/s", 0.0, "gyro error b_g + n_g in the base frame"),
    Field("joint_rate", "n", "rad/s", 0.0, "tachometer errors (unused with differenced encoders)"),
))
SENSOR_PARAMETERS = Layout((
    Field("dt", 1, "s", 0.01, "sample period (the differenced encoders divide by it)"),
    Field("attitude_noise", 1, "1", 1.0, "1: the star tracker turns q by its error; 0: q exact, the gyro error "
                                         "added in the inertial frame"),
    Field("differenced", 1, "1", 0.0, "1: joint rates are differenced encoder readings; 0: tachometers"),
))

# Screening a sample before the steps use it (codegen/screening.py `sample_screen`), and the faults a simulation
# injects (`sensor_fault`, `actuator_faults`: what a test campaign does to the sensors and actuators, not flight code).
SCREEN_PARAMETERS = Layout((
    Field("quaternion_tol", 1, "1", 1e-3, "|norm(q) - 1| of the sample's quaternion beyond which it is refused"),
    Field("max_reading", 1, "1", 1e30, "|x| of any channel beyond which the sample is refused as non-finite (NaN "
                                       "and inf fail it too); representable in float"),
    Field("noisy", 1, "1", 1.0, "1: noisy sensors never repeat a reading, so the very same readings again are a "
                                "frozen sensor (stale); 0: noise-free, a repeat is legal"),
))
REJECTION_REASONS = ("dropout", "non_finite", "quaternion", "stale", "outlier")   # the screen's codes: their index
FAULT_CODES = ("none", "dropout", "stale", "nan", "outlier")                        # sensor_fault's `fault` input
FAULT_PARAMETERS = Layout((
    Field("outlier_size", 1, "rad | rad/s | m | m/s", 0.05, "added to every channel of an outlier sample (the "
                                                            "quaternion turned by it about the base x axis)"),
    Field("accel_limit", 1, "rad/s^2", None, "the actuators saturate the applied accelerations (inf: no limit)"),
    Field("lock", "n", "1", 0.0, "1: the joint locks at lock_time and stays locked"),
    Field("lock_time", 1, "s", None, "when the locked joint stops (inf: no lock)"),
    Field("dt", 1, "s", 0.01, "step (a locked joint's rate is zeroed over one step)"),
))
