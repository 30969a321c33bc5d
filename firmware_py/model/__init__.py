"""Robot model: immutable parameters (:mod:`.params`) and allocation-free kernels
(:mod:`.kinematics`, :mod:`.dynamics`). :class:`RobotModel` bundles one parameter set with its
packed vectors for callers that want methods instead of kernels (offline code and tests)."""
from __future__ import annotations

import numpy as np

from firmware_py.model import dynamics as dyn
from firmware_py.model import kinematics as kin
from firmware_py.model.params import RobotParams, nominal, true_robot

__all__ = ["RobotModel", "RobotParams", "nominal", "true_robot", "dyn", "kin"]


class RobotModel:
    """A parameter set plus its packed kernel inputs ``p`` (RobotParams.vec) and ``theta``
    (lumped [A, B, C, G2, G3, I1]). Methods allocate their result unless ``out`` is given."""

    def __init__(self, params: RobotParams):
        self.params = params
        self.p = params.vec
        theta = np.empty(6)
        dyn.lumped(self.p, theta)
        theta.flags.writeable = False
        self.theta = theta

    def fk(self, q, out=None):
        out = np.empty(3) if out is None else out
        kin.forward_kinematics(self.p, np.asarray(q, float), out)
        return out

    def ik(self, x, elbow=kin.ELBOW_UP, out=None, margin=0.0):
        out = np.empty(3) if out is None else out
        return kin.inverse_kinematics(self.p, np.asarray(x, float), out, elbow, margin)

    def jacobian(self, q, out=None):
        out = np.empty((3, 3)) if out is None else out
        kin.jacobian(self.p, np.asarray(q, float), out)
        return out

    def jacobian_dot(self, q, qd, out=None):
        out = np.empty((3, 3)) if out is None else out
        kin.jacobian_dot(self.p, np.asarray(q, float), np.asarray(qd, float), out)
        return out

    def inertia(self, q, out=None):
        out = np.empty((3, 3)) if out is None else out
        dyn.inertia_lumped(self.theta, np.asarray(q, float), out)
        return out

    def bias(self, q, qd, out=None):
        """h = c(q, qd) + g(q)."""
        out = np.empty(3) if out is None else out
        dyn.bias_lumped(self.theta, np.asarray(q, float), np.asarray(qd, float), out)
        return out

    def gravity(self, q, out=None):
        return self.bias(q, np.zeros(3), out)

    def coriolis_matrix(self, q, qd, out=None):
        out = np.empty((3, 3)) if out is None else out
        dyn.coriolis_matrix_lumped(self.theta, np.asarray(q, float), np.asarray(qd, float), out)
        return out

    def friction(self, qd, v_eps=0.0, out=None):
        out = np.empty(3) if out is None else out
        dyn.friction(self.p, np.asarray(qd, float), float(v_eps), out)
        return out

    def inverse_dynamics(self, q, qd, qdd, out=None, with_friction=False):
        """tau = D qdd + h (+ tau_f)."""
        out = np.empty(3) if out is None else out
        dyn.computed_torque_lumped(self.theta, np.asarray(q, float), np.asarray(qd, float),
                                   np.asarray(qdd, float), out)
        if with_friction:
            out += self.friction(qd)
        return out

    def forward_dynamics(self, q, qd, tau, out=None, v_eps=0.0, d11_floor=0.0):
        out = np.empty(3) if out is None else out
        dyn.forward_dynamics_lumped(self.theta, self.p, np.asarray(q, float),
                                    np.asarray(qd, float), np.asarray(tau, float),
                                    float(v_eps), float(d11_floor), out)
        return out

    def kinetic_energy(self, q, qd):
        qd = np.asarray(qd, float)
        return 0.5 * qd @ self.inertia(q) @ qd

    def potential_energy(self, q):
        A, B, C, G2, G3, I1 = self.theta
        return G2 * np.sin(q[1]) + G3 * np.sin(q[1] + q[2])
