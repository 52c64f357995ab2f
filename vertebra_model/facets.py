"""Facet-joint contact geometry with coal (thesis 2.2.2 and 2.3.2).

Two variants, selectable:

* ``cylinder`` (the thesis's MOBILE model, 2.3.2): each facet is a thin
  cylinder (plate); the contact of their end faces covers the four situations
  of Figure 2.13 (edge-face, face-edge, edge-edge, face-face). coal's GJK/EPA
  gives penetration depth, normal and witness points; the force point is
  blended from the face centre to the witness point by eq. 2.6.
* ``hyperellipsoid`` (de Jager's MADYMO model, eq. 2.2): each facet is a
  4th-order hyperellipsoid, tessellated finely into a coal convex hull; the
  penetration is the distance between the tangent planes at the contact.

Both return a :class:`ContactGeometry` in world (K6) coordinates. The force law
(eqs. 2.3/2.5) is applied by the caller (:mod:`vertebra_model.model`).
"""

from __future__ import annotations

from dataclasses import dataclass

import coal
import numpy as np

from vertebra_model.elements import blend_offset
from vertebra_model.parameters import FacetBody
from vertebra_model.spatial import cross, skew

FACET_MODELS = ("cylinder", "hyperellipsoid")
# coal's GJK/EPA tolerances [m]: the facet law is 1.2e6 N/m stiff, so the
# default 1e-6 m would be 1.2 N of noise; 1e-10 m is 1e-4 N.
_TOLERANCE_M = 1e-10
# Broad-phase margin for the tessellated hyperellipsoids [m] (their sag is < 0.02 mm).
_HULL_MARGIN_M = 1e-4
_NEWTON_MAX_IT = 50


@dataclass
class ContactGeometry:
    """One facet pair's contact, world (K6) frame, SI.

    depth: penetration u [m] (> 0 in contact); normal: unit direction of the
    contact force on C5; witness_C5 / witness_C6: coal's nearest points;
    point: where the force acts on C5; sin_alpha: inclination of the faces;
    state: "separated", "edge-face", "face-edge", "edge-edge", "face-face"
    (cylinders, Fig. 2.13) or "contact" (hyperellipsoids).
    """

    depth: float
    normal: np.ndarray
    witness_C5: np.ndarray
    witness_C6: np.ndarray
    point: np.ndarray
    sin_alpha: float
    state: str
    # Optional exact linearisation for a spatial displacement delta = (dv, dw)
    # of C5 about the K6 origin: d(normal) = dnormal @ delta, d(point) = dpoint @ delta.
    dnormal: np.ndarray | None = None
    dpoint: np.ndarray | None = None
    # coal's contact normal (direction of the penetration depth) where the
    # force direction differs from it (cylinders: the penetrated face's normal)
    depth_normal: np.ndarray | None = None


def _request() -> coal.CollisionRequest:
    req = coal.CollisionRequest()
    req.num_max_contacts = 1
    req.enable_contact = True
    req.gjk_tolerance = _TOLERANCE_M
    req.epa_tolerance = _TOLERANCE_M
    req.epa_max_iterations = 256
    req.gjk_max_iterations = 256
    return req


def hyperellipsoid_points(a: float, b: float, c: float, order: float, n: int = 48) -> np.ndarray:
    """Points on the surface |x/a|^n + |y/b|^n + |z/c|^n = 1 (eq. 2.2) [m], (N, 3).

    Superellipsoid parametrisation with exponent 2/order, denser near the flat
    top and bottom faces that make the contact.
    """
    e = 2.0 / order
    eta = np.linspace(-np.pi / 2, np.pi / 2, n + 1)[1:-1]
    om = np.linspace(-np.pi, np.pi, 2 * n, endpoint=False)
    E, O = np.meshgrid(eta, om, indexing="ij")

    def spow(x, p):
        return np.sign(x) * np.abs(x) ** p

    pts = np.stack([a * spow(np.cos(E), e) * spow(np.cos(O), e),
                    b * spow(np.cos(E), e) * spow(np.sin(O), e),
                    c * spow(np.sin(E), e)], axis=-1).reshape(-1, 3)
    return np.vstack([pts, [[0.0, 0.0, c], [0.0, 0.0, -c]]])


class FacetPair:
    """One facet joint: the C5 facet (moving) against the C6 facet (fixed in K6).

    ``X_J_C5``: pose (R, p) of the C5 facet frame in the frame J of the last disc
    joint (which carries C5); ``X_K6_C6``: pose of the C6 facet frame in K6.
    The shapes are built once; :meth:`contact` reuses them (hot path).
    """

    def __init__(self, side: str, model: str, body5: FacetBody, body6: FacetBody,
                 R_J_C5: np.ndarray, p_J_C5: np.ndarray, p_J_neutral: np.ndarray,
                 blending_C: float, order: float):
        if model not in FACET_MODELS:
            raise ValueError(f"facet model {model!r}: expected one of {', '.join(FACET_MODELS)}")
        self.side, self.model, self.blending_C = side, model, blending_C
        self.R_J_C5, self.p_J_C5 = R_J_C5, p_J_C5
        self.R_K6_C6, self.p_K6_C6 = body6.rotation, body6.centre
        self.r5, self.r6 = body5.radius, body6.radius
        self.h5, self.h6 = body5.half_height, body6.half_height
        self.request, self.result = _request(), coal.CollisionResult()
        if model == "cylinder":
            self.shape5 = coal.Cylinder(body5.radius, 2.0 * body5.half_height)
            self.shape6 = coal.Cylinder(body6.radius, 2.0 * body6.half_height)
        else:
            # coal does the broad phase on inscribed hulls, with a margin that
            # covers their sag; the depth is then refined on the exact surfaces.
            self.shape5 = _convex(hyperellipsoid_points(body5.a, body5.b, body5.c, order))
            self.shape6 = _convex(hyperellipsoid_points(body6.a, body6.b, body6.c, order))
            self.request.security_margin = _HULL_MARGIN_M
            self.axes5 = np.array([body5.a, body5.b, body5.c])
            self.axes6 = np.array([body6.a, body6.b, body6.c])
            self.p_support = order / (order - 1.0)
        self.collide = coal.ComputeCollision(self.shape5, self.shape6)
        self.tf5 = coal.Transform3s()
        self.tf6 = coal.Transform3s(self.R_K6_C6, self.p_K6_C6)
        # Which end face of each plate faces the other (+1: its +z face), fixed
        # at the neutral pose (J axes = K6 axes there); plates never flip in range.
        R5, p5 = self.pose_C5(np.eye(3), p_J_neutral)
        d = p5 - self.p_K6_C6
        self.face6_sign = 1.0 if d @ self.R_K6_C6[:, 2] >= 0.0 else -1.0
        self.face5_sign = 1.0 if -d @ R5[:, 2] >= 0.0 else -1.0

    def pose_C5(self, R_J: np.ndarray, p_J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World pose of the C5 facet frame given the world pose (R_J, p_J) of frame J."""
        return R_J @ self.R_J_C5, R_J @ self.p_J_C5 + p_J

    def contact(self, R_J: np.ndarray, p_J: np.ndarray) -> ContactGeometry | None:
        """Contact geometry at the world pose (R_J, p_J) of joint frame J; None if apart."""
        R5, p5 = self.pose_C5(R_J, p_J)
        self.tf5.setRotation(R5)
        self.tf5.setTranslation(p5)
        self.result.clear()
        self.collide(self.tf5, self.tf6, self.request, self.result)
        if not self.result.isCollision():
            return None
        c = self.result.getContact(0)
        depth = -c.penetration_depth
        if depth <= 0.0:
            return None
        normal = -np.asarray(c.normal)  # coal: from C5 to C6; the force on C5 points back
        w5, w6 = np.asarray(c.getNearestPoint1()), np.asarray(c.getNearestPoint2())
        a5 = self.face5_sign * R5[:, 2]
        a6 = self.face6_sign * self.R_K6_C6[:, 2]
        sin_alpha = float(np.sqrt(cross(a5, a6) @ cross(a5, a6)))
        if self.model == "hyperellipsoid":
            return self._refine_hyperellipsoid(R5, p5, normal, sin_alpha)
        face5 = p5 + self.h5 * a5
        face6 = self.p_K6_C6 + self.h6 * a6
        # eq. 2.6: the force point moves along the radius of the cylinder whose
        # edge penetrates, from the face centre (parallel faces) to the rim
        # (inclined faces), by beta = 1 - exp(-C sin alpha). The penetrated face
        # is the one whose normal coal's contact normal is closer to. DECISION:
        # the "face centre" is the midpoint fc of the two face centres, so the
        # point does not jump when the penetrated face changes near parallel.
        fc = 0.5 * (face5 + face6)
        w_rot = -skew(a5)                                # d(a5) = w_rot @ d(omega)
        dfc = 0.5 * np.hstack([np.eye(3), -skew(face5)])  # C6 is fixed
        # The force acts along the normal of the penetrated face (thesis 2.3.2:
        # u is perpendicular to the face penetrated by the other's edge).
        if abs(normal @ a6) >= abs(normal @ a5):         # C5's edge on C6's face
            m = -a6 + (a6 @ a5) * a5                     # towards C6 in C5's face plane
            dm = (np.outer(a5, a6) + (a6 @ a5) * np.eye(3)) @ w_rot
            own, radius, down = face5, self.r5, 2.0 * dfc
            force_dir, dnormal = a6, None                # C6's face normal is fixed
        else:                                            # C6's edge on C5's face
            m = -a5 + (a5 @ a6) * a6                     # towards C5 in C6's face plane
            dm = (np.outer(a6, a6) - np.eye(3)) @ w_rot
            own, radius, down = face6, self.r6, np.zeros((3, 6))
            force_dir = -a5
            dnormal = np.hstack([np.zeros((3, 3)), skew(a5)])  # turns with C5's face
        off, doff, beta, dbeta = blend_offset(m, radius, self.blending_C)
        point = fc + beta * (own - fc) + off
        dm6 = np.hstack([np.zeros((3, 3)), dm])
        dpoint = (dfc + beta * (down - dfc) + np.outer(own - fc, dbeta @ dm6) + doff @ dm6)
        return ContactGeometry(depth, force_dir, w5, w6, point, sin_alpha,
                               self._state(depth, sin_alpha, w5, w6, p5, R5),
                               dnormal=dnormal, dpoint=dpoint, depth_normal=normal)

    def _support(self, R: np.ndarray, centre: np.ndarray, axes: np.ndarray,
                 d: np.ndarray, hessian: bool = False):
        """Support point and support function of a hyperellipsoid (eq. 2.2) in direction d.

        h(d) = (sum |a_i d_i|^p)^(1/p), p = n/(n-1), in the body frame; the
        support point is its gradient, and with ``hessian`` also its Hessian
        (world axes), the derivative of the support point by the direction.
        """
        p = self.p_support
        dl = R.T @ d
        ad = np.maximum(np.abs(axes * dl), 1e-15)
        h = float((ad ** p).sum() ** (1.0 / p))
        g = axes * np.sign(dl) * ad ** (p - 1.0)
        s_local = g * h ** (1.0 - p)
        if not hessian:
            return centre + R @ s_local, h + float(centre @ d)
        H = (p - 1.0) * h ** (1.0 - p) * (np.diag(axes ** 2 * ad ** (p - 2.0)) - np.outer(g, g) / h ** p)
        return centre + R @ s_local, h + float(centre @ d), R @ H @ R.T

    def _overlap_on_sphere(self, R5: np.ndarray, p5: np.ndarray):
        """o(n), its tangent gradient and Hessian, support points and Hessians at unit n."""
        def evaluate(n):
            w6, H6, S6 = self._support(self.R_K6_C6, self.p_K6_C6, self.axes6, n, hessian=True)
            w5, H5, S5 = self._support(R5, p5, self.axes5, -n, hessian=True)
            depth = H6 + H5
            T = _tangent_basis(n)
            grad = T.T @ (w6 - w5)
            hess = T.T @ (S5 + S6) @ T - depth * np.eye(2)
            return depth, grad, hess, w5, w6, S5, S6, T
        return evaluate

    def _refine_hyperellipsoid(self, R5, p5, n_coal, sin_alpha) -> ContactGeometry | None:
        """Penetration of two hyperellipsoids (thesis 2.2.2, eq. 2.2).

        The depth is the minimum over unit n of the overlap o(n) = H6(n) + H5(-n)
        (H: support functions); at the minimum d = s6(n) - s5(-n) is parallel to
        n, so the support points have antiparallel normals and o is the distance
        between their tangent planes. Newton on the sphere with the analytic
        support Hessians S, warm-started from coal's normal: the tangent
        Hessian of o is T^T (S5 + S6) T - o I.
        """
        n = n_coal / np.linalg.norm(n_coal)
        evaluate = self._overlap_on_sphere(R5, p5)
        depth, grad, hess, w5, w6, S5, S6, T = evaluate(n)
        for _ in range(_NEWTON_MAX_IT):
            if np.abs(grad).max() < _TOLERANCE_M:
                break
            step = T @ np.linalg.solve(hess, grad)
            scale = min(1.0, 0.2 / max(float(np.sqrt(step @ step)), 1e-300))  # <= ~11 deg a step
            # backtracking by thirds: at the cusps of the support function (a
            # direction component crossing zero, o ~ |x|^(4/3)) the full Newton
            # step is 3x too long and 1/3 of it lands on the cusp
            for _ in range(40):
                n_try = n - scale * step
                n_try /= np.sqrt(n_try @ n_try)
                trial = evaluate(n_try)
                if trial[0] <= depth:
                    break
                scale /= 3.0
            moved = scale * float(np.sqrt(step @ step))
            decrease = depth - trial[0]
            n = n_try
            depth, grad, hess, w5, w6, S5, S6, T = trial
            if moved < 1e-12 or 0.0 <= decrease < 1e-17:
                break
        else:
            raise ArithmeticError(f"{self.side} hyperellipsoid contact: normal did not converge")
        if depth <= 0.0:
            return None
        # Linearisation of the optimum for a rigid displacement delta of C5:
        # ds5 (fixed direction) = Q delta, (T^T (S5 + S6) T - u I) dn_t = T^T Q,
        # dn = T dn_t, dpoint = ((S6 - S5) dn + Q) / 2.
        Q = np.hstack([np.eye(3), -skew(w5) - S5 @ skew(n)])
        dn = T @ np.linalg.solve(hess, T.T @ Q)
        dpoint = 0.5 * ((S6 - S5) @ dn + Q)
        return ContactGeometry(depth, n, w5, w6, 0.5 * (w5 + w6), sin_alpha, "contact",
                               dnormal=dn, dpoint=dpoint)

    def _state(self, depth, sin_alpha, w5, w6, p5, R5) -> str:
        """Classify the situation of Figure 2.13 from the witness points."""
        if depth >= 2.0 * min(self.r5, self.r6) * sin_alpha:
            return "face-face"  # even the shallowest rim point penetrates
        tol = 1e-6
        d5 = w5 - p5
        on_rim5 = np.linalg.norm(d5 - (d5 @ R5[:, 2]) * R5[:, 2]) > self.r5 - tol
        d6 = w6 - self.p_K6_C6
        z6 = self.R_K6_C6[:, 2]
        on_rim6 = np.linalg.norm(d6 - (d6 @ z6) * z6) > self.r6 - tol
        if on_rim5 and on_rim6:
            return "edge-edge"
        if on_rim6:
            return "face-edge"
        return "edge-face"


def _tangent_basis(n: np.ndarray) -> np.ndarray:
    """Two unit vectors (3, 2) orthogonal to the unit vector n and to each other."""
    t1 = cross(n, np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    t1 /= np.sqrt(t1 @ t1)
    return np.column_stack([t1, cross(n, t1)])


def _convex(points: np.ndarray) -> coal.ConvexBase:
    vec = coal.StdVec_Vec3s()
    for p in points:
        vec.append(np.asarray(p, dtype=float))
    return coal.Convex.convexHull(vec, False, None)
