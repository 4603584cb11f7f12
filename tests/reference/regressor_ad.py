"""z and Psi of Eq. (3) by forward-mode AD: the time derivative of `momentum_regressor`'s y and Phi along the state's
rate (`Symbols.state_rate`: v_b, the quaternion rate of the inertial w_b, dtheta, dnu), by CasADi's jtimes. This is
how codegen built the generated `regressor` before its closed form (codegen/identification.py: `regressor`); kept as
the test oracle of that closed form, an independent route to the same derivative (only y and Phi are shared).
"""

from __future__ import annotations

import casadi as ca

from spacecl.codegen.dynamics import Chain, Symbols
from spacecl.codegen.identification import momentum_regressor
from spacecl.codegen.spec import ModelSpec


def time_derivative(expr: ca.SX, sym: Symbols) -> ca.SX:
    """d expr / dt along (x, dx/dt), for an expression of (qb, theta, nu) of any shape."""
    rate = ca.jtimes(ca.vec(expr), sym.state, sym.state_rate)
    return ca.reshape(rate, expr.shape[0], expr.shape[1])


def regressor_by_ad(spec: ModelSpec) -> ca.Function:
    """(qb, theta, nu, dnu) -> (z, Psi) = d/dt (y, Phi), densified as the generated function's outputs."""
    sym = Symbols.make(spec.n)
    y, Phi = momentum_regressor(Chain(spec, sym))
    return ca.Function(f"{spec.name}_regressor_ad", [sym.qb, sym.theta, sym.nu, sym.dnu],
                       [ca.densify(time_derivative(y, sym)), ca.densify(time_derivative(Phi, sym))],
                       ["qb", "theta", "nu", "dnu"], ["z", "Psi"])
