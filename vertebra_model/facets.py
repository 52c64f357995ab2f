"""Facet-joint contact geometry with coal (thesis 2.2.2 and 2.3.2).

Two variants, selectable:

* ``cylinder`` (the thesis's MOBILE model, 2.3.2): each facet is a thin
  cylinder (plate); the contact of their end faces covers the four situations
  of Figure 2.13 (edge-face, face-edge, edge-edge, face-face). coal's GJK/EPA
  gives penetration depth, normal and witness points; the force acts along the
  penetrated face's normal at the point blended by eq. 2.6
  (:func:`vertebra_model.kernels.cylinder_contact`).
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

from vertebra_model import kernels
from vertebra_model.parameters import FacetBody
from vertebra_model.spatial import cross, skew

FACET_MODELS = ("cylinder", "hyperellipsoid")
# coal's GJK/EPA tolerances [m]: the facet law is 1.2e6 N/m stiff, so the
# default 1e-6 m would be ~0.2 N of noise. The statics need 1e-10 m (1e-4 N,
# below the 1e-10 relative residual); the HIL wrench uses 1e-8 m (~3e-4 N of
# depth noise measured, far below the 0.625 N load cell) at half the cost.
_TOLERANCE_M = 1e-10
_FAST_TOLERANCE_M = 1e-8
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


def _request(tolerance: float = _TOLERANCE_M) -> coal.CollisionRequest:
    req = coal.CollisionRequest()
    req.num_max_contacts = 1
    req.enable_contact = True
    req.gjk_tolerance = tolerance
    req.epa_tolerance = tolerance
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
        self.request_fast = _request(_FAST_TOLERANCE_M)
        if model == "cylinder":
            self.shape5 = coal.Cylinder(body5.radius, 2.0 * body5.half_height)
            self.shape6 = coal.Cylinder(body6.radius, 2.0 * body6.half_height)
        else:
            # coal does the broad phase on inscribed hulls, with a margin that
            # covers their sag; the depth is then refined on the exact surfaces.
            self.shape5 = _convex(hyperellipsoid_points(body5.a, body5.b, body5.c, order))
            self.shape6 = _convex(hyperellipsoid_points(body6.a, body6.b, body6.c, order))
            self.request.security_margin = _HULL_MARGIN_M
            self.request_fast.security_margin = _HULL_MARGIN_M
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

        self.geo = np.concatenate([self.R_J_C5.ravel(), self.p_J_C5, self.R_K6_C6.ravel(),
                                   self.p_K6_C6, [self.face5_sign, self.face6_sign, self.h5,
                                                  self.h6, self.r5, self.r6]])
        assert self.geo.shape == (kernels.GEO_WIDTH,)

    def pose_C5(self, R_J: np.ndarray, p_J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World pose of the C5 facet frame given the world pose (R_J, p_J) of frame J."""
        return R_J @ self.R_J_C5, R_J @ self.p_J_C5 + p_J

    def coal_contact(self, R_J: np.ndarray, p_J: np.ndarray, R5=None, p5=None, precise=True):
        """coal's collision of the two shapes (hot path).

        Returns None when apart, else (depth [m], normal (direction of the
        force on C5), witness on C5, witness on C6, R5, p5). (R5, p5), the
        world pose of the C5 facet, may be given when already computed;
        ``precise`` False uses the faster 1e-8 m tolerance (HIL wrench).
        """
        if R5 is None:
            R5, p5 = self.pose_C5(R_J, p_J)
        tf5 = self.tf5
        tf5.setRotation(R5)
        tf5.setTranslation(p5)
        res = self.result
        res.clear()
        self.collide(tf5, self.tf6, self.request if precise else self.request_fast, res)
        if not res.isCollision():
            return None
        c = res.getContact(0)
        depth = -c.penetration_depth
        if depth <= 0.0:
            return None
        # coal's normal points from C5 to C6; the force on C5 points back
        return depth, -c.normal, c.getNearestPoint1(), c.getNearestPoint2(), R5, p5

    def contact(self, R_J: np.ndarray, p_J: np.ndarray) -> ContactGeometry | None:
        """Full contact geometry at the world pose (R_J, p_J) of joint frame J; None if apart."""
        raw = self.coal_contact(R_J, p_J)
        if raw is None:
            return None
        depth, normal, w5, w6, R5, p5 = raw
        if self.model == "hyperellipsoid":
            a5 = self.face5_sign * R5[:, 2]
            a6 = self.face6_sign * self.R_K6_C6[:, 2]
            sin_alpha = float(np.sqrt(cross(a5, a6) @ cross(a5, a6)))
            return self.refine_hyperellipsoid(R5, p5, normal, sin_alpha)
        force_dir, point, dpoint, dnormal, sin_alpha = kernels.cylinder_contact(
            R_J, p_J, self.geo, normal, self.blending_C)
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

    def refine_hyperellipsoid(self, R5, p5, n_coal, sin_alpha) -> ContactGeometry | None:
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
