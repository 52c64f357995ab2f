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
from spinehil.core.spatial import cross, skew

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


def _request(tolerance: float = _TOLERANCE_M, contact: bool = True) -> coal.CollisionRequest:
    """coal's collision request at ``tolerance`` [m]; ``contact`` False: GJK's answer alone (do
    the shapes overlap, and a lower bound of their distance where not), no EPA."""
    req = coal.CollisionRequest()
    req.num_max_contacts = 1
    req.enable_contact = contact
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
        self.overlap_request = (_request(contact=False), _request(_FAST_TOLERANCE_M, contact=False))
        self.overlap_result = coal.CollisionResult()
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
            self.order = order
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

        # radius [m] of a ball about the C5 facet frame that holds the C5 shape (motion bounds)
        self.bound5 = float(np.sqrt(self.r5 ** 2 + self.h5 ** 2) if model == "cylinder"
                            else np.sqrt(body5.a ** 2 + body5.b ** 2 + body5.c ** 2))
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

    def collide_into(self, R5: np.ndarray, p5: np.ndarray, precise: bool, row: np.ndarray) -> bool:
        """coal's collision at the world pose (R5, p5) of the C5 facet into a contact row of
        :mod:`vertebra_model.kernels` (depth, coal's normal from C5 to C6, witness on C5; the
        mode is the caller's). False, and the row untouched, when apart (the hot path of
        :meth:`coal_contact`)."""
        tf5, res = self.tf5, self.result
        tf5.setTransform(R5, p5)
        res.clear()
        if not self.collide(tf5, self.tf6, self.request if precise else self.request_fast, res):
            return False
        c = res.getContact(0)
        depth = -c.penetration_depth
        if depth <= 0.0:
            return False
        row[kernels.C_DEPTH] = depth
        row[kernels.C_N:kernels.C_N + 3] = c.normal
        row[kernels.C_W5:kernels.C_W5 + 3] = c.getNearestPoint1()
        return True

    def overlaps(self, R5: np.ndarray, p5: np.ndarray, precise: bool) -> bool:
        """coal's GJK alone at the world pose (R5, p5) of the C5 facet: may the shapes overlap?
        False only where GJK proves them apart by more than its tolerance (``overlap_result``
        keeps the distance bound): within it, GJK alone answered "apart" for plates 0.6 um into
        each other, which coal's EPA finds. A rim on a face needs neither
        (:func:`vertebra_model.kernels._face_contact`)."""
        tf5, res = self.tf5, self.overlap_result
        req = self.overlap_request[0 if precise else 1]
        tf5.setTransform(R5, p5)
        res.clear()
        return bool(self.collide(tf5, self.tf6, req, res)) or res.distance_lower_bound <= req.gjk_tolerance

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
        force_dir, point, dpoint, dnormal, sin_alpha, u, nu, w = kernels.cylinder_contact(
            R_J, p_J, self.geo, np.asarray(normal), depth, np.asarray(w5), self.blending_C)
        if u <= 0.0:
            return None
        return ContactGeometry(u, force_dir, w, w6, point, sin_alpha,
                               self._state(depth, sin_alpha, w5, w6, p5, R5),
                               dnormal=dnormal, dpoint=dpoint, depth_normal=nu)

    def _support(self, R: np.ndarray, centre: np.ndarray, axes: np.ndarray, d: np.ndarray):
        """Support point and support function of a hyperellipsoid (eq. 2.2) in direction d.

        h(d) = (sum |a_i d_i|^p)^(1/p), p = n/(n-1), in the body frame; the
        support point is its gradient. Used for the starting guess only.
        """
        p = self.p_support
        dl = R.T @ d
        ad = np.maximum(np.abs(axes * dl), 1e-15)
        h = float((ad ** p).sum() ** (1.0 / p))
        s_local = axes * np.sign(dl) * ad ** (p - 1.0) * h ** (1.0 - p)
        return centre + R @ s_local, h + float(centre @ d)

    def _surface(self, R: np.ndarray, centre: np.ndarray, axes: np.ndarray, face: float,
                 xi: np.ndarray):
        """A hyperellipsoid's face point and normal parametrised by the local (x, y) of the point.

        z = face c (1 - |x/a|^n - |y/b|^n)^(1/n); the outward normal is along
        the gradient (x^(n-1)/a^n, ...), smooth in (x, y), unlike the
        support point as a function of the normal, which has cube-root cusps
        where a component of the normal vanishes (as the common normal of two
        flat facets nearly does). Returns world point, unit normal and their
        derivatives (3, 2) by (x, y).
        """
        a, b, c = axes
        x, y = xi
        k = self.order
        r = 1.0 - abs(x / a) ** k - abs(y / b) ** k
        if r <= 1e-12:
            raise ArithmeticError(f"{self.side} hyperellipsoid contact point left the facet face")
        z = face * c * r ** (1.0 / k)

        def g(t, s):   # d/dt of |t/s|^k / k: the gradient component
            return np.sign(t) * abs(t) ** (k - 1) / s ** k

        def dg(t, s):
            return (k - 1) * abs(t) ** (k - 2) / s ** k

        m = np.array([g(x, a), g(y, b), g(z, c)])
        dz = -np.array([m[0], m[1]]) / m[2]
        dm = np.array([[dg(x, a), 0.0], [0.0, dg(y, b)], dg(z, c) * dz])
        nm = np.sqrt(m @ m)
        mh = m / nm
        point = centre + R @ np.array([x, y, z])
        dpoint = R @ np.array([[1.0, 0.0], [0.0, 1.0], dz])
        return point, R @ mh, dpoint, R @ ((np.eye(3) - np.outer(mh, mh)) @ dm / nm)

    def refine_hyperellipsoid(self, R5, p5, n_coal, sin_alpha) -> ContactGeometry | None:
        """Penetration of two hyperellipsoids (thesis 2.2.2, eq. 2.2).

        The contact is the pair of face points x6, x5 with antiparallel normals
        (n5 = -n6) joined by a line along n6; the depth u = n6 . (x6 - x5) is the
        distance between their tangent planes (the minimum translation distance).
        Newton on the four local face coordinates (:meth:`_surface`), started at
        the support points in coal's normal: T^T (n5 + n6) = 0, T^T (x6 - x5) = 0
        with T a tangent basis of n6 (T turns with n6: the -u N6 term).
        """
        n0 = n_coal / np.linalg.norm(n_coal)
        s6, _ = self._support(self.R_K6_C6, self.p_K6_C6, self.axes6, n0)
        s5, _ = self._support(R5, p5, self.axes5, -n0)
        xi6 = (self.R_K6_C6.T @ (s6 - self.p_K6_C6))[:2]
        xi5 = (R5.T @ (s5 - p5))[:2]
        for _ in range(_NEWTON_MAX_IT):
            x6, n6, X6, N6 = self._surface(self.R_K6_C6, self.p_K6_C6, self.axes6, self.face6_sign, xi6)
            x5, n5, X5, N5 = self._surface(R5, p5, self.axes5, self.face5_sign, xi5)
            T = _tangent_basis(n6)
            e = np.concatenate([T.T @ (n5 + n6), T.T @ (x6 - x5)])
            # d(T^T) (x6 - x5) = -u T^T dn6 since x6 - x5 = u n6 at the solution
            u = float(n6 @ (x6 - x5))
            Jac = np.block([[T.T @ N6, T.T @ N5], [T.T @ (X6 - u * N6), -T.T @ X5]])
            step = _solve(Jac, e)
            step *= min(1.0, 0.1 * self.axes6[:2].min() / max(float(np.abs(step).max()), 1e-300))
            xi6, xi5 = xi6 - step[:2], xi5 - step[2:]
            if np.abs(step).max() < 1e-14:
                break
        else:
            raise ArithmeticError(f"{self.side} hyperellipsoid contact: no common normal found")
        x6, n6, X6, N6 = self._surface(self.R_K6_C6, self.p_K6_C6, self.axes6, self.face6_sign, xi6)
        x5, n5, X5, N5 = self._surface(R5, p5, self.axes5, self.face5_sign, xi5)
        depth = float(n6 @ (x6 - x5))
        if depth <= 0.0:
            return None
        # Linearisation for a rigid displacement delta of C5 (x5, n5 move with
        # C5 at fixed xi5): Jac dxi = -de/ddelta; dn = N6 dxi6;
        # dpoint = (X6 dxi6 + X5 dxi5 + [I, -[x5]x]) / 2.
        T = _tangent_basis(n6)
        Jac = np.block([[T.T @ N6, T.T @ N5], [T.T @ (X6 - depth * N6), -T.T @ X5]])
        P5 = np.hstack([np.eye(3), -skew(x5)])
        de = np.vstack([T.T @ np.hstack([np.zeros((3, 3)), -skew(n5)]), -T.T @ P5])
        dxi = -_solve(Jac, de)
        dn = N6 @ dxi[:2]
        dpoint = 0.5 * (X6 @ dxi[:2] + X5 @ dxi[2:] + P5)
        return ContactGeometry(depth, n6, x5, x6, 0.5 * (x5 + x6), sin_alpha, "contact",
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


def _solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A x = b; the least-norm solution where A is singular (two flat apexes face to face:
    a 4th-order surface has zero curvature there, so the common normal fixes no point)."""
    try:
        return np.linalg.solve(A, b)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(A, b, rcond=1e-12)[0]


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
