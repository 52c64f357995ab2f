"""The C5-C6 multibody model: pinocchio kinematic tree plus force elements.

Kinematic tree (thesis 2.2, Figure 2.9): C6 is the fixed base (frame K6 =
pinocchio's world); a virtual spatial disc joint at the disc centre D is the
serial chain PX-PY-PZ-RX-RY-RZ, so the joint coordinates q are the disc
deflections (dr_x, dr_y, dr_z [m] along K6 axes, then Bryant angles phi_x,
phi_y, phi_z [rad], R = Rx Ry Rz); C5 hangs on the last joint with the mass and
inertia of Table 2.3. At q = 0, K5 is at its neutral pose r = (-2.8, 0, 17.4)
mm, Ry(-5.2 deg) in K6. Frames: K5, D, S5 (COG), every ligament insertion on
both vertebrae, every facet centre.

All element forces act on C5 and are summed as a spatial wrench about the K6
origin (world axes); generalized forces follow as tau = J^T w with pinocchio's
world joint Jacobian J, and the tangent stiffness is analytic (see
:meth:`Segment.evaluate`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from spinehil.errors import InputError
from vertebra_model import elements as el
from vertebra_model.facets import FACET_MODELS, ContactGeometry, FacetPair
from vertebra_model.parameters import SegmentParams, bryant_angles, load_params
from vertebra_model.spatial import cross, skew, sum_cross

ELEMENTS = ("disc", "ligaments", "facets")
JOINT_NAMES = ("disc_dx", "disc_dy", "disc_dz", "disc_phix", "disc_phiy", "disc_phiz")
LOAD_POINTS = ("K5", "D", "S5")
# Characteristic length [m] to put forces and moments on one scale (residuals).
L_CHAR = 0.01


def build_pinocchio_model(params: SegmentParams) -> pin.Model:
    """C6 fixed, PX-PY-PZ-RX-RY-RZ disc joint at D, C5 body (Table 2.3), frames.

    Gravity is off: the 49 N preload of the validation stands for the head and
    the segment's own weight (2.3 N) is not part of Moroney's loading.
    """
    R0 = params.R_K6_K5
    p_D0 = params.r_K6_K5 + R0 @ params.o_K5
    model = pin.Model()
    model.name = "C5-C6"
    model.gravity = pin.Motion.Zero()
    joints = (pin.JointModelPX(), pin.JointModelPY(), pin.JointModelPZ(),
              pin.JointModelRX(), pin.JointModelRY(), pin.JointModelRZ())
    parent = 0
    for k, (name, joint) in enumerate(zip(JOINT_NAMES, joints)):
        placement = pin.SE3(np.eye(3), p_D0) if k == 0 else pin.SE3.Identity()
        parent = model.addJoint(parent, joint, placement, name)
    X_J_K5 = pin.SE3(R0, -R0 @ params.o_K5)
    com_J = X_J_K5.act(params.com_K5)
    model.appendBodyToJoint(parent, pin.Inertia(params.mass, com_J, R0 @ params.inertia_com @ R0.T),
                            pin.SE3.Identity())

    def add(name: str, joint: int, placement: pin.SE3) -> None:
        model.addFrame(pin.Frame(name, joint, placement, pin.FrameType.OP_FRAME))

    add("K6", 0, pin.SE3.Identity())
    add("K5", parent, X_J_K5)
    add("D", parent, pin.SE3.Identity())
    add("S5", parent, pin.SE3(R0, com_J))
    for lig in params.ligaments:
        add(f"{lig.name}_K5", parent, pin.SE3(R0, X_J_K5.act(lig.p_K5)))
        add(f"{lig.name}_K6", 0, pin.SE3(np.eye(3), lig.p_K6))
    for side, bodies in params.facets.items():
        b5, b6 = bodies["C5"], bodies["C6"]
        add(f"facet_{side}_K5", parent, pin.SE3(R0 @ b5.rotation, X_J_K5.act(b5.centre)))
        add(f"facet_{side}_K6", 0, pin.SE3(b6.rotation, b6.centre))
    return model


@dataclass
class ExternalLoad:
    """A load on C5: force [N] with fixed K6 direction at a C5 point, plus a moment [Nm].

    ``point_J``: the point in the frame J of the last disc joint [m] (see
    :meth:`Segment.load_point_J`). Directions as thesis Table 2.1 (+F_x anterior
    shear, +M_y flexion).
    """

    force: np.ndarray
    moment: np.ndarray
    point_J: np.ndarray

    def scaled(self, lam: float) -> "ExternalLoad":
        return ExternalLoad(lam * self.force, lam * self.moment, self.point_J)

    def plus(self, other: "ExternalLoad") -> "ExternalLoad":
        if not np.allclose(self.point_J, other.point_J):
            raise InputError("loads at different points cannot be added")
        return ExternalLoad(self.force + other.force, self.moment + other.moment, self.point_J)


@dataclass
class Evaluation:
    """What :meth:`Segment.evaluate` computed at (q, v): forces on C5 and details.

    tau: generalized force on C5 (tissues plus external load) [N x3, Nm x3];
    stiffness: K = -d tau / d q (or None); J: world joint Jacobian of C5;
    wrench_points: wrench of all point forces about the K6 origin [N, Nm];
    force_scale: sum of element force magnitudes [N] (moments / L_CHAR) for
    relative residuals.
    """

    q: np.ndarray
    v: np.ndarray
    tau: np.ndarray
    tau_disc: np.ndarray
    stiffness: np.ndarray | None
    J: np.ndarray
    R_J: np.ndarray
    p_J: np.ndarray
    wrench_points: np.ndarray
    ligament_length: np.ndarray
    ligament_strain: np.ndarray
    ligament_force: np.ndarray
    ligament_failed: np.ndarray
    facets: list = field(default_factory=list)  # (side, ContactGeometry | None, force_N)
    force_scale: float = 0.0


class Segment:
    """A C5-C6 segment: parameters + pinocchio model/data + coal facet pairs.

    Built once; the hot path (:meth:`wrench`, :meth:`evaluate`) reuses the
    pinocchio ``data`` and coal shapes. ``facets``: "cylinder" (thesis 2.3.2)
    or "hyperellipsoid" (de Jager, eq. 2.2). ``elements``: which tissues act
    (a subset of "disc", "ligaments", "facets"), e.g. without the disc for the
    virtual tissues around an implant.
    """

    def __init__(self, params: SegmentParams | None = None, facets: str = "cylinder",
                 elements: tuple[str, ...] = ELEMENTS):
        if facets not in FACET_MODELS:
            raise InputError(f"facets={facets!r}: expected one of {', '.join(FACET_MODELS)}")
        unknown = set(elements) - set(ELEMENTS)
        if unknown:
            raise InputError(f"elements {sorted(unknown)}: expected a subset of {ELEMENTS}")
        self.params = params if params is not None else load_params()
        self.facet_model = facets
        self.elements = tuple(elements)
        p = self.params
        self.model = build_pinocchio_model(p)
        self.data = self.model.createData()
        self.jid = self.model.njoints - 1
        self.R0 = p.R_K6_K5
        self.p_D0 = p.r_K6_K5 + self.R0 @ p.o_K5
        self.p_J_K5 = -self.R0 @ p.o_K5
        self.lig_names = tuple(g.name for g in p.ligaments)
        self.lig_P_J = np.array([self.R0 @ g.p_K5 + self.p_J_K5 for g in p.ligaments])
        self.lig_P_K6 = np.array([g.p_K6 for g in p.ligaments])
        self.lig_l0 = np.array([g.l0 for g in p.ligaments])
        self.lig_curves = el.LigamentCurves(p.ligaments)
        self.facet_pairs = [
            FacetPair(side, facets, b["C5"], b["C6"], self.R0 @ b["C5"].rotation,
                      self.R0 @ b["C5"].centre + self.p_J_K5, self.p_D0,
                      p.contact.blending_C, p.contact.hyperellipsoid_order)
            for side, b in p.facets.items()
        ]
        self._use = {e: (e in self.elements) for e in ELEMENTS}

    # ------------------------------------------------------------ kinematics
    def load_point_J(self, name: str = "K5") -> np.ndarray:
        """A load point on C5 in frame J [m]: "K5" (origin), "D" (disc centre), "S5" (COG)."""
        if name not in LOAD_POINTS:
            raise InputError(f"load point {name!r}: expected one of {', '.join(LOAD_POINTS)}")
        fid = self.model.getFrameId(name)
        return self.model.frames[fid].placement.translation.copy()

    def load(self, force_N, moment_Nm, point: str = "K5") -> ExternalLoad:
        """An :class:`ExternalLoad` from force [N] and moment [Nm] in K6 axes at ``point``."""
        F, M = np.asarray(force_N, dtype=float), np.asarray(moment_Nm, dtype=float)
        for name, x in (("force", F), ("moment", M)):
            if x.shape != (3,) or not np.all(np.isfinite(x)):
                raise InputError(f"load {name} must be 3 finite numbers, got {x!r}")
        return ExternalLoad(F, M, self.load_point_J(point))

    def q_from_pose(self, R_K6_K5: np.ndarray, p_K6_K5: np.ndarray) -> np.ndarray:
        """Disc joint coordinates of a pose of K5 in K6 (inverse of the joint chain)."""
        R_J = R_K6_K5 @ self.R0.T
        p_J = p_K6_K5 - R_J @ self.p_J_K5
        return np.concatenate([p_J - self.p_D0, bryant_angles(R_J)])

    def pose_from_q(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pose (R, p [m]) of K5 in K6 at joint coordinates q, by pinocchio kinematics."""
        pin.forwardKinematics(self.model, self.data, q)
        M = self.data.oMi[self.jid]
        return M.rotation @ self.R0, M.rotation @ self.p_J_K5 + M.translation

    def displacement(self, q: np.ndarray) -> np.ndarray:
        """Motion of K5 from neutral: origin shift in K6 axes [m] and Bryant angles [rad].

        The rotation part R_K6_K5 R0^T is the Bryant rotation of the disc joint,
        so the angles equal q[3:].
        """
        _, p = self.pose_from_q(q)
        return np.concatenate([p - self.params.r_K6_K5, q[3:]])

    # ------------------------------------------------------------ forces
    def evaluate(self, q: np.ndarray, v: np.ndarray | None = None, tangent: bool = False,
                 load: ExternalLoad | None = None) -> Evaluation:
        """Generalized forces on C5 at joint coordinates q [m, rad] and rates v.

        tau = tau_disc(q, v) + J^T w, with w the spatial wrench (about the K6
        origin, K6 axes) of the ligament (eq. 2.1), facet (eqs. 2.4-2.6) and
        external point forces, J pinocchio's WORLD joint Jacobian. With
        ``tangent``, K = -d tau/d q (static part, v = 0 terms) is assembled
        analytically: K = K_disc - J^T D J - G(w), where D = dw/dX for a spatial
        displacement of C5 and G_ij = w . (J_j x J_i) (j < i) is the
        derivative of the world Jacobian of the serial chain. For facets the
        normal is held fixed and the migration of the blended point is left out
        (envelope theorem: the depth rate is the normal velocity of the witness).
        """
        v = np.zeros(6) if v is None else v
        model, data = self.model, self.data
        pin.computeJointJacobians(model, data, q)
        M = data.oMi[self.jid]
        R, t = M.rotation, M.translation
        J = pin.getJointJacobian(model, data, self.jid, pin.ReferenceFrame.WORLD)
        V = J @ v
        v0, om = V[:3], V[3:]
        w = np.zeros(6)
        D = np.zeros((6, 6)) if tangent else None
        scale = 0.0

        if self._use["disc"]:
            tau_disc = el.disc_generalized_force(q, v, self.params.disc)
            scale += float(np.abs(tau_disc[:3]).sum() + np.abs(tau_disc[3:]).sum() / L_CHAR)
        else:
            tau_disc = np.zeros(6)

        n_lig = len(self.lig_l0)
        lig_len, lig_eps = np.zeros(n_lig), np.zeros(n_lig)
        lig_F, lig_failed = np.zeros(n_lig), np.zeros(n_lig, dtype=bool)
        if self._use["ligaments"]:
            P = self.lig_P_J @ R.T + t
            d = self.lig_P_K6 - P
            lig_len = np.sqrt((d * d).sum(axis=1))
            u = d / lig_len[:, None]
            lig_eps = (lig_len - self.lig_l0) / self.lig_l0
            rate = -(u * (v0 + P @ skew(om).T)).sum(axis=1)
            lig_F, dF_dl, lig_failed = el.ligament_force(
                lig_eps, rate, self.lig_l0, self.lig_curves, self.params.b_l,
                self.params.ligament_damping_convention)
            f = lig_F[:, None] * u
            w[:3] += f.sum(axis=0)
            w[3:] += sum_cross(P, f)
            scale += float(lig_F.sum())
            if tangent:
                for i in np.flatnonzero(lig_F > 0.0):
                    uu = np.outer(u[i], u[i])
                    A = -(dF_dl[i] * uu + lig_F[i] / lig_len[i] * (np.eye(3) - uu))
                    D += _point_force_derivative(P[i], f[i], A, P[i])

        facet_out = []
        if self._use["facets"]:
            law = self.params.contact
            for pair in self.facet_pairs:
                g = pair.contact(R, t)
                if g is None:
                    facet_out.append((pair.side, None, 0.0))
                    continue
                n_u = g.depth_normal if g.depth_normal is not None else g.normal
                u_rate = -float(n_u @ (v0 + cross(om, g.witness_C5)))
                Fc, k = el.contact_force(g.depth, u_rate, law)
                f = Fc * g.normal
                w[:3] += f
                w[3:] += cross(g.point, f)
                scale += Fc
                facet_out.append((pair.side, g, Fc))
                if tangent:
                    D += _facet_force_derivative(g, f, Fc, k)

        if load is not None:
            p_L = R @ load.point_J + t
            w[:3] += load.force
            w[3:] += cross(p_L, load.force) + load.moment
            scale += float(np.linalg.norm(load.force) + np.linalg.norm(load.moment) / L_CHAR)
            if tangent:
                D += _point_force_derivative(p_L, load.force, np.zeros((3, 3)), p_L)

        tau = tau_disc + J.T @ w
        K = None
        if tangent:
            K = -J.T @ D @ J - _jacobian_derivative_term(J, w)
            if self._use["disc"]:
                K += np.diag(el.disc_stiffness(q, self.params.disc))
        return Evaluation(q=q, v=v, tau=tau, tau_disc=tau_disc, stiffness=K, J=J, R_J=R, p_J=t,
                          wrench_points=w, ligament_length=lig_len, ligament_strain=lig_eps,
                          ligament_force=lig_F, ligament_failed=lig_failed, facets=facet_out,
                          force_scale=scale)

    def wrench(self, R_K6_K5: np.ndarray, p_K6_K5: np.ndarray,
               twist: np.ndarray | None = None) -> np.ndarray:
        """Wrench the tissues exert on C5 at a relative pose and velocity (HIL hot path).

        R_K6_K5, p_K6_K5 [m]: pose of K5 in K6; twist: [v (K5 origin), omega] in K6
        axes [m/s, rad/s]. Returns [F (N), M (Nm)] about the K5 origin, K6 axes.
        """
        q = self.q_from_pose(R_K6_K5, p_K6_K5)
        if twist is None:
            ev = self.evaluate(q)
        else:
            pin.computeJointJacobians(self.model, self.data, q)
            J = pin.getJointJacobian(self.model, self.data, self.jid, pin.ReferenceFrame.WORLD)
            om = twist[3:]
            V0 = np.concatenate([twist[:3] + cross(p_K6_K5, om), om])
            ev = self.evaluate(q, np.linalg.solve(J, V0))
        w0 = np.linalg.solve(ev.J.T, ev.tau)
        return np.concatenate([w0[:3], w0[3:] - cross(p_K6_K5, w0[:3])])

    def elastic_energy(self, q: np.ndarray) -> float:
        """Elastic potential of disc springs, ligaments and facets [J] (for gradient checks).

        Exists where each element's force derives from a potential: the disc
        and ligament curves integrate piecewise; the facet law of eq. 2.5
        integrates in u (exactly conservative for the hyperellipsoid variant
        and for the cylinder variant without blending).
        """
        ev = self.evaluate(q)
        E = 0.0
        if self._use["disc"]:
            E += 0.5 * float(el.disc_stiffness(q, self.params.disc) @ (q * q))
        if self._use["ligaments"]:
            E += float(np.sum(self.lig_l0 * _ligament_energy_per_l0(ev.ligament_strain, self.lig_curves)))
        if self._use["facets"]:
            E += sum(el.contact_energy(g.depth, self.params.contact) for _, g, _ in ev.facets if g)
        return E


def _ligament_energy_per_l0(eps: np.ndarray, curves: el.LigamentCurves) -> np.ndarray:
    """Integral of F_el d(eps) from 0 to eps [N] per ligament (exact for the piecewise curve)."""
    out = np.zeros(len(eps))
    for i, e in enumerate(eps):
        if e > 0.0:
            xs = np.append(curves.eps[i][curves.eps[i] < e], e)
            out[i] = np.trapezoid(np.interp(xs, curves.eps[i], curves.F[i]), xs)  # plateau past C
    return out


def _point_force_derivative(p: np.ndarray, f: np.ndarray, A: np.ndarray,
                            w_point: np.ndarray) -> np.ndarray:
    """d(wrench about origin)/d(spatial displacement of C5) for a force f at point p.

    f changes as df = A dx(w_point), dx(x) = [I, -[x]x] delta the motion of a
    material point of C5; the arm moves with p: d(p x f) = -[f]x dp + [p]x df.
    """
    Pw = np.hstack([np.eye(3), -skew(w_point)])
    Pp = np.hstack([np.eye(3), -skew(p)])
    top = A @ Pw
    return np.vstack([top, -skew(f) @ Pp + skew(p) @ top])


def _facet_force_derivative(g: ContactGeometry, f: np.ndarray, F: float, k: float) -> np.ndarray:
    """d(wrench)/d(delta) of a facet force f = F(u) n at the contact point.

    The depth rate is the normal velocity of C5's witness point (envelope
    theorem). Where the geometry supplies the motion of normal and point
    (hyperellipsoids) they are used; otherwise the normal is held and the point
    moves rigidly with C5 (cylinders: the blending migration is left out).
    """
    n = g.normal
    nu = g.depth_normal if g.depth_normal is not None else n
    du = -nu @ np.hstack([np.eye(3), -skew(g.witness_C5)])
    top = k * np.outer(n, du)
    if g.dnormal is not None:
        top = top + F * g.dnormal
    dp = g.dpoint if g.dpoint is not None else np.hstack([np.eye(3), -skew(g.point)])
    return np.vstack([top, -skew(f) @ dp + skew(g.point) @ top])


def _jacobian_derivative_term(J: np.ndarray, w: np.ndarray) -> np.ndarray:
    """G_ij = w . (J_j x J_i) for j < i: d(J_i^T w)/dq_j of a serial chain at fixed w."""
    Jv, Jw = J[:3].T, J[3:].T  # (6, 3): column k -> joint k
    # motion cross product J_j x J_i = [w_j x v_i + v_j x w_i ; w_j x w_i]
    lin = np.cross(Jw[None, :, :], Jv[:, None, :]) + np.cross(Jv[None, :, :], Jw[:, None, :])
    ang = np.cross(Jw[None, :, :], Jw[:, None, :])
    G = lin @ w[:3] + ang @ w[3:]  # [i, j]
    return np.tril(G, k=-1)
