"""Pure force laws of the C5-C6 tissues (thesis 2.2.1-2.3.2), vectorised, SI units.

No geometry and no state here: each function maps deflections (and rates) to
forces and their derivatives. Geometry lives in :mod:`vertebra_model.model`
(ligament lines) and :mod:`vertebra_model.facets` (coal contact).
"""

from __future__ import annotations

import numpy as np

from vertebra_model.parameters import DiscParams, FacetContactParams, LigamentParams


def disc_generalized_force(q: np.ndarray, v: np.ndarray, disc: DiscParams) -> np.ndarray:
    """Disc generalized forces of the six spring-dampers (thesis 2.2.1 equations).

    q: disc deflections (dr_x, dr_y, dr_z [m], phi_x, phi_y, phi_z [rad]) of the
    PX-PY-PZ-RX-RY-RZ joint; v: their rates [m/s, rad/s]. Returns the
    generalized force the disc exerts on C5 (restoring, so of sign opposite to
    q): [F_x, F_y, F_z (N), M_x, M_y, M_z (Nm)]. Stiffness is chosen by the
    sign of the deflection: k_x+ for dr_x >= 0 (AS), k_z- for dr_z < 0 (CMP),
    k_phiy+ for phi_y >= 0 (FLX), Table 2.4.
    """
    return -(disc_stiffness(q, disc) * q + damping_vector(disc) * v)


def disc_stiffness(q: np.ndarray, disc: DiscParams) -> np.ndarray:
    """Diagonal of the disc stiffness at deflection q [N/m x3, Nm/rad x3], Table 2.4."""
    return np.array([
        disc.k_x_plus if q[0] >= 0.0 else disc.k_x_minus,
        disc.k_y,
        disc.k_z_plus if q[2] >= 0.0 else disc.k_z_minus,
        disc.k_phix,
        disc.k_phiy_plus if q[4] >= 0.0 else disc.k_phiy_minus,
        disc.k_phiz,
    ])


def damping_vector(disc: DiscParams) -> np.ndarray:
    """Disc damping [Ns/m x3, Nms/rad x3]: b_r, b_phi of thesis 2.2.1."""
    return np.array([disc.b_r] * 3 + [disc.b_phi] * 3)


class LigamentCurves:
    """Chazal piecewise-linear curves of several ligaments as arrays (Table 2.5, Fig. 2.10).

    Points (0, 0), A, B, C = (eps_max, F_max); past C the ligament has failed and
    its elastic force stays at F_max (plateau, zero stiffness): the decision of
    ARCHITECTURE.md item 3, flagged by :meth:`elastic`.
    """

    def __init__(self, ligaments: tuple[LigamentParams, ...]):
        self.eps = np.array([[0.0, g.eps_A, g.eps_B, g.eps_max] for g in ligaments])
        self.F = np.array([[0.0, g.F_A, g.F_B, g.F_max] for g in ligaments])
        self.slope = np.diff(self.F, axis=1) / np.diff(self.eps, axis=1)  # (n, 3) [N]

    def elastic(self, eps: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Elastic force F_el(eps) [N], dF_el/deps [N] and a failed flag (eps > eps_max)."""
        e = self.eps
        seg = (eps[:, None] >= e[:, 1:]).sum(axis=1)  # 0: O-A, 1: A-B, 2: B-C, 3: failed
        rows = np.arange(len(eps))
        segc = np.minimum(seg, 2)
        slope = self.slope[rows, segc]
        F = self.F[rows, segc] + slope * (eps - e[rows, segc])
        failed = seg >= 3
        F = np.where(failed, self.F[:, 3], F)
        dF = np.where(failed, 0.0, slope)
        slack = eps < 0.0
        return np.where(slack, 0.0, F), np.where(slack, 0.0, dF), failed


def ligament_force(eps: np.ndarray, length_rate: np.ndarray, l0: np.ndarray,
                   curves: LigamentCurves, b_l: float, convention: str
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tension of straight-line ligaments, eq. 2.1.

    eps: strain (l - l0)/l0; length_rate: dl/dt [m/s]; l0 [m]; b_l [Ns/m].
    ``convention`` "elongation_rate": F = F_el + b_l dl/dt (units as printed);
    "strain_rate": F = F_el + b_l d(eps)/dt (eq. 2.1 literally). Zero when slack
    (eps < 0); never compressive (the damping term cannot push). Returns the
    tension [N], dF/dl [N/m] of the elastic part, and the failed flag.
    """
    F_el, dF_deps, failed = curves.elastic(eps)
    rate = length_rate if convention == "elongation_rate" else length_rate / l0
    F = np.where(eps >= 0.0, np.maximum(F_el + b_l * rate, 0.0), 0.0)
    return F, dF_deps / l0, failed


def contact_force(u: float, u_rate: float, law: FacetContactParams) -> tuple[float, float]:
    """Facet contact force, eqs. 2.3/2.5: quadratic to u_t = 0.3 mm, then linear.

    u: penetration [m] (>0 in contact); u_rate: du/dt [m/s]. Returns
    (F_c [N], dF_c/du [N/m]). F_c = b_f du/dt + 2e9 u^2 (u <= u_t), or
    180 + 1.2e6 (u - u_t) beyond; the damping part never makes it tensile (the
    facets cannot pull: clamped at zero).
    """
    if u <= 0.0:
        return 0.0, 0.0
    if u <= law.u_transition:
        F_el, k = law.k_quadratic * u * u, 2.0 * law.k_quadratic * u
    else:
        F_el = law.k_quadratic * law.u_transition ** 2 + law.k_linear * (u - law.u_transition)
        k = law.k_linear
    return max(F_el + law.b_f * u_rate, 0.0), k


def contact_energy(u: float, law: FacetContactParams) -> float:
    """Elastic energy of eq. 2.5 [J]: the integral of F_el(u) du (for gradient checks)."""
    if u <= 0.0:
        return 0.0
    ut = law.u_transition
    if u <= ut:
        return law.k_quadratic * u ** 3 / 3.0
    F_t = law.k_quadratic * ut ** 2
    return law.k_quadratic * ut ** 3 / 3.0 + F_t * (u - ut) + 0.5 * law.k_linear * (u - ut) ** 2


def blending_factor(sin_alpha: float, C: float) -> float:
    """|r_mp| / |r_0| = 1 - exp(-C sin(alpha)), eq. 2.6 (alpha: inclination of the faces)."""
    return 1.0 - np.exp(-C * sin_alpha)


def blend_offset(m: np.ndarray, radius: float, C: float):
    """Blending of eq. 2.6 along a rim direction, with derivatives.

    m: the in-plane direction from the face centre towards the deepest rim
    point, of length |m| = sin(alpha) (alpha: inclination of the faces).
    Returns (offset, d offset/dm, beta, d beta/dm) with
    beta = |r_mp|/|r_0| = 1 - exp(-C sin alpha) and offset = r beta m/|m|
    = r g(|m|) m, g(s) = (1 - e^{-Cs})/s, smooth through the parallel case.
    """
    s = float(np.sqrt(m @ m))
    if s < 1e-9:
        return radius * C * m, radius * C * np.eye(3), C * s, (C * m / s if s > 0.0 else np.zeros(3))
    e = np.exp(-C * s)
    g = (1.0 - e) / s
    dg = -0.5 * C * C if s < 1e-6 else (C * s * e - (1.0 - e)) / (s * s)
    mhat = m / s
    return (radius * g * m, radius * (g * np.eye(3) + dg * s * np.outer(mhat, mhat)),
            1.0 - e, C * e * mhat)


def edge_face_penetration(c1: np.ndarray, a1: np.ndarray, r1: float,
                          c2: np.ndarray, n2: np.ndarray) -> float:
    """Analytic penetration of eq. 2.4 [m]: u = c^T n2 + r1 sin(alpha).

    The edge of cylinder 1 (end-face centre c1, outward face normal a1, radius
    r1) into the end face of cylinder 2 (face centre c2, outward normal n2),
    with c = c2 - c1 and alpha the inclination between the faces
    (cos alpha = -a1 . n2). Valid while the deepest rim point lies over face 2.
    """
    sin_alpha = np.linalg.norm(np.cross(a1, n2))
    return float((c2 - c1) @ n2 + r1 * sin_alpha)
