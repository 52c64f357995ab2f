"""Cervical disc implants for biofidelic HIL tests of C5-C6, and their static load sharing.

In a biofidelic implant test the platform carries the real implant between the
vertebra mounts and the model supplies only the virtual tissues that surround
it: ligaments and facets, ``Segment(disc=False)`` (the thesis's motivation,
chapter 1: "hardware-in-the-loop testing of spinal implants"). This module
holds model stand-ins for two implant families, so the test can be predicted
before it is run, and the static solver that predicts it:

- :class:`BallSocketImplant`: a constrained metal-on-polyethylene ball and
  socket (ProDisc-C-like): a fixed centre of rotation in C6, translations
  held by a stiff, unilateral (non-captive) cup contact, rotations free but
  for Coulomb friction in the articulation (rate-independent bristle model,
  so static friction holds in statics);
- :class:`ElastomericDisc`: a 6-DOF elastomeric disc (M6-C-like): linear 6x6
  stiffness about the implanted pose plus viscous damping;
- :func:`implanted_equilibrium` / :func:`intact_equilibrium`: the static pose
  of C5 where tissues, implant (or disc) and an external load balance, with
  the wrench each element carries; :func:`load_sharing_report` tabulates
  intact vs both implants for the Moroney moment cases.

Conventions, as :meth:`Segment.wrench`: SI units; the pose of C5 is that of
K5 in K6 (``R_K6_K5``, ``p_K6_K5`` [m]); a twist is [v of the K5 origin
(m/s), omega (rad/s)] in K6 axes; a wrench is [F (N), M (Nm)] exerted ON C5,
the moment about the K5 origin, K6 axes. The parameter values and where they
come from are in docs/implants.md (with the reasons for those no source gave).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import Any, Sequence

import numpy as np
import pinocchio as pin
from numba import njit

from spinehil.core.errors import InputError, SolverError
from spinehil.core.spatial import cross, so3_exp, so3_left_jacobian_inv, so3_log, transport
from vertebra_model.model import L_CHAR, ExternalLoad, Segment
from vertebra_model.statics import damped_newton, load_curve, out_of_range, solve_equilibrium

DEG = math.pi / 180.0

# ----------------------------------------------------------------- parameters (SI)
# Ball and socket (docs/implants.md, "Ball and socket").
# Values without a source are chosen, with the reasons, in the tables of docs/implants.md.
BALL_COR_BELOW_DISC_CENTRE_M = 4.0e-3   # COR 4 mm below D along K6 z, in C6's body (chosen)
BALL_CONTACT_STIFFNESS_N_PER_M = 1.0e7  # a ~1 mm UHMWPE lining, E A / t (chosen)
BALL_CONTACT_DAMPING_NS_PER_M = 300.0   # as the facet contact, b_f (thesis 2.2.2)
BALL_FRICTION_COEFFICIENT = 0.08        # CoCr on UHMWPE, lubricated: 0.065-0.099 (docs/implants.md)
BALL_RADIUS_M = 6.0e-3                  # ball radius of a cervical ball-and-socket disc (chosen)
BALL_STICK_ANGLE_RAD = 1.0e-3           # pre-sliding (bristle) angle scale, 0.057 deg (chosen)
SLIP_FACTOR = 3.0                       # the bristle slips at 3 stick angles: tanh(3) = 99.5 % of mu F R
SEATED_OFFSET_M = 0.5e-3                # beyond this socket-ball offset the socket is off its seat (report)

# Elastomeric disc (docs/implants.md, "Elastomeric disc").
ELASTO_AXIAL_N_PER_M = 600e3            # Dahl et al. 2011: PU nucleus, quasi-static 598 +- 23 N/mm
ELASTO_SHEAR_N_PER_M = 50e3             # ~ the natural disc's shear (Table 2.4: 50-73 N/mm; chosen)
ELASTO_BENDING_NM_PER_RAD = 0.3 / DEG   # 0.3 Nm/deg, in Table 2.4's range (0.21-0.33; chosen)
ELASTO_TORSION_NM_PER_RAD = 0.3 / DEG   # 0.3 Nm/deg (Table 2.4 AR: 0.42; chosen)
ELASTO_DAMPING_NS_PER_M = 1000.0        # as the thesis disc, b_r (de Jager)
ELASTO_DAMPING_NMS_PER_RAD = 1.5        # as the thesis disc, b_phi (de Jager)

LIGAMENT_GROUPS = ("ALL", "PLL", "FL", "ISL", "CL")
NEWTON_TOL = 1e-10


# ----------------------------------------------------------------- small helpers


@njit(cache=True)
def _not_rotation(R) -> bool:
    """True if R is not orthonormal to 1e-6 or not right-handed."""
    for i in range(3):
        for j in range(3):
            d = R[0, i] * R[0, j] + R[1, i] * R[1, j] + R[2, i] * R[2, j] - (1.0 if i == j else 0.0)
            if abs(d) > 1e-6:
                return True
    det = (R[0, 0] * (R[1, 1] * R[2, 2] - R[1, 2] * R[2, 1]) - R[0, 1] * (R[1, 0] * R[2, 2] - R[1, 2] * R[2, 0])
           + R[0, 2] * (R[1, 0] * R[2, 1] - R[1, 1] * R[2, 0]))
    return det < 0.0


def _check_pose(R: np.ndarray, p: np.ndarray, twist: np.ndarray | None, where: str):
    R = np.asarray(R, dtype=float)
    p = np.asarray(p, dtype=float)
    if R.shape != (3, 3) or p.shape != (3,):
        raise InputError(f"{where}: pose must be R (3, 3) and p (3,), got {R.shape} and {p.shape}")
    if not math.isfinite(R.sum() + p.sum()):
        raise InputError(f"{where}: non-finite pose (p = {p})")
    if _not_rotation(R):
        raise InputError(f"{where}: R is not a rotation matrix (|R^T R - I| > 1e-6 or det < 0)")
    if twist is not None:
        twist = np.asarray(twist, dtype=float)
        if twist.shape != (6,) or not math.isfinite(twist.sum()):
            raise InputError(f"{where}: twist must be 6 finite numbers [m/s, rad/s], got {twist!r}")
    return R, p, twist


def _positive(name: str, value: float, unit: str, allow_zero: bool = False) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} = {value!r}: expected a number [{unit}]") from None
    if not math.isfinite(x) or x < 0.0 or (x == 0.0 and not allow_zero):
        need = ">= 0" if allow_zero else "> 0"
        raise InputError(f"{name} = {value!r} {unit}: must be finite and {need}")
    return x


def _spd_matrix(name: str, value, unit: str, definite: bool) -> np.ndarray:
    """A 6-vector (diagonal) or a symmetric 6x6 matrix; positive (semi)definite, else InputError."""
    A = np.asarray(value, dtype=float)
    if A.shape == (6,):
        A = np.diag(A)
    if A.shape != (6, 6) or not np.all(np.isfinite(A)):
        raise InputError(f"{name}: expected 6 numbers (diagonal) or a finite 6x6 matrix [{unit}], "
                         f"got shape {A.shape}")
    if np.abs(A - A.T).max() > 1e-9 * max(np.abs(A).max(), 1e-300):
        raise InputError(f"{name}: the 6x6 matrix must be symmetric (a potential / a dissipation)")
    lo = float(np.linalg.eigvalsh(A).min())
    if (definite and lo <= 0.0) or lo < -1e-12 * np.abs(A).max():
        raise InputError(f"{name}: must be positive {'definite' if definite else 'semidefinite'} "
                         f"(smallest eigenvalue {lo:.3g})")
    return A


# ----------------------------------------------------------------- reference pose

@lru_cache(maxsize=4)
def _intact_unloaded_pose(facets: str) -> tuple[np.ndarray, np.ndarray]:
    seg = Segment(facets=facets)
    eq = solve_equilibrium(seg, seg.load(np.zeros(3), np.zeros(3)))
    return seg.pose_from_q(eq.q)


def intact_reference_pose(segment: Segment | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The implanted neutral pose: the intact segment's unloaded equilibrium (R, p [m] of K5 in K6).

    An implant is inserted at the pose the intact segment rests in without
    load (docs/implants.md, "Reference pose"; docs/vertebra_model.md item 9:
    x = -0.30 mm, z = +0.02 mm, phi_y = -0.12 deg from the thesis neutral
    pose). ``segment``: the intact segment (default: the default parameter
    set, cylinder facets; cached).
    """
    if segment is None:
        R, p = _intact_unloaded_pose("cylinder")
        return R.copy(), p.copy()
    if "disc" not in segment.elements:
        raise InputError("intact_reference_pose: the segment has no disc; pass the intact segment")
    eq = solve_equilibrium(segment, segment.load(np.zeros(3), np.zeros(3)))
    return segment.pose_from_q(eq.q)


def _reference(reference, where: str) -> tuple[np.ndarray, np.ndarray]:
    if reference is None:
        return intact_reference_pose()
    try:
        R, p = reference
    except (TypeError, ValueError):
        raise InputError(f"{where}: reference must be (R_K6_K5, p_K6_K5)") from None
    R, p, _ = _check_pose(R, p, None, f"{where} reference")
    return R.copy(), p.copy()


def _disc_centre(R_ref: np.ndarray, p_ref: np.ndarray) -> np.ndarray:
    """Disc centre D [m, K6] of C5 at the reference pose (o_K5 of the default parameters)."""
    seg_o = _default_o_K5()
    return p_ref + R_ref @ seg_o


@lru_cache(maxsize=1)
def _default_o_K5() -> np.ndarray:
    from vertebra_model.parameters import load_params
    return load_params().o_K5.copy()


# ----------------------------------------------------------------- elastomeric disc

def elastomeric_wrench(R_K6_K5: np.ndarray, p_K6_K5: np.ndarray, twist: np.ndarray | None,
                       R_ref: np.ndarray, p_ref: np.ndarray, centre_ref: np.ndarray,
                       stiffness: np.ndarray, damping: np.ndarray) -> np.ndarray:
    """Wrench [F (N), M (Nm) about the K5 origin, K6 axes] a linear 6-DOF elastic disc exerts on C5.

    Deflection x = [d; theta]: d [m] the displacement of the C5 material point
    c that sits at ``centre_ref`` in the reference pose (R_ref, p_ref), theta
    [rad] the rotation vector of R R_ref^T (K6 axes). Potential
    E = 1/2 x^T K x (``stiffness`` 6x6, N/m, N, Nm/rad, about the centre in
    K6 axes: the stiffness-matrix description of a spinal segment, Panjabi,
    Brand & White 1976, J Biomech 9:185, applied to the device); the elastic
    wrench at c is its exact work conjugate: F = -dE/dd,
    M_c = -J_l^-T(theta) dE/dtheta (J_l: left Jacobian of SO(3)), so the
    element is conservative at any rotation and equals -K x to first order.
    Damping: -B [v_c; omega] (``damping`` 6x6, Ns/m, Nms/rad) with v_c the
    velocity of c. Finally M_K5 = M_c + (c - p) x F. Values: docs/implants.md.
    """
    has_twist = twist is not None
    w = _elastomeric_kernel(R_K6_K5, p_K6_K5, twist if has_twist else _ZERO6, has_twist,
                            R_ref, p_ref, centre_ref, stiffness, damping)
    if not np.all(np.isfinite(w)):
        raise InputError("elastomeric disc: the pose is turned by ~180 deg from the reference (out of range)")
    return w


_ZERO6 = np.zeros(6)


@njit(cache=True)
def _elastomeric_kernel(R, p, twist, has_twist, R_ref, p_ref, centre_ref, K, B):
    c_K5 = R_ref.T @ (centre_ref - p_ref)
    arm = R @ c_K5
    c = arm + p
    theta = so3_log(R @ R_ref.T)
    x = np.empty(6)
    x[:3] = c - centre_ref
    x[3:] = theta
    g = K @ x
    F = -g[:3]
    M = -(so3_left_jacobian_inv(theta).T @ g[3:])
    if has_twist:
        vx = np.empty(6)
        vx[:3] = twist[:3] + cross(twist[3:], arm)
        vx[3:] = twist[3:]
        f_d = B @ vx
        F = F - f_d[:3]
        M = M - f_d[3:]
    out = np.empty(6)
    out[:3] = F
    out[3:] = M + cross(arm, F)
    return out


@dataclass(eq=False)
class ElastomericDisc:
    """A 6-DOF elastomeric disc (M6-C-like): linear 6x6 stiffness about the implanted pose, viscous damping.

    SI parameters (defaults: module constants, docs/implants.md): ``k_axial``
    [N/m] along K6 z, ``k_shear`` [N/m] along K6 x and y, ``k_bending`` [Nm/rad]
    about K6 x and y, ``k_torsion`` [Nm/rad] about K6 z, ``b_translation``
    [Ns/m], ``b_rotation`` [Nms/rad]; or full symmetric ``stiffness`` /
    ``damping`` 6x6 matrices (order x, y, z, rx, ry, rz, about the centre)
    that override the scalars. ``reference``: the implanted pose (R, p) of K5
    in K6 (default: :func:`intact_reference_pose`); ``centre``: the disc
    centre in K6 at that pose [m] (default: the model's disc centre D).
    Stateless; :func:`elastomeric_wrench` is the pure function.
    """

    k_axial: float = ELASTO_AXIAL_N_PER_M
    k_shear: float = ELASTO_SHEAR_N_PER_M
    k_bending: float = ELASTO_BENDING_NM_PER_RAD
    k_torsion: float = ELASTO_TORSION_NM_PER_RAD
    b_translation: float = ELASTO_DAMPING_NS_PER_M
    b_rotation: float = ELASTO_DAMPING_NMS_PER_RAD
    stiffness: np.ndarray | None = None
    damping: np.ndarray | None = None
    reference: tuple[np.ndarray, np.ndarray] | None = None
    centre: np.ndarray | None = None
    name: str = "elastomeric"

    def __post_init__(self):
        if self.stiffness is None:
            k = [_positive(n, getattr(self, n), u) for n, u in
                 (("k_axial", "N/m"), ("k_shear", "N/m"), ("k_bending", "Nm/rad"), ("k_torsion", "Nm/rad"))]
            self.stiffness = np.diag([k[1], k[1], k[0], k[2], k[2], k[3]])
        else:
            self.stiffness = _spd_matrix("stiffness", self.stiffness, "N/m, N, Nm/rad", definite=True)
        if self.damping is None:
            bt = _positive("b_translation", self.b_translation, "Ns/m", allow_zero=True)
            br = _positive("b_rotation", self.b_rotation, "Nms/rad", allow_zero=True)
            self.damping = np.diag([bt, bt, bt, br, br, br])
        else:
            self.damping = _spd_matrix("damping", self.damping, "Ns/m, Ns, Nms/rad", definite=False)
        self.R_ref, self.p_ref = _reference(self.reference, "ElastomericDisc")
        self.reference = (self.R_ref, self.p_ref)
        self.centre = _centre(self.centre, _disc_centre(self.R_ref, self.p_ref), "ElastomericDisc")

    state = None          # stateless
    initial_state = None

    def reset(self) -> None:
        """Nothing to reset (the disc has no internal state)."""

    def static_wrench(self, R_K6_K5, p_K6_K5, state=None) -> tuple[np.ndarray, None]:
        """(wrench at rest [N, Nm about K5, K6 axes], state) without changing the implant."""
        return elastomeric_wrench(R_K6_K5, p_K6_K5, None, self.R_ref, self.p_ref, self.centre,
                                  self.stiffness, self.damping), None

    def wrench(self, R_K6_K5, p_K6_K5, twist=None) -> np.ndarray:
        """Wrench the disc exerts on C5 [N, Nm about the K5 origin, K6 axes] (HIL call)."""
        R, p, twist = _check_pose(R_K6_K5, p_K6_K5, twist, "ElastomericDisc.wrench")
        return elastomeric_wrench(R, p, twist, self.R_ref, self.p_ref, self.centre,
                                  self.stiffness, self.damping)

    def elastic_energy(self, R_K6_K5, p_K6_K5) -> float:
        """E = 1/2 x^T K x [J] at a pose (the potential of :func:`elastomeric_wrench`)."""
        R, p, _ = _check_pose(R_K6_K5, p_K6_K5, None, "ElastomericDisc.elastic_energy")
        x = self.deflection(R, p)
        return 0.5 * float(x @ self.stiffness @ x)

    def deflection(self, R_K6_K5, p_K6_K5) -> np.ndarray:
        """x = [d (m), theta (rad)]: centre displacement and rotation vector from the reference, K6 axes."""
        c = R_K6_K5 @ (self.R_ref.T @ (self.centre - self.p_ref)) + p_K6_K5
        return np.concatenate([c - self.centre, so3_log(R_K6_K5 @ self.R_ref.T)])

    def centre_now(self, R_K6_K5, p_K6_K5) -> np.ndarray:
        """Where the C5 material point at the disc centre is at this pose [m, K6]."""
        return R_K6_K5 @ (self.R_ref.T @ (self.centre - self.p_ref)) + p_K6_K5


def _centre(value, default: np.ndarray, where: str) -> np.ndarray:
    if value is None:
        return default.copy()
    c = np.asarray(value, dtype=float)
    if c.shape != (3,) or not np.all(np.isfinite(c)):
        raise InputError(f"{where}: centre must be 3 finite numbers [m] in K6, got {value!r}")
    if np.abs(c).max() > 0.05:
        raise InputError(f"{where}: centre {c.tolist()} m is more than 50 mm from K6: give it in metres")
    return c.copy()


# ----------------------------------------------------------------- ball and socket

@njit(cache=True)
def cup_contact_tensor(a, u):
    """T = integral of n n^T dOmega over the part of a hemispherical cup (axis a) that a push u meets.

    The socket is a hemisphere {n : n.a >= 0} of unit normals; pushed by
    delta = |delta| u into the ball, its lining is compressed where n.u > 0:
    the lune {n.a >= 0, n.u >= 0} of dihedral angle pi - gamma (gamma the angle
    between a and u). In the frame e1 = a, e3 = a x u / |a x u|, e2 = e3 x e1,
    n = (sin t cos s, sin t sin s, cos t) over s in [gamma - pi/2, pi/2]:
    T11 = 4/3 (phi/2 + sin 2g/4), T22 = 4/3 (phi/2 - sin 2g/4),
    T12 = 4/3 sin^2 g / 2, T33 = 2/3 phi, phi = pi - gamma. T = 2 pi/3 I for a
    push along the axis, 0 for a pure lift-off; continuous in between.
    """
    c = min(1.0, max(-1.0, a[0] * u[0] + a[1] * u[1] + a[2] * u[2]))
    e3 = cross(a, u)
    s = math.sqrt(e3[0] * e3[0] + e3[1] * e3[1] + e3[2] * e3[2])
    if s < 1e-12:
        return (2.0 * math.pi / 3.0) * np.eye(3) if c > 0.0 else np.zeros((3, 3))
    g = math.atan2(s, c)
    phi = math.pi - g
    e3 = e3 / s
    e2 = cross(e3, a)
    t11 = 4.0 / 3.0 * (0.5 * phi + 0.25 * math.sin(2.0 * g))
    t22 = 4.0 / 3.0 * (0.5 * phi - 0.25 * math.sin(2.0 * g))
    t12 = 4.0 / 3.0 * 0.5 * math.sin(g) ** 2
    t33 = 2.0 / 3.0 * phi
    E = np.empty((3, 3))
    E[:, 0], E[:, 1], E[:, 2] = a, e2, e3
    D = np.zeros((3, 3))
    D[0, 0], D[0, 1], D[1, 0], D[1, 1], D[2, 2] = t11, t12, t12, t22, t33
    return E @ D @ E.T


def ball_socket_wrench(R_K6_K5: np.ndarray, p_K6_K5: np.ndarray, twist: np.ndarray | None,
                       R_ref: np.ndarray, p_ref: np.ndarray, centre: np.ndarray, axis_ref: np.ndarray,
                       k_contact: float, b_contact: float, mu: float, radius: float,
                       stick_angle: float, anchor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Wrench of a ball-and-socket disc on C5 [N, Nm about K5, K6 axes] and the new friction anchor.

    The ball's centre ``centre`` [m, K6] is fixed in C6; the socket, a
    hemispherical cup on C5 with axis ``axis_ref`` (K6 axes at the reference
    pose; it turns with C5), is centred on the C5 material point c that
    coincides with the ball centre at the reference pose (R_ref, p_ref).
    Contact: an elastic-foundation (Winkler) lining, pressure proportional to
    the local penetration delta . n over the compressed part of the cup
    (delta = centre - c), integrated in closed form (:func:`cup_contact_tensor`):
    F_el = k (3 / 2 pi) T delta, so ``k_contact`` [N/m] is the stiffness of a
    push along the cup axis, a sideways push meets k/2 (and lifts the cup), a
    pull-off meets nothing (the socket lifts off the ball: the joint is not
    captive). Damping the same way, -b (3 / 2 pi) T v_c [Ns/m]. The lining's
    forces act along the cup normals, through c. Rotations are resisted only
    by Coulomb friction of magnitude mu |F_el| R_ball (F_el the resultant
    normal force), modelled as a rate-independent bristle (elasto-plastic
    friction, Dupont et al. 2002, IEEE TAC 47(5):787): theta = log(Q A^T),
    Q = R R_ref^T the rotation from the reference and A the anchor,
    M_f = -mu |F_el| R tanh(|theta| / stick_angle) theta / |theta|; when
    |theta| exceeds 3 stick angles the anchor follows (slip) so that |theta|
    stays there (99.5 % of the Coulomb moment). So friction sticks below
    mu |F| R and slips at it along any pose path, with no time step.
    Returns (wrench, anchor after this pose).
    """
    has_twist = twist is not None
    anchor = np.ascontiguousarray(anchor, dtype=float)
    w, new_anchor = _ball_socket_kernel(R_K6_K5, p_K6_K5, twist if has_twist else _ZERO6, has_twist, R_ref,
                                        p_ref, centre, axis_ref, k_contact, b_contact, mu, radius,
                                        stick_angle, anchor)
    if not np.all(np.isfinite(w)):
        raise InputError("ball and socket: the pose is turned by ~180 deg from the friction anchor (out of range)")
    return w, new_anchor


@njit(cache=True)
def _ball_socket_kernel(R_K6_K5, p_K6_K5, twist, has_twist, R_ref, p_ref, centre, axis_ref, k_contact,
                        b_contact, mu, radius, stick_angle, anchor):
    c_K5 = R_ref.T @ (centre - p_ref)
    arm = R_K6_K5 @ c_K5
    c = arm + p_K6_K5
    delta = centre - c
    n_delta = math.sqrt(delta[0] * delta[0] + delta[1] * delta[1] + delta[2] * delta[2])
    Q = R_K6_K5 @ R_ref.T
    if n_delta > 0.0:
        T = cup_contact_tensor(Q @ axis_ref, delta / n_delta)
        F_el = (1.5 / math.pi * k_contact) * (T @ delta)
    else:
        T, F_el = np.zeros((3, 3)), np.zeros(3)
    F = F_el
    if has_twist and b_contact > 0.0:
        F = F_el - (1.5 / math.pi * b_contact) * (T @ (twist[:3] + cross(twist[3:], arm)))
    theta = so3_log(Q @ anchor.T)
    a = math.sqrt(theta[0] * theta[0] + theta[1] * theta[1] + theta[2] * theta[2])
    new_anchor = anchor.copy()
    a_slip = SLIP_FACTOR * stick_angle
    if a > a_slip:
        theta = theta * (a_slip / a)
        a = a_slip
        new_anchor = so3_exp(-theta) @ Q
    M_f = np.zeros(3)
    if a > 0.0:
        M_max = mu * math.sqrt(F_el[0] * F_el[0] + F_el[1] * F_el[1] + F_el[2] * F_el[2]) * radius
        M_f = -(M_max * math.tanh(a / stick_angle) / a) * theta
    out = np.empty(6)
    out[:3] = F
    out[3:] = cross(arm, F) + M_f
    return out, new_anchor


@dataclass(eq=False)
class BallSocketImplant:
    """A constrained ball-and-socket disc (ProDisc-C-like, metal on UHMWPE), SI parameters.

    ``centre``: centre of rotation [m, K6], fixed in C6 (default: 4 mm below
    the model's disc centre D at the reference pose, docs/implants.md); ``axis``: the
    cup's axis (unit vector, K6 axes, at the reference pose; it turns with
    C5; default: K5's z axis, the normal of C5's lower endplate);
    ``contact_stiffness`` [N/m] (along the cup axis) and ``contact_damping``
    [Ns/m] of the unilateral lining that holds the socket on the ball
    (:func:`ball_socket_wrench`); ``friction_coefficient`` [-] and
    ``ball_radius`` [m] of the Coulomb friction moment mu |F| R;
    ``stick_angle`` [rad]: the bristle's pre-sliding scale; ``reference``: the
    implanted pose (default :func:`intact_reference_pose`).

    State: the friction anchor (a rotation). :meth:`wrench` (HIL) advances it
    along the poses it is called with: call it once per control step, and
    :meth:`reset` before a new test. :meth:`static_wrench` evaluates from a
    given state without changing the implant (solvers).
    """

    contact_stiffness: float = BALL_CONTACT_STIFFNESS_N_PER_M
    contact_damping: float = BALL_CONTACT_DAMPING_NS_PER_M
    friction_coefficient: float = BALL_FRICTION_COEFFICIENT
    ball_radius: float = BALL_RADIUS_M
    stick_angle: float = BALL_STICK_ANGLE_RAD
    reference: tuple[np.ndarray, np.ndarray] | None = None
    centre: np.ndarray | None = None
    axis: np.ndarray | None = None
    name: str = "ball_socket"
    _anchor: np.ndarray = field(default=None, init=False, repr=False)

    def __post_init__(self):
        self.contact_stiffness = _positive("contact_stiffness", self.contact_stiffness, "N/m")
        self.contact_damping = _positive("contact_damping", self.contact_damping, "Ns/m", allow_zero=True)
        mu = _positive("friction_coefficient", self.friction_coefficient, "-", allow_zero=True)
        if mu > 1.0:
            raise InputError(f"friction_coefficient = {mu}: implausible for a lubricated bearing (> 1)")
        self.friction_coefficient = mu
        self.ball_radius = _positive("ball_radius", self.ball_radius, "m")
        if self.ball_radius > 0.05:
            raise InputError(f"ball_radius = {self.ball_radius} m: more than 50 mm, give it in metres")
        self.stick_angle = _positive("stick_angle", self.stick_angle, "rad")
        if self.stick_angle > 0.1:
            raise InputError(f"stick_angle = {self.stick_angle} rad: a bristle scale should be << 0.1 rad")
        self.R_ref, self.p_ref = _reference(self.reference, "BallSocketImplant")
        self.reference = (self.R_ref, self.p_ref)
        default = _disc_centre(self.R_ref, self.p_ref) - np.array([0.0, 0.0, BALL_COR_BELOW_DISC_CENTRE_M])
        self.centre = _centre(self.centre, default, "BallSocketImplant")
        if self.axis is None:
            self.axis = self.R_ref[:, 2].copy()
        else:
            ax = np.asarray(self.axis, dtype=float)
            n = float(np.linalg.norm(ax)) if ax.shape == (3,) and np.all(np.isfinite(ax)) else 0.0
            if n == 0.0:
                raise InputError(f"BallSocketImplant: axis must be a finite non-zero 3-vector, got {self.axis!r}")
            self.axis = ax / n
        self.reset()

    @property
    def state(self) -> np.ndarray:
        """The friction anchor (3x3 rotation, K6 axes), a copy."""
        return self._anchor.copy()

    @property
    def initial_state(self) -> np.ndarray:
        """The state right after implantation: anchor at the reference, bristle unloaded."""
        return np.eye(3)

    def reset(self, state: np.ndarray | None = None) -> None:
        """Friction anchor back to the reference (or to ``state``): the bristle unloaded."""
        if state is None:
            self._anchor = np.eye(3)
            return
        A = np.asarray(state, dtype=float)
        if A.shape != (3, 3) or not np.all(np.isfinite(A)) or np.abs(A.T @ A - np.eye(3)).max() > 1e-6:
            raise InputError("BallSocketImplant.reset: state must be a 3x3 rotation matrix")
        self._anchor = A.copy()

    def _eval(self, R, p, twist, anchor):
        return ball_socket_wrench(R, p, twist, self.R_ref, self.p_ref, self.centre, self.axis,
                                  self.contact_stiffness, self.contact_damping, self.friction_coefficient,
                                  self.ball_radius, self.stick_angle, anchor)

    def static_wrench(self, R_K6_K5, p_K6_K5, state=None) -> tuple[np.ndarray, np.ndarray]:
        """(wrench at rest [N, Nm about K5, K6 axes], anchor after the pose) from ``state``
        (default: the implant's current anchor); the implant is not changed."""
        return self._eval(R_K6_K5, p_K6_K5, None, self._anchor if state is None else state)

    def wrench(self, R_K6_K5, p_K6_K5, twist=None) -> np.ndarray:
        """Wrench the implant exerts on C5 [N, Nm about the K5 origin, K6 axes]; advances the friction state."""
        R, p, twist = _check_pose(R_K6_K5, p_K6_K5, twist, "BallSocketImplant.wrench")
        w, self._anchor = self._eval(R, p, twist, self._anchor)
        return w

    def centre_now(self, R_K6_K5, p_K6_K5) -> np.ndarray:
        """Where the socket centre (the C5 material point at the COR) is at this pose [m, K6]."""
        return R_K6_K5 @ (self.R_ref.T @ (self.centre - self.p_ref)) + p_K6_K5

    def contact_force(self, R_K6_K5, p_K6_K5) -> np.ndarray:
        """The elastic contact force of the ball on the socket (on C5) at a pose [N, K6 axes]."""
        delta = self.centre - self.centre_now(R_K6_K5, p_K6_K5)
        n = float(np.linalg.norm(delta))
        if n == 0.0:
            return np.zeros(3)
        T = cup_contact_tensor(R_K6_K5 @ self.R_ref.T @ self.axis, delta / n)
        return (1.5 / math.pi * self.contact_stiffness) * (T @ delta)

    def socket_offset(self, R_K6_K5, p_K6_K5) -> np.ndarray:
        """Socket centre minus ball centre at a pose [m, K6]: micrometres when seated.

        The lining model is a small-offset (Winkler) model: beyond about
        :data:`SEATED_OFFSET_M` the socket has lifted or slid off the ball and
        only its rim would touch it (see :func:`load_sharing_report` warnings).
        """
        return self.centre_now(R_K6_K5, p_K6_K5) - self.centre

    def friction_limit(self, R_K6_K5, p_K6_K5) -> float:
        """mu |F_el| R_ball [Nm] at a pose: the largest moment the articulation can carry."""
        return self.friction_coefficient * float(np.linalg.norm(self.contact_force(R_K6_K5, p_K6_K5))) \
            * self.ball_radius


Implant = BallSocketImplant | ElastomericDisc


# ----------------------------------------------------------------- static load sharing

@dataclass
class ImplantedEquilibrium:
    """A static equilibrium of C5 with its load shares.

    q: disc-joint coordinates of the tissue segment [m, rad]; R, p: pose of K5
    in K6; displacement: as :meth:`Segment.displacement` (from the thesis
    neutral pose, [m, rad]); shares: name -> wrench on C5 [N, Nm about the K5
    origin, K6 axes] of "implant" (or "disc" for the intact segment), each
    ligament group of :data:`LIGAMENT_GROUPS`, "facets" and "load" (the
    external load); they sum to ~0 (``balance``). ``carrier_centre``: the
    implant's (disc's) centre now [m, K6], about which ``carrier_own_moment``
    [Nm] is its own moment; ligament_force [N] per ligament, facet_force [N]
    per side; implant_state: the implant's state at the equilibrium (the
    ball-and-socket friction anchor; None otherwise).
    """

    q: np.ndarray
    R: np.ndarray
    p: np.ndarray
    displacement: np.ndarray
    load: ExternalLoad
    shares: dict[str, np.ndarray]
    ligament_force: dict[str, float]
    facet_force: dict[str, float]
    carrier: str
    carrier_centre: np.ndarray
    carrier_own_moment: np.ndarray
    implant_state: Any
    iterations: int
    load_steps: int
    residual: float
    residual_abs: np.ndarray

    @property
    def balance(self) -> np.ndarray:
        """Sum of all shares [N, Nm about K5]: the static imbalance (zero at equilibrium)."""
        return sum(self.shares.values())


def _as_load(tissues: Segment, load) -> ExternalLoad:
    if isinstance(load, ExternalLoad):
        return load
    try:
        F, M = load
    except (TypeError, ValueError):
        raise InputError("load: expected an ExternalLoad or (force [N], moment [Nm]) in K6 axes at K5") from None
    return tissues.load(F, M)


def _kinematics(seg: Segment, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R, p) of K5 in K6 and K5's Jacobian J_K5 (twist at K5 = J_K5 qdot) at q."""
    pin.computeJointJacobians(seg.model, seg.data, q)
    M = seg.data.oMi[seg.jid]
    J = pin.getJointJacobian(seg.model, seg.data, seg.jid, pin.ReferenceFrame.WORLD)
    R = M.rotation @ seg.R0
    p = M.rotation @ seg.p_J_K5 + M.translation
    J_K5 = J.copy()
    J_K5[:3] += np.cross(J[3:].T, p).T   # velocity of the K5 origin from the twist at the world origin
    return R, p, J_K5


def _implant_tau(seg: Segment, implant, q: np.ndarray, state):
    R, p, J_K5 = _kinematics(seg, q)
    w, new_state = implant.static_wrench(R, p, state)
    return J_K5.T @ w, w, new_state


def _residual(tissues: Segment, implant, q, row, state, jacobian: bool, h: float = 1e-7):
    """r = tau_tissues + tau_load + tau_implant [N, Nm], K = -dr/dq (tissues analytic, implant by
    central differences), force scale [N] and the implant's state at q."""
    tau, K, scale = tissues.static_residual(q, row, tangent=jacobian)
    tau_i, w_i, new_state = _implant_tau(tissues, implant, q, state)
    scale += float(np.linalg.norm(w_i[:3]) + np.linalg.norm(w_i[3:]) / L_CHAR)
    if jacobian:
        K = K.copy()
        for j in range(6):
            dq = np.zeros(6)
            dq[j] = h
            tp = _implant_tau(tissues, implant, q + dq, state)[0]
            tm = _implant_tau(tissues, implant, q - dq, state)[0]
            K[:, j] -= (tp - tm) / (2.0 * h)
    return tau + tau_i, K, scale, new_state


def _newton(tissues, implant, load: ExternalLoad, q0, state, tol, max_iter=60):
    """:func:`~vertebra_model.statics.damped_newton` on the implanted residual; an iterate
    out of range is cut back, and if it stays out the step fails.

    Returns (q, iterations, converged, r, relative residual, state, why out of range or None).
    """
    row = load.row

    def residual(q):
        return _residual(tissues, implant, q, row, state, True)

    res = damped_newton(residual, q0, tol, max_iter, out_of_range)
    return res.q, res.iterations, res.converged, res.residual, res.relative, res.extra, res.why


def implanted_equilibrium(tissues: Segment, implant, load, q0: np.ndarray | None = None,
                          state: Any = "current", from_load=None, tol: float = NEWTON_TOL,
                          max_load_steps: int = 64) -> ImplantedEquilibrium:
    """Static pose of C5 where the virtual tissues, the implant and an external load balance.

    ``tissues``: the surrounding tissues, normally ``Segment(disc=False)``
    (a segment with its disc would count the disc twice: refused); ``implant``:
    a :class:`BallSocketImplant` or :class:`ElastomericDisc` (anything with
    ``static_wrench(R, p, state) -> (wrench about K5, new state)``); ``load``:
    an :class:`ExternalLoad` or (F [N], M [Nm]) in K6 axes at K5. Solves
    tau_tissues(q) + J^T w_load + J_K5^T w_implant(q) = 0 for the joint
    coordinates q [m, rad] by damped Newton (the tissues' analytic tangent,
    the implant's by central differences, Armijo backtracking on |r|^2 as
    :mod:`vertebra_model.statics`), converged at |r| < ``tol`` x the forces in
    play; if a full step fails the load goes from ``from_load`` (the load q0
    is in equilibrium with; default none) to ``load`` in increments (halved on
    failure), the friction state committed at every converged increment (a
    quasi-static load path). ``q0``: start pose (default: the implant's
    reference pose); ``state``: the implant's state to start from
    ("current": the implant's own; it is never changed here). Raises
    :class:`SolverError` when it does not converge or leaves the model's
    range. Returns an :class:`ImplantedEquilibrium` with the load shares.
    """
    if "disc" in tissues.elements:
        raise InputError("implanted_equilibrium: the tissues include the disc; use Segment(disc=False)")
    if not hasattr(implant, "static_wrench"):
        raise InputError(f"implanted_equilibrium: {type(implant).__name__} has no static_wrench(R, p, state)")
    load = _as_load(tissues, load)
    start = load.scaled(0.0) if from_load is None else _as_load(tissues, from_load)
    for name, x in (("force", load.force), ("moment", load.moment), ("start force", start.force),
                    ("start moment", start.moment)):
        if not np.all(np.isfinite(x)):
            raise SolverError(f"load {name} {x} is not finite")
    increment = start.scaled(-1.0).plus(load)
    st = implant.state if isinstance(state, str) and state == "current" else state
    q = tissues.q_from_pose(*implant.reference) if q0 is None else np.asarray(q0, dtype=float).copy()
    lam, step, total_it, steps, rel, r, why = 0.0, 1.0, 0, 0, float("nan"), np.zeros(6), None
    while lam < 1.0:
        target = min(1.0, lam + step)
        q_new, it, ok, r_new, rel_new, st_new, why_new = _newton(
            tissues, implant, start.plus(increment.scaled(target)), q, st, tol)
        total_it += it
        steps += 1
        if ok:
            lam, q, st, r, rel = target, q_new, st_new, r_new, rel_new
            step *= 2.0
        else:
            step *= 0.5
            rel, why = rel_new, why_new or why
        if steps > max_load_steps or step < 1e-6:
            label = getattr(implant, "name", type(implant).__name__)
            if why is not None:
                raise SolverError(
                    f"load F={np.round(load.force, 3).tolist()} N, M={np.round(load.moment, 4).tolist()} Nm "
                    f"cannot be carried by the tissues + {label} implant within the model's range: stuck at "
                    f"{lam:.3g} of the load increment, iterates reached {why}")
            raise SolverError(
                f"implanted equilibrium ({label}) not found for F={load.force.tolist()} N, "
                f"M={load.moment.tolist()} Nm: stuck at {lam:.3g} of the load increment after {steps} load "
                f"steps, relative residual {rel:.2e}")
    R, p, _ = _kinematics(tissues, q)
    w_imp, _ = implant.static_wrench(R, p, st)
    centre = implant.centre_now(R, p)
    return _result(tissues, q, load, "implant", w_imp, centre, st, total_it, steps, rel, r)


def intact_equilibrium(segment: Segment, load, q0: np.ndarray | None = None) -> ImplantedEquilibrium:
    """The same for the intact segment (its disc carries the "disc" share): statics.solve_equilibrium.

    ``segment`` must include the disc; its share is the disc's generalized
    force mapped to a wrench about K5 (w = J_K5^-T tau_disc), its own moment
    taken about the disc centre D.
    """
    if "disc" not in segment.elements:
        raise InputError("intact_equilibrium: the segment has no disc (use implanted_equilibrium)")
    load = _as_load(segment, load)
    eq = solve_equilibrium(segment, load, q0)
    R, p, J_K5 = _kinematics(segment, eq.q)
    tau_disc = segment.evaluate(eq.q).tau_disc
    w_disc = np.linalg.solve(J_K5.T, tau_disc)
    D = segment.data.oMi[segment.jid].translation.copy()     # joint frame origin = disc centre D
    return _result(segment, eq.q, load, "disc", w_disc, D, None, eq.iterations, eq.load_steps,
                   eq.residual, eq.residual_abs)


def sliding_stiffness(tissues: Segment, implant, eq: ImplantedEquilibrium) -> tuple[np.ndarray, np.ndarray]:
    """How stable an implanted equilibrium ``eq`` is once the articulation slides.

    While a ball and socket slides, its Coulomb moment follows the slip direction and
    resists no sideways rotation, so what holds C5 against a small rotation is the tangent
    of the residual of :func:`implanted_equilibrium` (tissues, implant, the load held
    fixed) with the implant's friction set to zero. The translations are condensed
    (they re-balance at once against the stiff contact):
    K = K_rr - K_rt K_tt^-1 K_tr [Nm/rad], in the rotation coordinates of q.

    Returns (the real parts of K's eigenvalues, ascending [Nm/rad]; the matching
    eigenvectors as columns, unit length). A negative value: the equilibrium is a saddle
    while the articulation slides, and any disturbance that turns C5 along that mode
    grows until the tissues or the friction's sticking stop it. An implant without
    friction (the elastomeric disc) is taken as it is.
    """
    if "disc" in tissues.elements:
        raise InputError("sliding_stiffness: the tissues include the disc; use Segment(disc=False)")
    free = (replace(implant, friction_coefficient=0.0)
            if getattr(implant, "friction_coefficient", 0.0) else implant)
    _, K, _, _ = _residual(tissues, free, eq.q, eq.load.row, eq.implant_state, True)
    K_rr = K[3:, 3:] - K[3:, :3] @ np.linalg.solve(K[:3, :3], K[:3, 3:])
    lam, V = np.linalg.eig(K_rr)
    order = np.argsort(lam.real)
    V = np.real(V[:, order])
    return lam.real[order], V / np.linalg.norm(V, axis=0)


def _result(seg: Segment, q, load: ExternalLoad, carrier: str, w_carrier, centre, state,
            iterations, load_steps, residual, residual_abs) -> ImplantedEquilibrium:
    """Load shares at q: each ligament's force along its line, facets as the rest of the point forces."""
    ev = seg.evaluate(q)
    R, p, _ = _kinematics(seg, q)
    R_J, p_J = ev.R_J, ev.p_J
    shares: dict[str, np.ndarray] = {carrier: w_carrier.copy()}
    lig_total_O = np.zeros(6)
    groups = {g: np.zeros(6) for g in LIGAMENT_GROUPS}
    lig_force = {}
    for i, name in enumerate(seg.lig_names):
        F = float(ev.ligament_force[i]) if "ligaments" in seg.elements else 0.0
        lig_force[name] = F
        P5 = R_J @ seg.lig_P_J[i] + p_J
        u = seg.lig_P_K6[i] - P5
        f = F * u / np.linalg.norm(u)
        w_O = np.concatenate([f, np.cross(P5, f)])
        lig_total_O += w_O
        groups["CL" if name.startswith("CL") else name] += transport(w_O, np.zeros(3), p)
    shares.update(groups)
    facets_O = ev.wrench_points - lig_total_O   # evaluate without load: ligaments + facets only
    shares["facets"] = transport(facets_O, np.zeros(3), p)
    pL = R_J @ load.point_J + p_J
    shares["load"] = np.concatenate([load.force, load.moment + np.cross(pL - p, load.force)])
    facet_force = {pair.side: float(ev.facet_force[k]) if "facets" in seg.elements else 0.0
                   for k, pair in enumerate(seg.facet_pairs)}
    own = transport(w_carrier, p, centre)[3:]
    return ImplantedEquilibrium(q=q.copy(), R=R, p=p, displacement=seg.displacement(q), load=load,
                                shares=shares, ligament_force=lig_force, facet_force=facet_force,
                                carrier=carrier, carrier_centre=centre, carrier_own_moment=own,
                                implant_state=state, iterations=int(iterations), load_steps=int(load_steps),
                                residual=float(residual), residual_abs=np.asarray(residual_abs).copy())


# ----------------------------------------------------------------- load-sharing report

MOMENT_CASES = ("LB", "FLX", "EXT", "AR")


def _implanted_path(tissues, implant, preload_F, preload_M, F, M, steps):
    """Unloaded -> preload -> preload + case in ``steps`` increments, friction state carried along."""
    unloaded = implanted_equilibrium(tissues, implant, (np.zeros(3), np.zeros(3)),
                                     state=getattr(implant, "initial_state", None))
    pre = implanted_equilibrium(tissues, implant, (preload_F, preload_M), unloaded.q, unloaded.implant_state,
                                from_load=unloaded.load)
    eq = pre
    for k in range(1, steps + 1):
        eq = implanted_equilibrium(tissues, implant, (preload_F + F * k / steps, preload_M + M * k / steps),
                                   eq.q, eq.implant_state, from_load=eq.load)
    return unloaded, pre, eq


def _intact_path(segment, preload_F, preload_M, F, M, steps):
    unloaded = solve_equilibrium(segment, segment.load(np.zeros(3), np.zeros(3)))
    pre = intact_equilibrium(segment, (preload_F, preload_M), unloaded.q)
    base = segment.load(preload_F, preload_M)
    curve = load_curve(segment, base, segment.load(F, M), steps, q0=pre.q)
    eq = intact_equilibrium(segment, segment.load(preload_F + F, preload_M + M), curve[-1].q)
    return pre, eq


def _summary(pre: ImplantedEquilibrium, eq: ImplantedEquilibrium, F, M, preload_F) -> dict[str, Any]:
    loads = np.concatenate([F, M])
    k = int(np.abs(loads).argmax())
    sign = float(np.sign(loads[k]))
    d = eq.displacement - pre.displacement
    main = sign * d[k] * (1e3 if k < 3 else 1.0 / DEG)
    w = eq.shares[eq.carrier]
    axis = np.eye(3)[k - 3] if k >= 3 else None
    compression = -float(eq.load.force[2])
    out = {
        "main_motion": ("x", "y", "z", "phix", "phiy", "phiz")[k],
        "main": main, "unit": "mm" if k < 3 else "deg",
        "carrier_force_N": w[:3].tolist(),
        "carrier_compression_N": float(w[2]),
        "carrier_compression_share": float(w[2]) / compression if compression > 0 else None,
        "carrier_own_moment_Nm": eq.carrier_own_moment.tolist(),
        "facet_force_N": sum(eq.facet_force.values()),
        "facet_force_by_side_N": eq.facet_force,
        "ligament_force_N": eq.ligament_force,
        "shares_about_K5": {n: s.tolist() for n, s in eq.shares.items()},
        "balance": eq.balance.tolist(),
        "residual": eq.residual,
        "coupled": (d * np.array([1e3, 1e3, 1e3, 1 / DEG, 1 / DEG, 1 / DEG])).tolist(),
    }
    if axis is not None:
        applied = float(abs(M[k - 3]))
        out["carrier_moment_share_about_K5"] = -sign * float(w[3:] @ axis) / applied
        out["carrier_own_moment_share"] = -sign * float(eq.carrier_own_moment @ axis) / applied
        out["facet_moment_share_about_K5"] = -sign * float(eq.shares["facets"][3:] @ axis) / applied
        out["ligament_moment_share_about_K5"] = -sign * float(
            sum(eq.shares[g][3:] for g in LIGAMENT_GROUPS) @ axis) / applied
    return out


def load_sharing_report(cases: Sequence[tuple[str, Sequence[float], Sequence[float]]] | None = None,
                        preload_force: Sequence[float] | None = None,
                        preload_moment: Sequence[float] | None = None, steps: int | None = None,
                        implants: dict[str, Any] | None = None, facets: str = "cylinder") -> dict[str, Any]:
    """Static load sharing, intact vs implanted, for a list of loads (a model-only prediction).

    ``cases``: (name, F [N], M [Nm]) in K6 axes at K5, each on top of the
    preload (default: the moment cases LB, FLX, EXT, AR of
    vertebra_model/reference/moroney_1988_load_cases.toml, 1.8 Nm, and its 49 N preload and 12
    continuation steps). ``implants``: name -> implant (default: a
    :class:`BallSocketImplant` and an :class:`ElastomericDisc` with default
    parameters). Each configuration goes unloaded -> preload -> preload + case
    in ``steps`` increments; motions are measured from the preloaded
    equilibrium, as :mod:`vertebra_model.validation` does. Per case and
    configuration: the main motion [deg or mm], the implant's (disc's) axial
    force [N] and its share of the compressive load, its share of the applied
    moment about the K5 origin and its own moment about its centre, the facet
    force [N] and every ligament's force. Returns a JSON-shaped dict.
    """
    from vertebra_model.validation import load_cases
    proto = load_cases()
    if cases is None:
        cases = [(c.name, c.force, c.moment) for c in proto.cases if c.name in MOMENT_CASES]
    pF = np.asarray(proto.preload_force if preload_force is None else preload_force, dtype=float)
    pM = np.asarray(proto.preload_moment if preload_moment is None else preload_moment, dtype=float)
    steps = proto.steps if steps is None else steps
    if not isinstance(steps, int) or steps < 1:
        raise InputError(f"steps = {steps!r}: expected a positive integer")
    for name, x in (("preload_force", pF), ("preload_moment", pM)):
        if x.shape != (3,) or not np.all(np.isfinite(x)):
            raise InputError(f"{name} must be 3 finite numbers, got {x!r}")
    intact = Segment(facets=facets)
    tissues = Segment(facets=facets, disc=False)
    if implants is None:
        ref = intact_reference_pose(intact)
        implants = {"ball_socket": BallSocketImplant(reference=ref), "elastomeric": ElastomericDisc(reference=ref)}
    rows = []
    for name, F, M in cases:
        F, M = np.asarray(F, dtype=float), np.asarray(M, dtype=float)
        if F.shape != (3,) or M.shape != (3,) or not (np.all(np.isfinite(F)) and np.all(np.isfinite(M))):
            raise InputError(f"case {name!r}: F and M must be 3 finite numbers each")
        row: dict[str, Any] = {"name": name, "force_N": F.tolist(), "moment_Nm": M.tolist()}
        pre, eq = _intact_path(intact, pF, pM, F, M, steps)
        row["intact"] = _summary(pre, eq, F, M, pF)
        for label, imp in implants.items():
            try:
                _, pre_i, eq_i = _implanted_path(tissues, imp, pF, pM, F, M, steps)
                row[label] = _summary(pre_i, eq_i, F, M, pF)
                if hasattr(imp, "socket_offset"):
                    off = imp.socket_offset(eq_i.R, eq_i.p)
                    row[label]["socket_offset_mm"] = (off * 1e3).tolist()
                    if np.linalg.norm(off) > SEATED_OFFSET_M:
                        row[label]["warning"] = (
                            f"socket centre {np.linalg.norm(off) * 1e3:.2f} mm off the ball centre (x "
                            f"{off[0] * 1e3:+.2f}, z {off[2] * 1e3:+.2f} mm): lifted off its seat, rim contact "
                            f"only, beyond the small-offset lining model")
            except SolverError as exc:
                row[label] = {"error": str(exc)}
        rows.append(row)
    return {"cases": rows, "preload_force_N": pF.tolist(), "preload_moment_Nm": pM.tolist(),
            "steps": steps, "facets": facets, "configurations": ["intact", *implants]}


def format_load_sharing(report: dict[str, Any]) -> str:
    """The report as a markdown table (the one in docs/implants.md).

    Columns: main motion from the preloaded equilibrium; the implant's (disc's)
    axial force on C5 [N] and its share of the compressive load; its own
    moment about its centre [Nm] and its share of the applied moment; facet
    force (left + right) [N]; ALL, FL and capsular (left + right) ligament
    forces [N].
    """
    head = ("| case | configuration | main motion | implant/disc axial force [N] (share of compression) | "
            "implant/disc own moment [Nm] (share of moment) | facets L+R [N] | ALL [N] | FL [N] | CL L+R [N] |")
    lines = [head, "|" + "---|" * 9]
    notes = []
    for row in report["cases"]:
        for cfg in report["configurations"]:
            s = row[cfg]
            if "error" in s:
                lines.append(f"| {row['name']} | {cfg} | not carried: {s['error']} |  |  |  |  |  |  |")
                continue
            share = s["carrier_compression_share"]
            k = ("x", "y", "z", "phix", "phiy", "phiz").index(s["main_motion"])
            own = f"{s['carrier_own_moment_Nm'][k - 3]:+.3f}" if k >= 3 else "-"
            ms = s.get("carrier_own_moment_share")
            lig = s["ligament_force_N"]
            mark = ""
            if "warning" in s:
                notes.append(f"{row['name']} {cfg}: {s['warning']}")
                mark = f" ({len(notes)})"
            lines.append(
                f"| {row['name']} | {cfg} | {s['main']:.2f} {s['unit']}{mark} | {s['carrier_compression_N']:.1f}"
                f"{f' ({100 * share:.0f} %)' if share is not None else ''} | "
                f"{own}{f' ({100 * ms:.0f} %)' if ms is not None else ''} | {s['facet_force_N']:.1f} | "
                f"{lig['ALL']:.1f} | {lig['FL']:.1f} | {lig['CL_left'] + lig['CL_right']:.1f} |")
    lines += [""] + [f"({i + 1}) {n}" for i, n in enumerate(notes)] if notes else []
    return "\n".join(lines)


if __name__ == "__main__":  # python -m vertebra_model.implants: the docs table
    print(format_load_sharing(load_sharing_report()))
