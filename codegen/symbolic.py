"""ModelSpec -> the CasADi Functions that are generated as C, built once per model.

Every Function is named `<model>_<name>` and takes and returns dense column vectors/matrices in the
order listed in `FUNCTIONS`; the runtime, the manifest and the tests all read that one table.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca

from spacecl.codegen import concurrent, control, dynamics, estimation, identification, measurement, qp, screening
from spacecl.codegen.dynamics import BodyFrames, Chain, Symbols
from spacecl.codegen.spatial import quaternion_rate
from spacecl.codegen.spec import ModelSpec


@dataclass(frozen=True)
class FunctionDoc:
    """What a generated function computes, for the manifest and the generated README."""

    name: str
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    summary: str


FUNCTIONS = (
    FunctionDoc("dynamics", ("qb", "theta", "nu", "h"), ("H", "c"),
                "Mass matrix H and bias forces c of [0; tau] = H dnu + c (Eq. 5)"),
    FunctionDoc("momentum", ("qb", "theta", "nu", "h"), ("P", "L"),
                "Linear momentum P and angular momentum L about the inertial origin (Eq. 1)"),
    FunctionDoc("momentum_regressor", ("qb", "theta", "nu"), ("y", "Phi"),
                "y and Phi with Phi h* - y = [0; L] constant when P = 0 (Eq. 2)"),
    FunctionDoc("regressor", ("qb", "theta", "nu", "dnu"), ("z", "Psi"),
                "z = dy/dt and Psi = dPhi/dt, with z = Psi h* (Eq. 3, 6)"),
    FunctionDoc("reduced_regressor", ("qb", "theta", "nu"), ("yr", "Psir"),
                "yr = -L_k^cm and Psir with Psir hr* - yr = L_c, the angular momentum about the system CoM "
                "(N m s), constant for any P; independent of r0 and v_b"),
    FunctionDoc("reduced_parameters", ("h",), ("hr",),
                "hr = [mu, c, J] (kg, kg m, kg m^2 x6) of h: mu = M_k m/(M_k + m), c = mu a, "
                "J = I + mu (|a|^2 E - a a^T), M_k = parameters.known_mass"),
    FunctionDoc("parameters_from_reduced", ("hr",), ("h",),
                "h of hr: 1/m = 1/mu - 1/M_k, a = c/mu, I = J - (|c|^2 E - c c^T)/mu"),
    FunctionDoc("momentum_sensitivity", ("qb", "theta", "nu"), ("dy", "dPhi"),
                "dy = dy/de [6 x ne] and dPhi = d vec(Phi)/de [60 x ne] (vec column-major) for the measurement "
                "errors e = (dr0, dphi, dtheta, dv_b, dw_b, ddtheta), ne = 12 + 2n, dphi a base-frame rotation: "
                "q (x) (1, dphi/2)"),
    FunctionDoc("reduced_sensitivity", ("qb", "theta", "nu"), ("dyr", "dPsir"),
                "dyr = dyr/de [3 x ne] and dPsir = d vec(Psir)/de [30 x ne] for the same e; "
                "the dr0 and dv_b columns are zero"),
    FunctionDoc("attitude_dynamics", ("qb", "theta", "nu", "h"), ("Hbo", "Hbmo", "cbo"),
                "Base-attitude sub-dynamics 0 = Hbo dw_b + Hbmo ddtheta + cbo (Eq. 23-24)"),
    FunctionDoc("base_response", ("qb", "theta", "nu", "ddtheta", "h"), ("dnu", "tau"),
                "dnu = (dv_b, dw_b, ddtheta) for commanded joint accelerations, and the torques tau (Eq. 21)"),
    FunctionDoc("joint_dynamics", ("qb", "theta", "nu", "h"), ("Hs", "cs"),
                "The joint torques of base_response as tau = Hs ddtheta + cs (Hs = H_mm - H_mb H_bb^-1 H_bm, the "
                "arm's inertia with the base free, symmetric positive definite; cs the torques at ddtheta = 0)"),
    FunctionDoc("forward_dynamics", ("qb", "theta", "nu", "tau", "h"), ("dnu",),
                "dnu = H^-1 ([0; tau] - c), the torque-driven free-floating response"),
    FunctionDoc("plant_step", ("qb", "theta", "nu", "ddtheta", "h", "dt"), ("qb_next", "theta_next", "nu_next", "dnu"),
                "One RK4 step of the plant under joint accelerations held over dt (quaternion renormalized); "
                "dnu at the start of the step"),
    FunctionDoc("plant_step_torque", ("qb", "theta", "nu", "tau", "h", "dt"),
                ("qb_next", "theta_next", "nu_next", "dnu"),
                "One RK4 step of the plant under joint torques held over dt (quaternion renormalized); "
                "dnu at the start of the step"),
    FunctionDoc("controller_step", control.INPUTS, control.OUTPUTS,
                "One step of the adaptive reactionless controller (Eq. 19-33, damped pseudoinverse priority, fault "
                "hold and braking); state, p and diagnostics laid out as manifest.layouts says"),
    FunctionDoc("estimator_step", estimation.INPUTS, estimation.OUTPUTS,
                "One step of the information law on the reduced form (weights, outlier test, errors-in-variables "
                "compensation, update, consistency projection), its rows at the sample or, with rate_window, at the "
                "centre of a window of encoder angles and the commanded accelerations ddtheta (the last step's); "
                "vectors laid out as manifest.layouts says"),
    FunctionDoc("qp_bounds", qp.BOUNDS_INPUTS, qp.BOUNDS_OUTPUTS,
                "Bounds lo <= ddtheta <= hi of this step from the position (braking curve), rate and acceleration "
                "limits, as runtime.qp.joint_bounds; bound_conflict 0/1 (lo > hi collapsed to braking)"),
    FunctionDoc("qp_iteration", qp.ITERATION_INPUTS, qp.ITERATION_OUTPUTS,
                "One dual Newton step of qp_step at the dual point lam (codegen/qp.py): ddtheta = u(lam), "
                "slack = Hbmo ddtheta - b, converged 0/1 (then lam_next = lam, taken_next = taken)"),
    FunctionDoc("qp_solve", qp.SOLVE_INPUTS, qp.SOLVE_OUTPUTS,
                "qp_step's solver for given bounds lo, hi: qp_iteration from lam = 0, at most a fixed number of "
                "times (the calls after convergence are skipped)"),
    FunctionDoc("qp_step", qp.INPUTS, qp.OUTPUTS,
                "The bounded QP of runtime/qp.py (joint bounds, then min 1/2 |ddtheta - target|^2 + "
                "w |Hbmo ddtheta - b|_1 within them) by at most a fixed number of dual Newton steps (codegen/qp.py); "
                "slack = Hbmo ddtheta - b, converged 0/1 (0: fall back), bound_conflict 0/1, iterations taken"),
    FunctionDoc("controller_qp_step", control.INPUTS, control.QP_OUTPUTS,
                "controller_step with the bounded QP as its priority (Eq. 28-30 tasks to qp_step, with p's limits, "
                "slack weight and tolerance): the QP's command when it converged, else the pseudoinverse command "
                "(qp_fallback); hold and braking without a usable sample, the state from the command issued"),
    FunctionDoc("concurrent_step", concurrent.INPUTS, concurrent.OUTPUTS,
                "One step of concurrent learning (Eq. 8-18) or the gradient law (Eq. 7) on the derivative form z = Psi h "
                "(backward Euler, bounded history stack, consistency projection); vectors laid out as manifest.layouts says;"
                " may run in place (res[0] == arg[0]: the stack is not copied then, only its recorded slot written)"),
    FunctionDoc("sensor_sample", measurement.INPUTS, measurement.OUTPUTS,
                "One sample of the sensors (qb, theta, nu as measured) from the true state and the sample's errors "
                "(star tracker, gyro, encoders, tachometers or differenced encoders, relative navigation); "
                "encoder_next: this sample's encoder reading; vectors laid out as manifest.layouts says"),
    FunctionDoc("sample_screen", screening.SCREEN_INPUTS, screening.SCREEN_OUTPUTS,
                "The verdict on one sample against the last accepted one: -1 usable, else the index in "
                "REJECTION_REASONS of dropout, non_finite (NaN, inf, beyond max_reading), quaternion (|norm(q) - 1| > "
                "quaternion_tol) or stale (a time stamp not newer, or a frozen noisy sensor); screen_p as "
                "manifest.layouts.screen_parameters says"),
    FunctionDoc("sensor_fault", screening.FAULT_INPUTS, screening.FAULT_OUTPUTS,
                "A simulation's sensor fault on one sample (fault: 0 none, 1 dropout, 2 stale, 3 nan, 4 outlier): NaN, "
                "the previous sample and its time stamp, or outlier_size added to every channel"),
    FunctionDoc("actuator_faults", screening.ACTUATOR_INPUTS, screening.ACTUATOR_OUTPUTS,
                "A simulation's actuator faults: the commanded accelerations saturated at accel_limit, a locked "
                "joint's rate held at 0 from lock_time on"),
    FunctionDoc("drive_model", ("h", "h_sigma", "h_prior", "confidence"), ("h_drive", "confident"),
                "The torque drive's model: h_drive = h once every h_sigma_i <= confidence x its scale (|1/m|, |a| at "
                "least 1 mm, |tr I|/3), else h_prior (the prior mean); a NaN sigma (no covariance) keeps h; confident "
                "0/1"),
    FunctionDoc("torque_drive", ("qb", "theta", "nu", "ddtheta", "h", "effort"), ("tau_cmd", "tau_applied"),
                "The torque drive: tau_cmd = the joint torques of base_response that make the joint accelerations "
                "ddtheta at the state and estimate h (computed torque), tau_applied = tau_cmd clipped at the effort "
                "limits, |tau_applied_i| <= effort_i (inf: no limit)"),
)

# CasADi Function options: common-subexpression elimination shrinks the generated C.
FUNCTION_OPTIONS = {"cse": True}


@dataclass(frozen=True)
class SymbolicModel:
    """The spec and its generated Functions, in the order of FUNCTIONS."""

    spec: ModelSpec
    functions: tuple[ca.Function, ...]

    def function(self, name: str) -> ca.Function:
        """The Function `<model>_<name>`."""
        for doc, fn in zip(FUNCTIONS, self.functions):
            if doc.name == name:
                return fn
        raise KeyError(f"no generated function {name!r}; known: {[d.name for d in FUNCTIONS]}")


def build(spec: ModelSpec) -> SymbolicModel:
    """Build every Function of FUNCTIONS for `spec` from one symbolic chain."""
    sym = Symbols.make(spec.n)
    ddtheta, tau = ca.SX.sym("ddtheta", spec.n), ca.SX.sym("tau", spec.n)
    chain = Chain(spec, sym)
    frames = BodyFrames(spec, sym)
    H = dynamics.mass_matrix(frames)
    c = dynamics.bias_forces(frames, sym)
    hr = ca.SX.sym("hr", 10)
    known_mass = identification.known_mass(spec)
    inputs = {"qb": sym.qb, "theta": sym.theta, "nu": sym.nu, "dnu": sym.dnu, "h": sym.h, "hr": hr,
              "ddtheta": ddtheta, "tau": tau, "effort": ca.SX.sym("effort", spec.n), "h_sigma": ca.SX.sym("h_sigma", 10),
              "h_prior": ca.SX.sym("h_prior", 10), "confidence": ca.SX.sym("confidence")}
    momentum_regressor = identification.momentum_regressor(chain)
    reduced_regressor = identification.reduced_regressor(chain, sym)
    outputs = {
        "dynamics": (H, c),
        "momentum": dynamics.momentum(chain),
        "momentum_regressor": momentum_regressor,
        "regressor": identification.regressor(chain, sym),
        "reduced_regressor": reduced_regressor,
        "reduced_parameters": (identification.reduced_parameters(sym.h, known_mass),),
        "parameters_from_reduced": (identification.parameters_from_reduced(hr, known_mass),),
        "momentum_sensitivity": identification.sensitivity(momentum_regressor, sym),
        "reduced_sensitivity": identification.sensitivity(reduced_regressor, sym),
        "attitude_dynamics": dynamics.attitude_dynamics(H, c),
        "base_response": dynamics.base_response(frames, sym, H, c, ddtheta),
        "forward_dynamics": (dynamics.forward_dynamics(H, c, tau),),
    }
    tau_of = outputs["base_response"][1]
    outputs["joint_dynamics"] = (ca.jacobian(tau_of, ddtheta), ca.substitute(tau_of, ddtheta, ca.SX.zeros(spec.n)))
    outputs["drive_model"] = identification.drive_model(sym.h, inputs["h_sigma"], inputs["h_prior"],
                                                         inputs["confidence"])
    outputs["torque_drive"] = dynamics.torque_drive(outputs["base_response"][1], inputs["effort"])
    functions = {  # dense outputs: the C writes every entry, column-major, structural zeros included
        doc.name: ca.Function(f"{spec.name}_{doc.name}", [inputs[i] for i in doc.inputs],
                              [ca.densify(out) for out in outputs[doc.name]], list(doc.inputs), list(doc.outputs),
                              FUNCTION_OPTIONS)
        for doc in FUNCTIONS if doc.name in outputs}
    # The plant's rate under joint accelerations: base_response's dnu alone (O(n), without H, c and the torques)
    acceleration_rate = ca.Function(f"{spec.name}_plant_step_rate", [sym.qb, sym.theta, sym.nu, ddtheta, sym.h],
                                    [outputs["base_response"][0]], ["qb", "theta", "nu", "ddtheta", "h"], ["dnu"],
                                    FUNCTION_OPTIONS)
    for doc, rate in (("plant_step", acceleration_rate), ("plant_step_torque", functions["forward_dynamics"])):
        functions[doc] = _rk4_step(f"{spec.name}_{doc}", rate, spec.n, _doc(doc))
    law = control.controller_law(f"{spec.name}_controller_law", spec.n)
    commit = control.controller_commit(f"{spec.name}_controller_commit", spec.n)
    functions["controller_step"] = control.controller_step(f"{spec.name}_controller_step",
                                                           functions["attitude_dynamics"], law, commit, spec.n)
    functions["estimator_step"] = estimation.estimator_step(
        f"{spec.name}_estimator_step", functions["reduced_regressor"], functions["reduced_sensitivity"],
        functions["parameters_from_reduced"], spec.n)
    bounds, iteration = qp.qp_bounds(spec.n, f"{spec.name}_qp_bounds"), qp.qp_iteration(spec.n, f"{spec.name}_qp_iteration")
    solve = qp.qp_solve(spec.n, f"{spec.name}_qp_solve", iteration)
    functions.update(qp_bounds=bounds, qp_iteration=iteration, qp_solve=solve,
                     qp_step=qp.qp_step(spec.n, f"{spec.name}_qp_step", bounds, solve))
    effort = qp.effort_switch(f"{spec.name}_qp_effort", functions["joint_dynamics"], spec.n)
    functions["controller_qp_step"] = control.controller_qp_step(
        f"{spec.name}_controller_qp_step", functions["attitude_dynamics"], law, commit, solve, bounds, effort, spec.n)
    functions["concurrent_step"] = concurrent.concurrent_step(f"{spec.name}_concurrent_step", functions["regressor"],
                                                              spec.n)
    functions["sensor_sample"] = measurement.sensor_sample(f"{spec.name}_sensor_sample", spec.n)
    functions["sample_screen"] = screening.sample_screen(f"{spec.name}_sample_screen", spec.n)
    functions["sensor_fault"] = screening.sensor_fault(f"{spec.name}_sensor_fault", spec.n)
    functions["actuator_faults"] = screening.actuator_faults(f"{spec.name}_actuator_faults", spec.n)
    functions = tuple(functions[doc.name] for doc in FUNCTIONS)
    return SymbolicModel(spec, functions)


def _doc(name: str) -> FunctionDoc:
    return next(doc for doc in FUNCTIONS if doc.name == name)


def _rk4_step(name: str, rate: ca.Function, n: int, doc: FunctionDoc) -> ca.Function:
    """x_next = RK4 over dt of dx/dt = (v_b, dq/dt, dtheta, dnu(x, u)) with u held; the quaternion renormalized.

    Built in MX so that the C calls the generated `rate` function four times instead of inlining it; the
    arithmetic between the calls is in three small SX functions (<name>_slope: dx/dt from x and dnu;
    <name>_stage: x + c k; <name>_combine: the RK4 sum and the renormalized quaternion), the expressions the
    MX of the step computed before (elementwise MX operations, each a loop in the C, took 0.5 of its 3.1 us).
    """
    size = 13 + 2 * n
    xs, dnus, ks, c, dts = ca.SX.sym("x", size), ca.SX.sym("dnu", 6 + n), ca.SX.sym("k", size), ca.SX.sym("c"), \
        ca.SX.sym("dt")
    v = xs[7 + n:]
    deta, deps = quaternion_rate(xs[3], xs[4:7], v[3:6])
    slope = ca.Function(f"{name}_slope", [xs, dnus], [ca.vertcat(v[0:3], deta, deps, v[6:], dnus)], ["x", "dnu"],
                        ["k"], FUNCTION_OPTIONS)
    stage = ca.Function(f"{name}_stage", [xs, ks, c], [xs + c * ks], ["x", "k", "c"], ["x_stage"], FUNCTION_OPTIONS)
    k1s, k2s, k3s, k4s = (ca.SX.sym(f"k{i}", size) for i in range(1, 5))
    x_next = xs + dts / 6 * (k1s + 2 * k2s + 2 * k3s + k4s)
    quat = x_next[3:7] / ca.norm_2(x_next[3:7])
    combine = ca.Function(f"{name}_combine", [xs, k1s, k2s, k3s, k4s, dts],
                          [ca.vertcat(x_next[0:3], quat), x_next[7:7 + n], x_next[7 + n:]],
                          ["x", "k1", "k2", "k3", "k4", "dt"], list(doc.outputs[:3]), FUNCTION_OPTIONS)

    qb, theta, nu = ca.MX.sym("qb", 7), ca.MX.sym("theta", n), ca.MX.sym("nu", 6 + n)
    u, h, dt = ca.MX.sym(doc.inputs[3], n), ca.MX.sym("h", 10), ca.MX.sym("dt")

    def derivative(x):
        dnu = rate(x[0:7], x[7:7 + n], x[7 + n:], u, h)      # a rate Function has the one output dnu
        return slope(x, dnu), dnu

    x = ca.vertcat(qb, theta, nu)
    k1, dnu0 = derivative(x)
    k2, _ = derivative(stage(x, k1, dt / 2))
    k3, _ = derivative(stage(x, k2, dt / 2))
    k4, _ = derivative(stage(x, k3, dt))
    return ca.Function(name, [qb, theta, nu, u, h, dt], [*combine(x, k1, k2, k3, k4, dt), dnu0],
                       list(doc.inputs), list(doc.outputs))
