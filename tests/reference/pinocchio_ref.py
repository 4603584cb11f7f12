"""Independent reference dynamics for the free-floating chain of docs/conventions.md.

Two routes, used only by tests:

* ``PinocchioChain``: a Pinocchio model (free-flyer root at the base CoM, revolute joints),
  with every result mapped to the coordinates of docs/conventions.md.
* ``numpy_kinematics`` / ``numpy_kinetic_energy`` / ``numpy_momentum``: the recursion of docs/conventions.md
  written out in numpy.
* ``urdf_model``: the Pinocchio model of a URDF arm on a spacecraft base, read by Pinocchio's own URDF
  parser, for ``PinocchioChain.from_model``.

Coordinates (docs/conventions.md): qb = (r0, eta, eps) with a scalar-first quaternion, nu = (v_b, w_b, dtheta)
with v_b, w_b in the inertial frame, [0; tau] = H dnu/dt + c, momentum about the inertial origin.

A chain is a dict of numpy arrays: "mass" (n+1,), "a" (n+1,3) (row 0 unused), "b" (n+1,3)
(row n unused), "inertia" (n+1,3,3) about the CoM in the body frame, "axis" (n,3) unit joint
axes in frame i and optionally "rotation" (n,3,3), joint i's fixed rotation R_fixed,i in frame i-1
at theta = 0 (absent: identities), so that R_i = R_{i-1} R_fixed,i Rot(axis_i, theta_i).

Mapping to Pinocchio: its free-flyer velocity is the body-frame twist of the base CoM,
nu_pin = T nu with T = blkdiag(R0^T, R0^T, I_n), and its free-flyer acceleration is d(nu_pin)/dt
= T dnu + dT nu with dT nu = [-R0^T (w_b x v_b); 0; 0] (since dR0^T = -R0^T [w_b x]).
Power equivalence gives generalized forces Q = T^T Q_pin, hence H = T^T H_pin T and
c = T^T (nle_pin + H_pin dT nu).
"""

import numpy as np
import pinocchio as pin


def paper6dof_chain():
    """The Table 1 model ``paper6dof`` (joint axes z, y, y, z, x, y)."""

    def tensor(ixx, iyy, izz, ixy, ixz, iyz):
        return [[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]]

    return {
        "mass": np.array([400.0, 12.0, 10.0, 10.0, 8.0, 6.0, 30.0]),
        "a": np.array([[0, 0, 0], [0, 0, 0.150], [0.270, 0, -0.251], [0, 0, 0.150],
                       [0, 0, -0.350], [0, -0.034, 0], [-0.270, 0, 0.430]]),
        "b": np.array([[0.357, -0.010, 0.419], [0, 0, 0.150], [0.560, 0, -0.049], [0, 0, 0.150],
                       [0, 0, -0.700], [0, -0.066, 0], [0, 0, 0]]),
        "inertia": np.array([
            tensor(30, 28, 32, 0.260, 0.370, -0.290),
            tensor(0.510, 0.510, 0.200, 0, 0, 0),
            tensor(0.278, 1.811, 1.690, 0, 0.263, 0),
            tensor(0.420, 0.420, 0.150, 0, 0, 0),
            tensor(0.500, 0.500, 0.210, 0, 0, 0),
            tensor(0.330, 0.172, 0.260, 0, 0, 0),
            tensor(13.980, 16.780, 14.050, -0.690, 0.130, 0.510),
        ]),
        "axis": np.eye(3)[[2, 1, 1, 2, 0, 1]],
    }


def fixed_rotations(chain):
    """R_fixed,i of every joint, (n,3,3): the chain's "rotation", else identities."""
    return chain.get("rotation", np.broadcast_to(np.eye(3), (len(chain["axis"]), 3, 3)))


def quat_to_rot(quat):
    """R0 from the scalar-first quaternion (eta, eps), formula of docs/conventions.md."""
    eta, eps = quat[0], np.asarray(quat[1:])
    return (eta**2 - eps @ eps) * np.eye(3) + 2 * np.outer(eps, eps) + 2 * eta * skew(eps)


def skew(x):
    """Cross-product matrix: skew(x) @ y == cross(x, y)."""
    return np.array([[0, -x[2], x[1]], [x[2], 0, -x[0]], [-x[1], x[0], 0]])


def axis_rot(k, angle):
    """Rotation by ``angle`` about the unit axis ``k`` (Rodrigues)."""
    K = skew(k)
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


class PinocchioChain:
    """Pinocchio model of a chain dict; all methods take and return the coordinates of docs/conventions.md."""

    def __init__(self, chain):
        model = pin.Model()
        model.gravity = pin.Motion.Zero()
        parent = model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "base")
        model.appendBodyToJoint(parent, pin.Inertia(chain["mass"][0], np.zeros(3),
                                                    chain["inertia"][0]), pin.SE3.Identity())
        offset = chain["b"][0]  # from the CoM of the parent body to the next joint
        for i in range(1, len(chain["axis"]) + 1):
            parent = model.addJoint(parent, pin.JointModelRevoluteUnaligned(chain["axis"][i - 1]),
                                    pin.SE3(fixed_rotations(chain)[i - 1], offset), f"joint{i}")
            model.appendBodyToJoint(parent, pin.Inertia(chain["mass"][i], chain["a"][i],
                                                        chain["inertia"][i]), pin.SE3.Identity())
            offset = chain["a"][i] + chain["b"][i]
        self.set_model(model)

    @classmethod
    def from_model(cls, model):
        """A Pinocchio model whose root joint is a free flyer at the base CoM with the base's axes, followed by
        revolute joints only (built elsewhere, e.g. from a URDF)."""
        ref = cls.__new__(cls)
        ref.set_model(model)
        return ref

    def set_model(self, model):
        self.model, self.data, self.n = model, model.createData(), model.nv - 6

    def _q(self, qb, theta):
        """Pinocchio configuration [r0, eps, eta, theta] (scalar-last quaternion; an unbounded revolute joint, a
        URDF `continuous` one, takes (cos, sin) of its angle)."""
        joints = [np.array([angle]) if joint.nq == 1 else np.array([np.cos(angle), np.sin(angle)])
                  for joint, angle in zip(self.model.joints[2:], theta)]
        return np.concatenate([qb[:3], qb[4:7], qb[3:4], *joints])

    def _T(self, qb):
        """T(qb) with nu_pin = T nu (orthogonal)."""
        T = np.eye(6 + self.n)
        Rt = quat_to_rot(qb[3:7]).T
        T[:3, :3] = Rt
        T[3:6, 3:6] = Rt
        return T

    def _dT_nu(self, qb, nu):
        """dT/dt nu = [-R0^T (w_b x v_b); 0; 0]."""
        out = np.zeros(6 + self.n)
        out[:3] = -quat_to_rot(qb[3:7]).T @ np.cross(nu[3:6], nu[:3])
        return out

    def mass_matrix(self, qb, theta):
        """H(q), (6+n, 6+n)."""
        T = self._T(qb)
        return T.T @ pin.crba(self.model, self.data, self._q(qb, theta)) @ T

    def bias(self, qb, theta, nu):
        """c(q, nu), (6+n,), so that [0; tau] = H dnu + c."""
        q, T = self._q(qb, theta), self._T(qb)
        nle = pin.nonLinearEffects(self.model, self.data, q, T @ nu)
        Hpin = pin.crba(self.model, self.data, q)
        return T.T @ (nle + Hpin @ self._dT_nu(qb, nu))

    def forward_dynamics(self, qb, theta, nu, tau):
        """dnu/dt under joint torques tau (n,) and no external wrench, via ABA."""
        T = self._T(qb)
        tau_pin = np.concatenate([np.zeros(6), tau])  # T^-T [0; tau] = [0; tau]
        a_pin = pin.aba(self.model, self.data, self._q(qb, theta), T @ nu, tau_pin)
        return T.T @ (a_pin - self._dT_nu(qb, nu))  # T is orthogonal: T^-1 = T^T

    def momentum(self, qb, theta, nu):
        """(P, L): total linear momentum and angular momentum about the inertial origin."""
        q = self._q(qb, theta)
        hg = pin.computeCentroidalMomentum(self.model, self.data, q, self._T(qb) @ nu)
        com = pin.centerOfMass(self.model, self.data, q)
        return hg.linear.copy(), hg.angular + np.cross(com, hg.linear)

    def kinetic_energy(self, qb, theta, nu):
        """Total kinetic energy."""
        return pin.computeKineticEnergy(self.model, self.data, self._q(qb, theta),
                                        self._T(qb) @ nu)

    def com_positions(self, qb, theta):
        """CoM positions r_i in the inertial frame, (n+1, 3)."""
        pin.forwardKinematics(self.model, self.data, self._q(qb, theta))
        return np.array([self.data.oMi[i].act(self.model.inertias[i].lever)
                         for i in range(1, self.n + 2)])


def numpy_kinematics(chain, qb, theta, nu):
    """The recursion of docs/conventions.md: CoM positions r, CoM velocities dr, angular velocities w and
    attitudes R of all bodies, in the inertial frame."""
    n = len(chain["axis"])
    R = np.empty((n + 1, 3, 3))
    r, dr, w = np.empty((n + 1, 3)), np.empty((n + 1, 3)), np.empty((n + 1, 3))
    R[0], r[0], dr[0], w[0] = quat_to_rot(qb[3:7]), qb[:3], nu[:3], nu[3:6]
    for i in range(1, n + 1):
        k = chain["axis"][i - 1]
        lb = R[i - 1] @ chain["b"][i - 1]
        p, dp = r[i - 1] + lb, dr[i - 1] + np.cross(w[i - 1], lb)
        R[i] = R[i - 1] @ fixed_rotations(chain)[i - 1] @ axis_rot(k, theta[i - 1])
        w[i] = w[i - 1] + R[i] @ k * nu[5 + i]
        la = R[i] @ chain["a"][i]
        r[i], dr[i] = p + la, dp + np.cross(w[i], la)
    return {"r": r, "dr": dr, "w": w, "R": R}


def _world_inertias(chain, R):
    """Body inertias about their CoMs, rotated to the inertial frame."""
    return np.einsum("kij,kjl,kml->kim", R, chain["inertia"], R)


def numpy_kinetic_energy(chain, qb, theta, nu):
    """Total kinetic energy from ``numpy_kinematics``."""
    kin = numpy_kinematics(chain, qb, theta, nu)
    I = _world_inertias(chain, kin["R"])
    return 0.5 * (chain["mass"] @ np.sum(kin["dr"]**2, axis=1)
                  + np.einsum("ki,kij,kj->", kin["w"], I, kin["w"]))


def numpy_momentum(chain, qb, theta, nu):
    """(P, L) about the inertial origin from ``numpy_kinematics``."""
    kin = numpy_kinematics(chain, qb, theta, nu)
    I = _world_inertias(chain, kin["R"])
    p = chain["mass"][:, None] * kin["dr"]
    return p.sum(axis=0), (np.einsum("kij,kj->i", I, kin["w"])
                           + np.cross(kin["r"], p).sum(axis=0))


def urdf_model(path, tip, base, target):
    """The free-floating Pinocchio model of a URDF arm mounted on a spacecraft, in our coordinates.

    Pinocchio reads the URDF (its own parser) with a free-flyer root; every joint off the chain from the root to
    `tip` is locked at its neutral position (buildReducedModel merges those bodies); the target (mass, com and
    inertia in the tip frame) is appended to the tip frame's joint and the spacecraft (mass, inertia about its CoM;
    the URDF root's pose `mount` = (xyz, rpy) in its frame) to the free flyer. Then the free flyer's frame is moved
    to the composite CoM with the spacecraft's axes: the PinocchioChain coordinate map holds as it does for a chain.
    """
    model = pin.buildModelFromUrdf(str(path), pin.JointModelFreeFlyer())
    model.gravity = pin.Motion.Zero()
    tip_frame = model.frames[model.getFrameId(tip)]
    chain, joint = set(), tip_frame.parentJoint
    while joint > 0:
        chain.add(joint)
        joint = model.parents[joint]
    locked = [j for j in range(2, model.njoints) if j not in chain]
    model = pin.buildReducedModel(model, locked, pin.neutral(model))
    tip_frame = model.frames[model.getFrameId(tip)]
    model.appendBodyToJoint(tip_frame.parentJoint, pin.Inertia(target["mass"], np.array(target["com"]),
                                                               np.array(target["inertia"])), tip_frame.placement)
    mount = pin.SE3(pin.rpy.rpyToMatrix(*base["mount"]["rpy"]), np.array(base["mount"]["xyz"]))
    model.appendBodyToJoint(1, pin.Inertia(base["mass"], np.zeros(3), np.array(base["inertia"])), mount.inverse())
    new_frame = pin.SE3(mount.rotation.T, model.inertias[1].lever)     # in the root link's frame
    model.inertias[1] = model.inertias[1].se3Action(new_frame.inverse())
    for j in range(2, model.njoints):
        if model.parents[j] == 1:
            model.jointPlacements[j] = new_frame.inverse() * model.jointPlacements[j]
    return model
