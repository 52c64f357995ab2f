"""Compiled physics of the C5-C6 model (numba): the one home of the force laws.

Everything here is a pure function of arrays, SI units. The public, documented
wrappers are in :mod:`vertebra_model.elements` (force laws) and
:mod:`vertebra_model.model` (assembly); this module exists so the HIL hot path
(``Segment.wrench``) and the Newton tangent run as machine code. numba compiles
on first use and caches the result next to this file.

Conventions: a spatial wrench w = [f; m] is about the K6 origin in K6 axes; a
spatial displacement delta = [dv; dw] of C5 likewise (pinocchio WORLD).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from spinehil.core.errors import SolverError
from spinehil.core.spatial import bryant_angles, cross, rot_x, rot_y, rot_z, skew

# Layout of a row of the per-facet geometry array (constant per segment).
G_RJ5, G_PJ5, G_R6, G_P6 = 0, 9, 12, 21          # R_J_C5 (9), p_J_C5 (3), R_K6_C6 (9), p_K6_C6 (3)
G_S5, G_S6, G_H5, G_H6, G_R5, G_RR6 = 24, 25, 26, 27, 28, 29
GEO_WIDTH = 30
# Layout of a row of the per-facet contact input: mode, depth, normal, witness on C5. The normal
# is coal's as coal gives it (from C5 to C6) in MODE_CYLINDER, the force's direction on C5 in
# MODE_GIVEN.
C_MODE, C_DEPTH, C_N, C_W5 = 0, 1, 2, 5
CONTACT_WIDTH = 8
MODE_NONE, MODE_CYLINDER, MODE_GIVEN = 0, 1, 2
# Layout of a row of the per-facet output.
O_F, O_POINT, O_DIR, O_SIN = 0, 1, 4, 7
FACET_OUT_WIDTH = 8


# ----------------------------------------------------------------- small helpers


@njit(cache=True)
def point_map(p):
    """[I, -[p]x]: motion of the material point p for a spatial displacement (3, 6)."""
    P = np.zeros((3, 6))
    P[0, 0] = P[1, 1] = P[2, 2] = 1.0
    P[:, 3:] = -skew(p)
    return P



# ----------------------------------------------------------------- small linear algebra
# Explicit loops: numba sends `@` to BLAS, whose call costs more than a 3x3 or 6x6 product.

@njit(cache=True)
def dot3(a, b):
    """a . b of two 3-vectors."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True)
def mat_mul(A, B):
    """A @ B of small matrices (m, k) x (k, n)."""
    m, k = A.shape
    n = B.shape[1]
    out = np.zeros((m, n))
    for i in range(m):
        for j in range(n):
            s = 0.0
            for l in range(k):
                s += A[i, l] * B[l, j]
            out[i, j] = s
    return out


@njit(cache=True)
def mat_vec(A, x):
    """A @ x of a small matrix."""
    m, k = A.shape
    out = np.zeros(m)
    for i in range(m):
        s = 0.0
        for l in range(k):
            s += A[i, l] * x[l]
        out[i] = s
    return out


@njit(cache=True)
def mat_t_vec(A, x):
    """A^T @ x of a small matrix."""
    k, n = A.shape
    out = np.zeros(n)
    for j in range(n):
        s = 0.0
        for l in range(k):
            s += A[l, j] * x[l]
        out[j] = s
    return out


@njit(cache=True)
def solve(A, b):
    """(x, ok): A x = b by Gaussian elimination with partial pivoting (the algorithm of LAPACK's
    gesv) for a small square A; ok False where a pivot is exactly zero (A singular)."""
    n = A.shape[0]
    M = A.copy()
    x = b.copy()
    for c in range(n):
        p = c
        for r in range(c + 1, n):
            if abs(M[r, c]) > abs(M[p, c]):
                p = r
        if M[p, c] == 0.0:
            return x, False
        if p != c:
            for j in range(n):
                M[c, j], M[p, j] = M[p, j], M[c, j]
            x[c], x[p] = x[p], x[c]
        for r in range(c + 1, n):
            f = M[r, c] / M[c, c]
            if f != 0.0:
                for j in range(c + 1, n):
                    M[r, j] -= f * M[c, j]
                x[r] -= f * x[c]
    for c in range(n - 1, -1, -1):
        s = x[c]
        for j in range(c + 1, n):
            s -= M[c, j] * x[j]
        x[c] = s / M[c, c]
    return x, True


@njit(cache=True)
def _rotate_flat(R, g, o):
    """R @ G for the row-major 3x3 G stored in g[o:o + 9]."""
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = R[i, 0] * g[o + j] + R[i, 1] * g[o + 3 + j] + R[i, 2] * g[o + 6 + j]
    return out


@njit(cache=True)
def _transform_flat(R, t, g, o):
    """R @ g[o:o + 3] + t."""
    out = np.empty(3)
    for i in range(3):
        out[i] = R[i, 0] * g[o] + R[i, 1] * g[o + 1] + R[i, 2] * g[o + 2] + t[i]
    return out


# ----------------------------------------------------------------- force laws

@njit(cache=True)
def disc_force(q, v, k_pos, k_neg, b):
    """Bilinear disc spring-dampers (thesis 2.2.1): generalized force and stiffness diagonal."""
    tau = np.empty(6)
    kd = np.empty(6)
    for i in range(6):
        kd[i] = k_pos[i] if q[i] >= 0.0 else k_neg[i]
        tau[i] = -(kd[i] * q[i] + b[i] * v[i])
    return tau, kd


@njit(cache=True)
def ligament_elastic(eps, E, F, toe):
    """Chazal curve (Table 2.5): F_el, dF_el/deps, failed for one ligament (E, F: 4 points).

    Slack below 0; a quadratic toe over [0, toe] joins the first segment C1
    (which is shifted by slope * toe / 2); plateau at F_max past eps_max.
    """
    if eps <= 0.0:
        return 0.0, 0.0, False
    s0 = (F[1] - F[0]) / (E[1] - E[0])
    if eps < toe:
        return 0.5 * s0 * eps * eps / toe, s0 * eps / toe, False
    shift = 0.5 * s0 * toe
    if eps >= E[3]:
        return F[3] - shift, 0.0, True                # failed: plateau at F_max
    k = 0 if eps < E[1] else (1 if eps < E[2] else 2)
    slope = (F[k + 1] - F[k]) / (E[k + 1] - E[k])
    return F[k] + slope * (eps - E[k]) - shift, slope, False


@njit(cache=True)
def ligament_tension(eps, length_rate, l0, E, F, toe, b_l, strain_rate):
    """Eq. 2.1: tension [N], dF/dl [N/m] (elastic part), failed flag; tension only."""
    F_el, dF, failed = ligament_elastic(eps, E, F, toe)
    if eps < 0.0:
        return 0.0, 0.0, False
    rate = length_rate / l0 if strain_rate else length_rate
    return max(F_el + b_l * rate, 0.0), dF / l0, failed


@njit(cache=True)
def contact_law(u, u_rate, k_quad, u_t, k_lin, b_f):
    """Eqs. 2.3/2.5: facet force [N] and dF/du [N/m]; never tensile."""
    if u <= 0.0:
        return 0.0, 0.0
    if u <= u_t:
        F_el, k = k_quad * u * u, 2.0 * k_quad * u
    else:
        F_el, k = k_quad * u_t * u_t + k_lin * (u - u_t), k_lin
    return max(F_el + b_f * u_rate, 0.0), k


@njit(cache=True)
def blend_offset(m, radius, C):
    """Eq. 2.6 along the rim direction m (|m| = sin alpha): offset, d offset/dm, beta, d beta/dm."""
    s = math.sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2])
    if s < 1e-9:
        dbeta = C * m / s if s > 0.0 else np.zeros(3)
        return radius * C * m, radius * C * np.eye(3), C * s, dbeta
    e = math.exp(-C * s)
    g = (1.0 - e) / s
    dg = -0.5 * C * C if s < 1e-6 else (C * s * e - (1.0 - e)) / (s * s)
    mhat = m / s
    return (radius * g * m, radius * (g * np.eye(3) + dg * s * np.outer(mhat, mhat)),
            1.0 - e, C * e * mhat)


# ----------------------------------------------------------------- cylinder facets

@njit(cache=True)
def _t3(x):
    """A 3-vector as a tuple (numba keeps tuples in registers: no allocation)."""
    return (x[0], x[1], x[2])


@njit(cache=True)
def _a3(x):
    """A 3-tuple as an array."""
    out = np.empty(3)
    out[0], out[1], out[2] = x[0], x[1], x[2]
    return out


@njit(cache=True)
def _rim_candidate(a5, a6, face5, face6, g, edge5):
    """One face of a cylinder pair as the penetrated one (2.3.2): C5's rim on C6's face
    (``edge5``) or C6's rim on C5's face. a5, a6: the plates' axes, scaled by their sides (3-tuples);
    face5, face6: their facing face centres [m]; g: the pair's geometry row.
    Returns (m: the direction in the penetrating plate's face plane towards the other plate,
    |m|, that face's centre, its radius [m], the force direction on C5 (the penetrated face's
    normal), e: the deepest rim point [m], depth [m]: how far e lies below the penetrated face
    (eq. 2.4, u = c^T n2 + r1 sin(alpha)), e's squared distance from the penetrated face's axis
    [m^2] and that face's radius [m])."""
    c56 = a6[0] * a5[0] + a6[1] * a5[1] + a6[2] * a5[2]
    if edge5:
        m = (-a6[0] + c56 * a5[0], -a6[1] + c56 * a5[1], -a6[2] + c56 * a5[2])   # towards C6 in C5's face plane
        own, radius = face5, g[G_R5]
        other, oa, other_radius = face6, a6, g[G_RR6]
        fd = a6                                         # C6's face normal is fixed
    else:
        m = (-a5[0] + c56 * a6[0], -a5[1] + c56 * a6[1], -a5[2] + c56 * a6[2])   # towards C5 in C6's face plane
        own, radius = face6, g[G_RR6]
        other, oa, other_radius = face5, a5, g[G_R5]
        fd = (-a5[0], -a5[1], -a5[2])
    sm = math.sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2])
    if sm > 1e-12:
        e = (own[0] + radius * m[0] / sm, own[1] + radius * m[1] / sm, own[2] + radius * m[2] / sm)
    else:
        e = own
    d = (e[0] - other[0], e[1] - other[1], e[2] - other[2])
    dd = d[0] * oa[0] + d[1] * oa[1] + d[2] * oa[2]
    lat = (d[0] - dd * oa[0], d[1] - dd * oa[1], d[2] - dd * oa[2])
    depth = ((other[0] - e[0]) * oa[0] + (other[1] - e[1]) * oa[1] + (other[2] - e[2]) * oa[2])
    return m, sm, own, radius, fd, e, depth, lat[0] * lat[0] + lat[1] * lat[1] + lat[2] * lat[2], other_radius


@njit(cache=True)
def cylinder_contact(R, t, geo, normal, depth, witness, C, tangent=True):
    """Force direction, depth, blended point and derivatives of one cylinder pair (2.3.2).

    R, t: world pose of the disc joint frame J; geo: the pair's geometry row;
    normal, depth, witness: coal's contact normal (direction of the force on
    C5), penetration and witness point on C5; C: eq. 2.6.

    The penetrated face is the one whose normal coal's normal is closer to, and
    the force acts along that face's normal. Where the deepest rim point of the
    penetrating cylinder lies over the penetrated face, the depth is eq. 2.4,
    u = c^T n2 + r1 sin(alpha) (smooth, where coal's EPA on the curved rim jumps
    by ~1e-9 m between polytope facets); elsewhere (edge-edge) coal's depth
    stands. The point moves along the penetrating cylinder's radius from the mid
    face centre (the midpoint of the two face centres, so nothing jumps when
    the penetrated face changes near parallel; docs/vertebra_model.md) to its rim by
    beta = 1 - exp(-C sin alpha) (eq. 2.6).
    Returns (force_dir, point, dpoint (3, 6), dnormal (3, 6), sin_alpha,
    depth, depth normal, depth witness): d(depth) = -depth_normal . dx(witness).
    """
    # the C5 facet pose R5 = R R_J5, p5 = R p_J5 + t: only its axis and centre are needed
    g5 = geo[G_RJ5:G_RJ5 + 9]
    gp = geo[G_PJ5:G_PJ5 + 3]
    s5, s6, h5, h6 = geo[G_S5], geo[G_S6], geo[G_H5], geo[G_H6]
    z5 = (R[0, 0] * g5[2] + R[0, 1] * g5[5] + R[0, 2] * g5[8],
          R[1, 0] * g5[2] + R[1, 1] * g5[5] + R[1, 2] * g5[8],
          R[2, 0] * g5[2] + R[2, 1] * g5[5] + R[2, 2] * g5[8])
    p5 = (R[0, 0] * gp[0] + R[0, 1] * gp[1] + R[0, 2] * gp[2] + t[0],
          R[1, 0] * gp[0] + R[1, 1] * gp[1] + R[1, 2] * gp[2] + t[1],
          R[2, 0] * gp[0] + R[2, 1] * gp[1] + R[2, 2] * gp[2] + t[2])
    a5 = (s5 * z5[0], s5 * z5[1], s5 * z5[2])
    a6 = (s6 * geo[G_R6 + 2], s6 * geo[G_R6 + 5], s6 * geo[G_R6 + 8])
    cx = a5[1] * a6[2] - a5[2] * a6[1]
    cy = a5[2] * a6[0] - a5[0] * a6[2]
    cz = a5[0] * a6[1] - a5[1] * a6[0]
    sin_alpha = math.sqrt(cx * cx + cy * cy + cz * cz)
    face5 = (p5[0] + h5 * a5[0], p5[1] + h5 * a5[1], p5[2] + h5 * a5[2])
    face6 = (geo[G_P6] + h6 * a6[0], geo[G_P6 + 1] + h6 * a6[1], geo[G_P6 + 2] + h6 * a6[2])
    fc = (0.5 * (face5[0] + face6[0]), 0.5 * (face5[1] + face6[1]), 0.5 * (face5[2] + face6[2]))
    c56 = a6[0] * a5[0] + a6[1] * a5[1] + a6[2] * a5[2]
    n = _t3(normal)
    edge5 = (abs(n[0] * a6[0] + n[1] * a6[1] + n[2] * a6[2])
             >= abs(n[0] * a5[0] + n[1] * a5[1] + n[2] * a5[2]))
    m, sm, own, radius, fd, e, u, lat2, other_radius = _rim_candidate(a5, a6, face5, face6, geo, edge5)
    force_dir = _a3(fd)
    if lat2 <= other_radius * other_radius:             # eq. 2.4 at the deepest rim point, over the face
        depth = u
        witness = _a3(e)
        depth_normal = force_dir
    else:
        witness = witness.copy()
        depth_normal = normal.copy()
    # eq. 2.6 (blend_offset): the offset r g(|m|) m and beta
    if sm < 1e-9:
        k_off, beta = radius * C, C * sm
    else:
        ex = math.exp(-C * sm)
        k_off, beta = radius * ((1.0 - ex) / sm), 1.0 - ex
    point = np.empty(3)
    for i in range(3):
        point[i] = fc[i] + beta * (own[i] - fc[i]) + k_off * m[i]
    dnormal = np.zeros((3, 6))
    if not tangent:
        return force_dir, point, dnormal, dnormal, sin_alpha, depth, depth_normal, witness
    a5v, a6v, ownv, fcv, mv = _a3(a5), _a3(a6), _a3(own), _a3(fc), _a3(m)
    off, doff, beta, dbeta = blend_offset(mv, radius, C)
    w_rot = -skew(a5v)                                  # d(a5) = w_rot d(omega)
    dfc = 0.5 * point_map(_a3(face5))                   # C6 is fixed
    Mm = np.empty((3, 3))
    if edge5:
        for i in range(3):
            for j in range(3):
                Mm[i, j] = a5v[i] * a6v[j] + (c56 if i == j else 0.0)
        down = 2.0 * dfc
    else:
        for i in range(3):
            for j in range(3):
                Mm[i, j] = a6v[i] * a6v[j] - (1.0 if i == j else 0.0)
        down = np.zeros((3, 6))
        dnormal[:, 3:] = skew(a5v)                      # turns with C5's face
    dm = mat_mul(Mm, w_rot)
    dm6 = np.zeros((3, 6))
    dm6[:, 3:] = dm
    gb = mat_t_vec(dm6, dbeta)                          # dbeta @ dm6
    h = mat_mul(doff, dm6)
    r = ownv - fcv
    dpoint = np.empty((3, 6))
    for i in range(3):
        for j in range(6):
            dpoint[i, j] = dfc[i, j] + beta * (down[i, j] - dfc[i, j]) + r[i] * gb[j] + h[i, j]
    return force_dir, point, dpoint, dnormal, sin_alpha, depth, depth_normal, witness


# [m] two candidates' overlaps closer than this are a tie that coal's EPA decides (its
# tolerance is 1e-8 m)
FACE_TIE_M = 1e-7


@njit(cache=True)
def _rim_on_face(f, g, edge5):
    """:func:`_rim_candidate` at the C5 facet pose of the facet row f (R5 row-major 0:9, p5
    9:12, :func:`_facet_poses_into`), geometry row g. Returns (depth [m]: the shapes' overlap
    along the face normal; margin [m]: the face's radius less the rim point's distance from the
    face's axis (negative: not over the face); the force direction on C5; the rim point)."""
    s5, s6, h5, h6 = g[G_S5], g[G_S6], g[G_H5], g[G_H6]
    a5 = (s5 * f[2], s5 * f[5], s5 * f[8])
    a6 = (s6 * g[G_R6 + 2], s6 * g[G_R6 + 5], s6 * g[G_R6 + 8])
    face5 = (f[9] + h5 * a5[0], f[10] + h5 * a5[1], f[11] + h5 * a5[2])
    face6 = (g[G_P6] + h6 * a6[0], g[G_P6 + 1] + h6 * a6[1], g[G_P6 + 2] + h6 * a6[2])
    _, _, _, _, fd, e, depth, lat2, other_radius = _rim_candidate(a5, a6, face5, face6, g, edge5)
    return depth, other_radius - math.sqrt(lat2), fd, e


@njit(cache=True)
def _face_contact(f, g, row):
    """A cylinder pair's contact row where the contact is a rim on a face, without coal (the facet
    row f, :func:`_facet_poses_into`; geometry row g). Of the two candidates
    (:func:`_rim_on_face`), the one of the lesser overlap is taken (the penetration depth is the
    least overlap over all directions) when that overlap is positive, less than the other's by
    more than :data:`FACE_TIE_M`, and no larger than its rim point's margin on the face (a
    sideways escape would be no shorter) nor than either plate's half thickness (nor would an
    escape through the other side): then it is the face coal's EPA normal chooses in
    :func:`cylinder_contact`, and the depth, force direction and witness are those of eq. 2.4
    there. Such a rim point lies inside the other plate, so the pair overlaps, and coal's GJK
    need not be asked either. False (the row untouched) for a rim on a rim, a near tie, a
    contact deeper than its margin, or plates that may be apart: those are coal's."""
    d5, m5, f5, e5 = _rim_on_face(f, g, True)
    d6, m6, f6, e6 = _rim_on_face(f, g, False)
    if d6 < d5:
        d5, m5, f5, e5, d6 = d6, m6, f6, e6, d5
    if not (0.0 < d5 <= min(m5, g[G_H5], g[G_H6]) and d6 - d5 > FACE_TIE_M):
        return False
    row[C_MODE] = MODE_CYLINDER
    row[C_DEPTH] = d5
    for i in range(3):
        row[C_N + i] = -f5[i]                 # as coal gives it: from C5 to C6
        row[C_W5 + i] = e5[i]
    return True


# ----------------------------------------------------------------- assembly

@njit(cache=True)
def add_point_force(w, D, p, f, A, wp, tangent):
    """Add a force f at point p to the wrench w; with ``tangent`` its derivative to D.

    f changes as df = A dx(wp) (dx = [I, -[wp]x] delta: motion of the material
    point wp of C5); the arm moves with p: d(p x f) = -[f]x dp + [p]x df. In
    3x3 blocks: D += [[A, -A [wp]x], [[p]x A - [f]x, [f]x [p]x - [p]x A [wp]x]].
    """
    w[0] += f[0]
    w[1] += f[1]
    w[2] += f[2]
    w[3] += p[1] * f[2] - p[2] * f[1]
    w[4] += p[2] * f[0] - p[0] * f[2]
    w[5] += p[0] * f[1] - p[1] * f[0]
    if tangent:
        Sw, Sp, Sf = skew(wp), skew(p), skew(f)
        ASw = mat_mul(A, Sw)
        SpA = mat_mul(Sp, A)
        SfSp = mat_mul(Sf, Sp)
        SpASw = mat_mul(Sp, ASw)
        for i in range(3):
            for j in range(3):
                D[i, j] += A[i, j]
                D[i, 3 + j] -= ASw[i, j]
                D[3 + i, j] += SpA[i, j] - Sf[i, j]
                D[3 + i, 3 + j] += SfSp[i, j] - SpASw[i, j]


@njit(cache=True)
def jacobian_derivative_term(J, w):
    """G_ij = w . (J_j x J_i) for j < i: d(J_i^T w)/dq_j of a serial chain at fixed w.

    J_j x J_i = [w_j x v_i + v_j x w_i ; w_j x w_i] (motion cross product).
    """
    G = np.zeros((6, 6))
    f0, f1, f2, n0, n1, n2 = w[0], w[1], w[2], w[3], w[4], w[5]
    for i in range(6):
        vi0, vi1, vi2, wi0, wi1, wi2 = J[0, i], J[1, i], J[2, i], J[3, i], J[4, i], J[5, i]
        for j in range(i):
            vj0, vj1, vj2, wj0, wj1, wj2 = J[0, j], J[1, j], J[2, j], J[3, j], J[4, j], J[5, j]
            l0 = wj1 * vi2 - wj2 * vi1 + vj1 * wi2 - vj2 * wi1
            l1 = wj2 * vi0 - wj0 * vi2 + vj2 * wi0 - vj0 * wi2
            l2 = wj0 * vi1 - wj1 * vi0 + vj0 * wi1 - vj1 * wi0
            a0 = wj1 * wi2 - wj2 * wi1
            a1 = wj2 * wi0 - wj0 * wi2
            a2 = wj0 * wi1 - wj1 * wi0
            G[i, j] = f0 * l0 + f1 * l1 + f2 * l2 + n0 * a0 + n1 * a1 + n2 * a2
    return G


@njit(cache=True)
def tissue_forces(q, v, J, R, t, use, disc_k, lig_PJ, lig_P6, lig_l0, lig_E, lig_F, lig_par,
                  law, contacts, geo, given, load, tangent, lig_out, fac_out):
    """Generalized force tau on C5 and tangent K = -d tau/dq (see Segment.evaluate).

    use: (disc, ligaments, facets) switches; disc_k: (3, 6) k_pos, k_neg, b;
    lig_par: (b_l, strain_rate flag, toe strain); law: (k_quad, u_t, k_lin, b_f, C);
    contacts: per facet (mode, depth, coal normal, witness on C5); geo: per facet
    geometry rows; given: per facet (force_dir 3, point 3, dpoint 18, dnormal 18)
    for MODE_GIVEN; load: (flag, F 3, M 3, point in J 3). Writes ligament
    (length, strain, force, failed) and facet (force, point, direction, sin
    alpha) outputs. Returns tau, K, the point-force wrench and the force scale.
    """
    V = mat_vec(J, v)
    v0, om = V[:3], V[3:]
    w = np.zeros(6)
    D = np.zeros((6, 6))
    scale = 0.0
    tau = np.zeros(6)
    K = np.zeros((6, 6))
    if use[0]:
        tau_d, kd = disc_force(q, v, disc_k[0], disc_k[1], disc_k[2])
        tau += tau_d
        for i in range(3):
            scale += abs(tau_d[i]) + abs(tau_d[3 + i]) / 0.01
        if tangent:
            for i in range(6):
                K[i, i] += kd[i]
    if use[1]:
        v0x, v0y, v0z, omx, omy, omz = V[0], V[1], V[2], V[3], V[4], V[5]
        for i in range(lig_l0.shape[0]):
            # scalar arithmetic: no temporaries in the per-ligament loop
            a, b, c = lig_PJ[i, 0], lig_PJ[i, 1], lig_PJ[i, 2]
            px = R[0, 0] * a + R[0, 1] * b + R[0, 2] * c + t[0]
            py = R[1, 0] * a + R[1, 1] * b + R[1, 2] * c + t[1]
            pz = R[2, 0] * a + R[2, 1] * b + R[2, 2] * c + t[2]
            dx, dy, dz = lig_P6[i, 0] - px, lig_P6[i, 1] - py, lig_P6[i, 2] - pz
            length = math.sqrt(dx * dx + dy * dy + dz * dz)
            ux, uy, uz = dx / length, dy / length, dz / length
            eps = (length - lig_l0[i]) / lig_l0[i]
            rate = -(ux * (v0x + omy * pz - omz * py) + uy * (v0y + omz * px - omx * pz)
                     + uz * (v0z + omx * py - omy * px))
            F, dF, failed = ligament_tension(eps, rate, lig_l0[i], lig_E[i], lig_F[i], lig_par[2],
                                             lig_par[0], lig_par[1] > 0.5)
            lig_out[i, 0], lig_out[i, 1], lig_out[i, 2] = length, eps, F
            lig_out[i, 3] = 1.0 if failed else 0.0
            scale += F
            if F > 0.0:
                fx, fy, fz = F * ux, F * uy, F * uz
                if tangent:
                    u = np.array([ux, uy, uz])
                    P = np.array([px, py, pz])
                    A = np.empty((3, 3))
                    for r in range(3):
                        for s in range(3):
                            uu = u[r] * u[s]
                            A[r, s] = -(dF * uu + F / length * ((1.0 if r == s else 0.0) - uu))
                    add_point_force(w, D, P, F * u, A, P, True)
                else:
                    w[0] += fx
                    w[1] += fy
                    w[2] += fz
                    w[3] += py * fz - pz * fy
                    w[4] += pz * fx - px * fz
                    w[5] += px * fy - py * fx
    if use[2]:
        for k in range(contacts.shape[0]):
            mode = int(contacts[k, C_MODE])
            fac_out[k, :] = 0.0
            if mode == MODE_NONE:
                continue
            depth = contacts[k, C_DEPTH]
            nu = contacts[k, C_N:C_N + 3]
            w5 = contacts[k, C_W5:C_W5 + 3]
            if mode == MODE_CYLINDER:
                n, point, dpoint, dnormal, sin_alpha, depth, nu, w5 = cylinder_contact(
                    R, t, geo[k], -nu, depth, w5, law[4], tangent)
            else:
                n = given[k, 0:3].copy()
                point = given[k, 3:6].copy()
                dpoint = given[k, 6:24].copy().reshape(3, 6)
                dnormal = given[k, 24:42].copy().reshape(3, 6)
                sin_alpha = 0.0
            u_rate = -dot3(nu, v0 + cross(om, w5))
            F, kc = contact_law(depth, u_rate, law[0], law[1], law[2], law[3])
            f = F * n
            fac_out[k, O_F] = F
            fac_out[k, O_POINT:O_POINT + 3] = point
            fac_out[k, O_DIR:O_DIR + 3] = n
            fac_out[k, O_SIN] = sin_alpha
            scale += F
            w[:3] += f
            w[3:] += cross(point, f)
            if tangent:
                du = -mat_t_vec(point_map(w5), nu)     # -(nu @ point_map(w5))
                top = np.empty((3, 6))
                for i in range(3):
                    for j in range(6):
                        top[i, j] = kc * n[i] * du[j] + F * dnormal[i, j]
                D[:3] += top
                Sf, Sp = skew(f), skew(point)
                for i in range(3):
                    for j in range(6):
                        D[3 + i, j] += (-(Sf[i, 0] * dpoint[0, j] + Sf[i, 1] * dpoint[1, j] + Sf[i, 2] * dpoint[2, j])
                                        + Sp[i, 0] * top[0, j] + Sp[i, 1] * top[1, j] + Sp[i, 2] * top[2, j])
    if load[0] > 0.5:
        pL = _transform_flat(R, t, load, 7)
        add_point_force(w, D, pL, load[1:4], np.zeros((3, 3)), pL, tangent)
        w[3:] += load[4:7]
        scale += math.sqrt(dot3(load[1:4], load[1:4])) + math.sqrt(dot3(load[4:7], load[4:7])) / 0.01
    tau += mat_t_vec(J, w)
    if tangent:
        K += -mat_mul(J.T, mat_mul(D, J)) - jacobian_derivative_term(J, w)
    return tau, K, w, scale


# ----------------------------------------------------------------- kinematics of the disc joint

@njit(cache=True)
def joint_jacobian(q, p_D0):
    """WORLD joint Jacobian (6, 6) of the chain PX-PY-PZ-RX-RY-RZ at q (pinocchio's
    getJointJacobian(..., WORLD) of the last joint): the spatial velocity of C5 about the K6
    origin, [v_O; omega] = J qdot. The prismatic columns are the K6 axes; a revolute column is
    [o x a; a] for its axis a (x, Rx y, Rx Ry z) through the joint origin o = p_D0 + q[:3]."""
    J = np.zeros((6, 6))
    J[0, 0] = J[1, 1] = J[2, 2] = 1.0
    o0, o1, o2 = p_D0[0] + q[0], p_D0[1] + q[1], p_D0[2] + q[2]
    cx, sx = math.cos(q[3]), math.sin(q[3])
    cy, sy = math.cos(q[4]), math.sin(q[4])
    axes = np.array([[1.0, 0.0, 0.0], [0.0, cx, sx], [sy, -sx * cy, cx * cy]])
    for k in range(3):
        a0, a1, a2 = axes[k, 0], axes[k, 1], axes[k, 2]
        J[0, 3 + k] = o1 * a2 - o2 * a1
        J[1, 3 + k] = o2 * a0 - o0 * a2
        J[2, 3 + k] = o0 * a1 - o1 * a0
        J[3, 3 + k], J[4, 3 + k], J[5, 3 + k] = a0, a1, a2
    return J


@njit(cache=True)
def point_jacobian(J, p):
    """The frame Jacobian of a C5 point p [m] in K6 axes (pinocchio's LOCAL_WORLD_ALIGNED):
    [v_p; omega] = J_p qdot with v_p = v_O + omega x p, from the WORLD Jacobian J."""
    Jp = J.copy()
    for j in range(6):
        Jp[0, j] += J[4, j] * p[2] - J[5, j] * p[1]
        Jp[1, j] += J[5, j] * p[0] - J[3, j] * p[2]
        Jp[2, j] += J[3, j] * p[1] - J[4, j] * p[0]
    return Jp


@njit(cache=True)
def facet_poses(R, t, geo):
    """World poses of the C5 facet frames for the joint frame pose (R, t), and a gap.

    Returns (n, 3, 3) rotations, (n, 3) positions and (n,) gaps [m]: the larger of the gap
    along the C6 face normal between the C5 cylinder's lowest point and the C6 face, and the
    gap along the C5 face normal between the C6 cylinder's nearest point and the C5 face. Each
    is a lower bound of the distance between the cylinders (a separating plane where
    positive), so a positive gap proves the plates apart and coal need not be asked.
    """
    n = geo.shape[0]
    rows = np.empty((n, 13))
    _facet_poses_into(R, t, geo, rows)
    return rows[:, :9].copy().reshape(n, 3, 3), rows[:, 9:12].copy(), rows[:, 12].copy()


@njit(cache=True)
def _facet_poses_into(R, t, geo, rows):
    """:func:`facet_poses` into per-facet rows (R5 row-major 0:9, p5 9:12, gap 12)."""
    for k in range(geo.shape[0]):
        g = geo[k]
        f = rows[k]
        for i in range(3):
            for j in range(3):
                f[3 * i + j] = R[i, 0] * g[G_RJ5 + j] + R[i, 1] * g[G_RJ5 + 3 + j] + R[i, 2] * g[G_RJ5 + 6 + j]
            f[9 + i] = R[i, 0] * g[G_PJ5] + R[i, 1] * g[G_PJ5 + 1] + R[i, 2] * g[G_PJ5 + 2] + t[i]
        s6 = g[G_S6]
        a60, a61, a62 = s6 * g[G_R6 + 2], s6 * g[G_R6 + 5], s6 * g[G_R6 + 8]
        cz = abs(a60 * f[2] + a61 * f[5] + a62 * f[8])
        low5 = ((f[9] * a60 + f[10] * a61 + f[11] * a62)
                - (cz * g[G_H5] + g[G_R5] * math.sqrt(max(0.0, 1.0 - cz * cz))))
        gap6 = low5 - ((g[G_P6] * a60 + g[G_P6 + 1] * a61 + g[G_P6 + 2] * a62) + g[G_H6])
        # the same along the C5 face normal a5 (from C5 towards C6): the C6 shape's lowest point
        s5 = g[G_S5]
        a50, a51, a52 = s5 * f[2], s5 * f[5], s5 * f[8]
        low6 = ((g[G_P6] * a50 + g[G_P6 + 1] * a51 + g[G_P6 + 2] * a52)
                - (cz * g[G_H6] + g[G_RR6] * math.sqrt(max(0.0, 1.0 - cz * cz))))
        gap5 = low6 - ((f[9] * a50 + f[10] * a51 + f[11] * a52) + g[G_H5])
        f[12] = max(gap6, gap5)


# ----------------------------------------------------------------- the packed hot path
#
# A compiled call costs ~0.1 us per array argument (and more per array returned), which at
# ~20 arguments was a tenth of the HIL wrench. So the segment's constants travel as one 2-D
# array and its scratch (the pose, the facet poses and contact rows, the outputs) as another,
# each block a range of rows (a reshape costs ~0.1 us in compiled code, a slice nothing);
# Segment keeps NumPy views into both under its usual names, so what writes one writes the other.

# Per-facet record of the last separation coal reported: distance lower bound [m] (0: none),
# the C5 facet's rotation (9, row-major) and position (3) then.
SEP_WIDTH = 13
# The separation a coal distance bound must keep beyond the motion since (100x the GJK tolerance).
SEP_MARGIN_M = 1e-6
# Row layout of the constants (width GEO_WIDTH): 0 (n_l, n_f); 1 p_J_K5 0:3, p_D0 3:6, use 6:9,
# lig_par 9:12, law 12:17; 2-4 R0 0:3, disc_k 3:9; then a row per ligament (P_J 0:3, P_K6 3:6,
# l0 6, eps 7:11, F 11:15), a geo row per facet, a row per facet (bound5 0, plane 1).
_LIG = 5


def pack_constants(R0, p_J_K5, p_D0, use, disc_k, lig_par, law, lig_PJ, lig_P6, lig_l0, lig_E, lig_F,
                   geo, bound5, plane) -> np.ndarray:
    """The segment's constants as one array (the layout :func:`constants` reads)."""
    n_l, n_f = len(lig_l0), len(geo)
    c = np.zeros((_LIG + n_l + 2 * n_f, GEO_WIDTH))
    c[0, :2] = n_l, n_f
    c[1, 0:3], c[1, 3:6], c[1, 6:9], c[1, 9:12], c[1, 12:17] = p_J_K5, p_D0, use, lig_par, law
    c[2:5, 0:3], c[2:5, 3:9] = R0, disc_k
    L = c[_LIG:_LIG + n_l]
    L[:, 0:3], L[:, 3:6], L[:, 6], L[:, 7:11], L[:, 11:15] = lig_PJ, lig_P6, lig_l0, lig_E, lig_F
    c[_LIG + n_l:_LIG + n_l + n_f] = geo
    c[_LIG + n_l + n_f:, 0], c[_LIG + n_l + n_f:, 1] = bound5, plane
    return c


@njit(cache=True)
def constants(c):
    """Views into the packed constants: (R0, p_J_K5, p_D0, use, disc_k, lig_par, law, lig_PJ,
    lig_P6, lig_l0, lig_E, lig_F, geo, bound5, plane). bound5: per facet the radius [m] of a
    ball about the C5 facet frame that holds its shape; plane: 1 where the plane gap of
    :func:`facet_poses` proves separation (cylinders)."""
    n_l, n_f = int(c[0, 0]), int(c[0, 1])
    L = c[_LIG:_LIG + n_l]
    o = _LIG + n_l
    return (c[2:5, 0:3], c[1, 0:3], c[1, 3:6], c[1, 6:9], c[2:5, 3:9], c[1, 9:12], c[1, 12:17],
            L[:, 0:3], L[:, 3:6], L[:, 6], L[:, 7:11], L[:, 11:15], c[o:o + n_f],
            c[o + n_f:o + 2 * n_f, 0], c[o + n_f:o + 2 * n_f, 1])


# Row layout of the scratch (width 42): 0-2 R_J 0:3, row 0 p_J 3:6 and q 6:12; a row per facet
# (R5 0:9, p5 9:12, distance bound 12, separation record 13:26); the contact rows, the given
# rows, the facet outputs, a row per ligament (its outputs 0:4).
_SCRATCH_WIDTH = 42


def scratch_size(n_l: int, n_f: int) -> tuple[int, int]:
    """Shape of the scratch array of a segment with n_l ligaments and n_f facet pairs."""
    return 3 + 4 * n_f + n_l, _SCRATCH_WIDTH


@njit(cache=True)
def scratch(wk, n_l, n_f):
    """Views into the scratch: (R_J (3, 3), p_J, q, facet rows (n_f: R5 0:9, p5 9:12, bound 12),
    separations (n_f, SEP_WIDTH), contacts (n_f, CONTACT_WIDTH), given (n_f, 42), ligament
    outputs (n_l, 4), facet outputs (n_f, FACET_OUT_WIDTH))."""
    o = 3 + n_f
    return (wk[0:3, 0:3], wk[0, 3:6], wk[0, 6:12], wk[3:o], wk[3:o, 13:13 + SEP_WIDTH],
            wk[o:o + n_f, 0:CONTACT_WIDTH], wk[o + n_f:o + 2 * n_f, 0:42],
            wk[o + 3 * n_f:o + 3 * n_f + n_l, 0:4], wk[o + 2 * n_f:o + 3 * n_f, 0:FACET_OUT_WIDTH])


@njit(cache=True)
def _facets_and_bounds(R_J, p_J, geo, bound5, plane, rows, sep, use_separations):
    """The C5 facet poses at the joint pose into the facet rows and, per facet, a lower bound
    of the distance between the facets (positive: apart, coal need not be asked): the plane
    gap of :func:`facet_poses` (cylinders) and, with ``use_separations``, the last separation
    coal reported less the farthest any point of the C5 shape has moved since, less
    SEP_MARGIN_M (distance is 1-Lipschitz in the motion; a point at radius rho moves by at most
    |dp| + rho |R - R_then|_2, and |R - R_then|_2 = |R - R_then|_F / sqrt(2) for rotations)."""
    _facet_poses_into(R_J, p_J, geo, rows)
    for k in range(geo.shape[0]):
        f = rows[k]
        best = f[12] if plane[k] > 0.5 else -np.inf
        d = sep[k, 0]
        if use_separations and d > 0.0:
            dR = 0.0
            for i in range(9):
                x = f[i] - sep[k, 1 + i]
                dR += x * x
            dp = 0.0
            for i in range(3):
                x = f[9 + i] - sep[k, 10 + i]
                dp += x * x
            bound = d - (math.sqrt(dp) + bound5[k] * math.sqrt(0.5 * dR)) - SEP_MARGIN_M
            if bound > best:
                best = bound
        f[12] = best


@njit(cache=True)
def prepare_pose(R_K6_K5, p_K6_K5, twist, c, wk, use_separations):
    """HIL hot path, before coal: from the pose of K5 in K6 (and its twist) the joint pose and
    coordinates, the facet poses and distance bounds into the scratch. False (and nothing
    written) if the pose or twist is not finite."""
    s = 0.0
    for i in range(3):
        s += p_K6_K5[i] + twist[i] + twist[3 + i]
        for j in range(3):
            s += R_K6_K5[i, j]
    if not math.isfinite(s):
        return False
    n_l, n_f = int(c[0, 0]), int(c[0, 1])
    (R0, p_J_K5, p_D0, use, disc_k, lig_par, law, lig_PJ, lig_P6, lig_l0, lig_E, lig_F, geo,
     bound5, plane) = constants(c)
    R_J, p_J, q, rows, sep = scratch(wk, n_l, n_f)[:5]
    for i in range(3):               # the joint frame: R_J = R_K6_K5 R0^T, p_J = p - R_J p_J_K5
        for j in range(3):
            R_J[i, j] = R_K6_K5[i, 0] * R0[j, 0] + R_K6_K5[i, 1] * R0[j, 1] + R_K6_K5[i, 2] * R0[j, 2]
    for i in range(3):
        p_J[i] = p_K6_K5[i] - (R_J[i, 0] * p_J_K5[0] + R_J[i, 1] * p_J_K5[1] + R_J[i, 2] * p_J_K5[2])
        q[i] = p_J[i] - p_D0[i]
    q[3:] = bryant_angles(R_J)
    _facets_and_bounds(R_J, p_J, geo, bound5, plane, rows, sep, use_separations)
    return True


@njit(cache=True)
def prepare_q(qin, c, wk, use_separations):
    """Statics path, before coal: the joint pose at coordinates q (pinocchio's forward
    kinematics of the chain: p_J = p_D0 + q[:3], R_J = Rx Ry Rz), the facet poses and bounds."""
    n_l, n_f = int(c[0, 0]), int(c[0, 1])
    (R0, p_J_K5, p_D0, use, disc_k, lig_par, law, lig_PJ, lig_P6, lig_l0, lig_E, lig_F, geo,
     bound5, plane) = constants(c)
    R_J, p_J, q, rows, sep = scratch(wk, n_l, n_f)[:5]
    q[:] = qin
    R_J[:] = mat_mul(mat_mul(rot_x(qin[3]), rot_y(qin[4])), rot_z(qin[5]))
    for i in range(3):
        p_J[i] = p_D0[i] + qin[i]
    _facets_and_bounds(R_J, p_J, geo, bound5, plane, rows, sep, use_separations)


@njit(cache=True)
def assemble(v, load, tangent, c, wk):
    """After coal: :func:`tissue_forces` at the scratch's pose with the joint Jacobian; returns
    (tau, K, point-force wrench, force scale, J)."""
    n_l, n_f = int(c[0, 0]), int(c[0, 1])
    (R0, p_J_K5, p_D0, use, disc_k, lig_par, law, lig_PJ, lig_P6, lig_l0, lig_E, lig_F, geo,
     bound5, plane) = constants(c)
    R_J, p_J, q, rows, sep, contacts, given, lig_out, fac_out = scratch(wk, n_l, n_f)
    J = joint_jacobian(q, p_D0)
    tau, K, w, scale = tissue_forces(q, v, J, R_J, p_J, use, disc_k, lig_PJ, lig_P6, lig_l0, lig_E, lig_F,
                                     lig_par, law, contacts, geo, given, load, tangent, lig_out, fac_out)
    return tau, K, w, scale, J


@njit(cache=True)
def hil_wrench(twist, has_twist, p_K6_K5, c, wk):
    """After coal, the HIL wrench: joint rates from the twist at K5 (J_K5 qdot = twist),
    :func:`tissue_forces`, and the wrench about K5 in K6 axes (J_K5^T w = tau), with J_K5 the
    frame Jacobian of K5 (:func:`point_jacobian`)."""
    n_l, n_f = int(c[0, 0]), int(c[0, 1])
    (R0, p_J_K5, p_D0, use, disc_k, lig_par, law, lig_PJ, lig_P6, lig_l0, lig_E, lig_F, geo,
     bound5, plane) = constants(c)
    R_J, p_J, q, rows, sep, contacts, given, lig_out, fac_out = scratch(wk, n_l, n_f)
    J = joint_jacobian(q, p_D0)
    J_K5 = point_jacobian(J, p_K6_K5)
    v = solve(J_K5, twist)[0] if has_twist else np.zeros(6)
    load = np.zeros(10)
    tau = tissue_forces(q, v, J, R_J, p_J, use, disc_k, lig_PJ, lig_P6, lig_l0, lig_E, lig_F, lig_par,
                        law, contacts, geo, given, load, False, lig_out, fac_out)[0]
    w_K5 = solve(J_K5.T.copy(), tau)[0]
    if not math.isfinite(w_K5.sum()):
        raise SolverError("wrench: a non-finite result (coal's contact geometry failed at this pose)")
    return w_K5


@njit(cache=True)
def _resolve(c, wk, use_face_rule):
    """The facet contacts coal need not be asked for at the scratch's pose: a pair whose distance
    bound is positive is apart (MODE_NONE); with ``use_face_rule``, a cylinder pair whose rim
    lies on the other's face is in contact (:func:`_face_contact`). Returns the bit mask of the
    pairs left to coal (0: none; every pair where the facets are off)."""
    n_l, n_f = int(c[0, 0]), int(c[0, 1])
    if c[1, 8] < 0.5:
        return 0
    consts = constants(c)
    geo, cylinder = consts[12], consts[14]
    views = scratch(wk, n_l, n_f)
    rows, contacts = views[3], views[5]
    left = 0
    for k in range(n_f):
        if rows[k, 12] > 0.0:
            contacts[k, C_MODE] = MODE_NONE
        elif not (use_face_rule and cylinder[k] > 0.5 and _face_contact(rows[k], geo[k], contacts[k])):
            left |= 1 << k
    return left


@njit(cache=True)
def hil_wrench_or_coal(R_K6_K5, p_K6_K5, twist, has_twist, c, wk, use_separations, use_face_rule):
    """:func:`prepare_pose`, :func:`_resolve`, then, where coal is needed for no pair,
    :func:`hil_wrench` in the same call: (0, 0, -) for a non-finite pose or twist, (1, 0,
    wrench) done, (2, pairs, -) coal is needed for the pairs in the bit mask (the pose is
    prepared: ask coal for them, then :func:`hil_wrench`)."""
    if not prepare_pose(R_K6_K5, p_K6_K5, twist, c, wk, use_separations):
        return 0, 0, np.zeros(6)
    left = _resolve(c, wk, use_face_rule)
    if left:
        return 2, left, np.zeros(6)
    return 1, 0, hil_wrench(twist, has_twist, p_K6_K5, c, wk)


@njit(cache=True)
def assemble_or_coal(qin, v, load, tangent, c, wk, use_separations, use_face_rule):
    """:func:`prepare_q`, :func:`_resolve`, then, where coal is needed for no pair,
    :func:`assemble` in the same call: (0, tau, K, w, scale, J); (pairs, ...) where coal is
    needed for the pairs in the bit mask (the pose is prepared: ask coal for them, then
    :func:`assemble`)."""
    prepare_q(qin, c, wk, use_separations)
    left = _resolve(c, wk, use_face_rule)
    if left:
        return left, np.zeros(6), np.zeros((6, 6)), np.zeros(6), 0.0, np.zeros((6, 6))
    tau, K, w, scale, J = assemble(v, load, tangent, c, wk)
    return 0, tau, K, w, scale, J
