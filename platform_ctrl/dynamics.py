"""Rigid-body dynamics of the moving platform with pinocchio (for the simulated rig).

The platform is one rigid body on a free-flyer joint in K0 (gravity -z), with
the mass, inertia and centre of mass of the parameter file. Its joint frame is
KP. Leg forces act along the legs at the platform joints B_i; an external
wrench (the specimen's) acts at the TCP. Legs are massless (their mass is not
given in the thesis); the spherical and universal joints are frictionless.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from platform_ctrl import kinetostatics as ks
from platform_ctrl.geometry import PlatformGeometry


class PlatformDynamics:
    """pinocchio model + data of the moving platform, built once."""

    def __init__(self, g: PlatformGeometry):
        self.g = g
        model = pin.Model()
        model.name = "hexaspine_platform"
        jid = model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "platform")
        model.appendBodyToJoint(jid, pin.Inertia(g.mass, g.com_P, g.inertia), pin.SE3.Identity())
        model.addFrame(pin.Frame("TCP", jid, pin.SE3(np.eye(3), np.array([0.0, 0.0, g.h_EE])),
                                 pin.FrameType.OP_FRAME))
        self.model, self.data, self.jid = model, model.createData(), jid

    def configuration(self, R_EE: np.ndarray, p_EE: np.ndarray) -> np.ndarray:
        """Free-flyer configuration (KP position, quaternion) of the TCP pose (R, p)."""
        p_P = p_EE - self.g.h_EE * R_EE[:, 2]
        return pin.SE3ToXYZQUAT(pin.SE3(R_EE, p_P))

    def tcp_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        M = pin.XYZQUATToSE3(q)
        return M.rotation, M.translation + self.g.h_EE * M.rotation[:, 2]

    def acceleration(self, q: np.ndarray, v: np.ndarray, Q_legs: np.ndarray,
                     w_ext_EE: np.ndarray | None = None) -> np.ndarray:
        """Free-flyer acceleration [m/s^2, rad/s^2] (local frame) by ABA.

        Q_legs: pushing leg forces [N]; w_ext_EE: wrench on the platform at the
        TCP in K0 axes [N, Nm] (e.g. the specimen's reaction).
        """
        R, p = self.tcp_pose(q)
        w = ks.wrench_of_leg_forces(self.g, R, p, Q_legs)        # at the TCP, K0 axes
        if w_ext_EE is not None:
            w = w + np.asarray(w_ext_EE, dtype=float)
        # to the joint frame KP, local axes: f = R^T F, m = R^T (M + (p_EE - p_P) x F)
        arm = self.g.h_EE * R[:, 2]
        f_loc = R.T @ w[:3]
        m_loc = R.T @ (w[3:] + np.cross(arm, w[:3]))
        return pin.aba(self.model, self.data, q, v, np.concatenate([f_loc, m_loc]))

    def step(self, q: np.ndarray, v: np.ndarray, a: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Semi-implicit Euler on the Lie group (pin.integrate)."""
        v = v + dt * a
        return pin.integrate(self.model, q, v * dt), v
