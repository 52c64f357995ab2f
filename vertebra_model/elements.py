"""Pure force laws of the C5-C6 tissues (thesis 2.2.1-2.3.2), SI units.

The laws themselves are compiled in :mod:`vertebra_model.kernels` (their one
home, shared with the hot path); these are the documented Python entry points.

No geometry and no state here: each function maps deflections (and rates) to
forces and their derivatives. Geometry lives in :mod:`vertebra_model.model`
(ligament lines) and :mod:`vertebra_model.facets` (coal contact).
"""

from __future__ import annotations

import numpy as np

from vertebra_model import kernels
from vertebra_model.parameters import DiscParams, FacetContactParams, LigamentParams


def disc_arrays(disc: DiscParams) -> np.ndarray:
    """(3, 6) array of the disc: stiffness for q >= 0, for q < 0, damping (Table 2.4, 2.2.1)."""
    return np.array([
        [disc.k_x_plus, disc.k_y, disc.k_z_plus, disc.k_phix, disc.k_phiy_plus, disc.k_phiz],
        [disc.k_x_minus, disc.k_y, disc.k_z_minus, disc.k_phix, disc.k_phiy_minus, disc.k_phiz],
        [disc.b_r] * 3 + [disc.b_phi] * 3,
    ])


def disc_generalized_force(q: np.ndarray, v: np.ndarray, disc: DiscParams) -> np.ndarray:
    """Disc generalized forces of the six spring-dampers (thesis 2.2.1 equations).

    q: disc deflections (dr_x, dr_y, dr_z [m], phi_x, phi_y, phi_z [rad]) of the
    PX-PY-PZ-RX-RY-RZ joint; v: their rates [m/s, rad/s]. Returns the
    generalized force the disc exerts on C5 (restoring, so of sign opposite to
    q): [F_x, F_y, F_z (N), M_x, M_y, M_z (Nm)]. Stiffness is chosen by the
    sign of the deflection: k_x+ for dr_x >= 0 (AS), k_z- for dr_z < 0 (CMP),
    k_phiy+ for phi_y >= 0 (FLX), Table 2.4.
    """
    k = disc_arrays(disc)
    return kernels.disc_force(np.asarray(q, float), np.asarray(v, float), k[0], k[1], k[2])[0]


def disc_stiffness(q: np.ndarray, disc: DiscParams) -> np.ndarray:
    """Diagonal of the disc stiffness at deflection q [N/m x3, Nm/rad x3], Table 2.4."""
    k = disc_arrays(disc)
    return kernels.disc_force(np.asarray(q, float), np.zeros(6), k[0], k[1], k[2])[1]


class LigamentCurves:
    """Chazal piecewise-linear curves of several ligaments as arrays (Table 2.5, Fig. 2.10).

    Points (0, 0), A, B, C = (eps_max, F_max); past C the ligament has failed and
    its elastic force stays at F_max (plateau, zero stiffness): the decision of
    open point 3 (docs/open_points.md), flagged by :meth:`elastic`. ``toe``: strain of the
    quadratic toe that makes the slack/taut transition C1 (0: none).
    """

    def __init__(self, ligaments: tuple[LigamentParams, ...], toe: float = 0.0):
        self.eps = np.array([[0.0, g.eps_A, g.eps_B, g.eps_max] for g in ligaments])
        self.F = np.array([[0.0, g.F_A, g.F_B, g.F_max] for g in ligaments])
        self.toe = toe

    def elastic(self, eps: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Elastic force F_el(eps) [N], dF_el/deps [N] and a failed flag (eps >= eps_max)."""
        out = [kernels.ligament_elastic(float(e), self.eps[i], self.F[i], self.toe) for i, e in enumerate(eps)]
        F, dF, failed = (np.array(x) for x in zip(*out))
        return F, dF, failed.astype(bool)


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
    out = [kernels.ligament_tension(float(e), float(r), float(l), curves.eps[i], curves.F[i],
                                    curves.toe, b_l, convention == "strain_rate")
           for i, (e, r, l) in enumerate(zip(eps, length_rate, l0))]
    F, dF, failed = (np.array(x) for x in zip(*out))
    return F, dF, failed.astype(bool)


def contact_force(u: float, u_rate: float, law: FacetContactParams) -> tuple[float, float]:
    """Facet contact force, eqs. 2.3/2.5: quadratic to u_t = 0.3 mm, then linear.

    u: penetration [m] (>0 in contact); u_rate: du/dt [m/s]. Returns
    (F_c [N], dF_c/du [N/m]). F_c = b_f du/dt + 2e9 u^2 (u <= u_t), or
    180 + 1.2e6 (u - u_t) beyond; the damping part never makes it tensile (the
    facets cannot pull: clamped at zero).
    """
    return kernels.contact_law(float(u), float(u_rate), law.k_quadratic, law.u_transition,
                               law.k_linear, law.b_f)


def contact_energy(u: float, law: FacetContactParams) -> float:
    """Elastic energy of eq. 2.5 [J]: the integral of F_el(u) du (for gradient checks)."""
    if u <= 0.0:
        return 0.0
    ut = law.u_transition
    if u <= ut:
        return law.k_quadratic * u ** 3 / 3.0
    F_t = law.k_quadratic * ut ** 2
    return law.k_quadratic * ut ** 3 / 3.0 + F_t * (u - ut) + 0.5 * law.k_linear * (u - ut) ** 2


def blend_offset(m: np.ndarray, radius: float, C: float):
    """Blending of eq. 2.6 along a rim direction, with derivatives.

    m: the in-plane direction from the face centre towards the deepest rim
    point, of length |m| = sin(alpha) (alpha: inclination of the faces);
    radius [m]; C: blending constant. Returns (offset [m], d offset/dm, beta,
    d beta/dm) with beta = |r_mp|/|r_0| = 1 - exp(-C sin alpha) and
    offset = r beta m/|m| = r g(|m|) m, g(s) = (1 - e^{-Cs})/s, smooth
    through the parallel case.
    """
    return kernels.blend_offset(np.asarray(m, float), float(radius), float(C))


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
