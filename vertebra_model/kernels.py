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

from spinehil.core.spatial import bryant_angles, cross, skew

# Layout of a row of the per-facet geometry array (constant per segment).
G_RJ5, G_PJ5, G_R6, G_P6 = 0, 9, 12, 21          # R_J_C5 (9), p_J_C5 (3), R_K6_C6 (9), p_K6_C6 (3)
G_S5, G_S6, G_H5, G_H6, G_R5, G_RR6 = 24, 25, 26, 27, 28, 29
GEO_WIDTH = 30
# Layout of a row of the per-facet contact input: mode, depth, coal normal (to C5), witness on C5.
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
    R5 = R @ geo[G_RJ5:G_RJ5 + 9].copy().reshape(3, 3)
    p5 = R @ geo[G_PJ5:G_PJ5 + 3] + t
    R6 = geo[G_R6:G_R6 + 9].copy().reshape(3, 3)
    p6 = geo[G_P6:G_P6 + 3]
    a5 = geo[G_S5] * R5[:, 2]
    a6 = geo[G_S6] * R6[:, 2]
    c = cross(a5, a6)
    sin_alpha = math.sqrt(c @ c)
    face5 = p5 + geo[G_H5] * a5
    face6 = p6 + geo[G_H6] * a6
    fc = 0.5 * (face5 + face6)
    edge5 = abs(normal @ a6) >= abs(normal @ a5)
    if edge5:                                           # C5's edge on C6's face
        m = -a6 + (a6 @ a5) * a5                        # towards C6 in C5's face plane
        own, radius = face5, geo[G_R5]
        other, other_axis, other_radius = face6, a6, geo[G_RR6]
        force_dir = a6.copy()                           # C6's face normal is fixed
    else:                                               # C6's edge on C5's face
        m = -a5 + (a5 @ a6) * a6                        # towards C5 in C6's face plane
        own, radius = face6, geo[G_RR6]
        other, other_axis, other_radius = face5, a5, geo[G_R5]
        force_dir = -a5
    # eq. 2.4 at the deepest rim point e, if it lies over the other face
    sm = math.sqrt(m @ m)
    e = own + radius * m / sm if sm > 1e-12 else own.copy()
    lateral = (e - other) - ((e - other) @ other_axis) * other_axis
    if lateral @ lateral <= other_radius * other_radius:
        depth = (other - e) @ other_axis            # below the penetrated face
        witness = e
        depth_normal = force_dir
    else:
        witness = witness.copy()
        depth_normal = normal.copy()
    off, doff, beta, dbeta = blend_offset(m, radius, C)
    point = fc + beta * (own - fc) + off
    dnormal = np.zeros((3, 6))
    if not tangent:
        return force_dir, point, dnormal, dnormal, sin_alpha, depth, depth_normal, witness
    w_rot = -skew(a5)                                   # d(a5) = w_rot d(omega)
    dfc = 0.5 * point_map(face5)                        # C6 is fixed
    if edge5:
        dm = (np.outer(a5, a6) + (a6 @ a5) * np.eye(3)) @ w_rot
        down = 2.0 * dfc
    else:
        dm = (np.outer(a6, a6) - np.eye(3)) @ w_rot
        down = np.zeros((3, 6))
        dnormal[:, 3:] = skew(a5)                       # turns with C5's face
    dm6 = np.zeros((3, 6))
    dm6[:, 3:] = dm
    dpoint = dfc + beta * (down - dfc) + np.outer(own - fc, dbeta @ dm6) + doff @ dm6
    return force_dir, point, dpoint, dnormal, sin_alpha, depth, depth_normal, witness


# ----------------------------------------------------------------- assembly

@njit(cache=True)
def _matmul3(A, B, out, sign):
    """out += sign * A @ B for 3x3 blocks (explicit loops: no BLAS call, no temporaries)."""
    for i in range(3):
        for j in range(3):
            out[i, j] += sign * (A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j])


@njit(cache=True)
def add_point_force(w, D, p, f, A, wp, tangent):
    """Add a force f at point p to the wrench w; with ``tangent`` its derivative to D.

    f changes as df = A dx(wp) (dx = [I, -[wp]x] delta: motion of the material
    point wp of C5); the arm moves with p: d(p x f) = -[f]x dp + [p]x df. In
    3x3 blocks: D += [[A, -A [wp]x], [[p]x A - [f]x, [f]x [p]x - [p]x A [wp]x]].
    """
    w[:3] += f
    w[3:] += cross(p, f)
    if tangent:
        Sw, Sp, Sf = skew(wp), skew(p), skew(f)
        ASw = np.zeros((3, 3))
        _matmul3(A, Sw, ASw, 1.0)
        D[:3, :3] += A
        D[:3, 3:] -= ASw
        _matmul3(Sp, A, D[3:, :3], 1.0)
        D[3:, :3] -= Sf
        _matmul3(Sf, Sp, D[3:, 3:], 1.0)
        _matmul3(Sp, ASw, D[3:, 3:], -1.0)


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
    V = J @ v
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
                    uu = np.outer(u, u)
                    A = -(dF * uu + F / length * (np.eye(3) - uu))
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
                    R, t, geo[k], nu, depth, w5, law[4], tangent)
            else:
                n = given[k, 0:3].copy()
                point = given[k, 3:6].copy()
                dpoint = given[k, 6:24].copy().reshape(3, 6)
                dnormal = given[k, 24:42].copy().reshape(3, 6)
                sin_alpha = 0.0
            u_rate = -(nu @ (v0 + cross(om, w5)))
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
                du = -(nu @ point_map(w5))
                top = kc * np.outer(n, du) + F * dnormal
                D[:3] += top
                Sf, Sp = skew(f), skew(point)
                for i in range(3):
                    for j in range(6):
                        D[3 + i, j] += (-(Sf[i, 0] * dpoint[0, j] + Sf[i, 1] * dpoint[1, j] + Sf[i, 2] * dpoint[2, j])
                                        + Sp[i, 0] * top[0, j] + Sp[i, 1] * top[1, j] + Sp[i, 2] * top[2, j])
    if load[0] > 0.5:
        pL = R @ load[7:10] + t
        add_point_force(w, D, pL, load[1:4], np.zeros((3, 3)), pL, tangent)
        w[3:] += load[4:7]
        scale += math.sqrt(load[1:4] @ load[1:4]) + math.sqrt(load[4:7] @ load[4:7]) / 0.01
    tau += J.T @ w
    if tangent:
        K += -(J.T @ (D @ J)) - jacobian_derivative_term(J, w)
    return tau, K, w, scale


@njit(cache=True)
def joint_from_pose(R_K6_K5, p_K6_K5, R0, p_J_K5, p_D0):
    """Disc joint frame pose (R_J, p_J) and coordinates q from the pose of K5 in K6."""
    R_J = R_K6_K5 @ R0.T
    p_J = p_K6_K5 - R_J @ p_J_K5
    q = np.empty(6)
    q[:3] = p_J - p_D0
    q[3:] = bryant_angles(R_J)
    return R_J, p_J, q


@njit(cache=True)
def facet_poses(R, t, geo):
    """World poses of the C5 facet frames for the joint frame pose (R, t), and a gap.

    Returns (n, 3, 3) rotations, (n, 3) positions and (n,) gaps [m] along the
    C6 face normal between the C5 cylinder's lowest point and the C6 face: a
    positive gap proves the plates apart (a separating plane), so coal need not
    be asked; it is exact for cylinders and conservative otherwise.
    """
    n = geo.shape[0]
    Rs = np.empty((n, 3, 3))
    ps = np.empty((n, 3))
    gaps = np.empty(n)
    for k in range(n):
        Rs[k] = R @ geo[k, G_RJ5:G_RJ5 + 9].copy().reshape(3, 3)
        ps[k] = R @ geo[k, G_PJ5:G_PJ5 + 3] + t
        R6 = geo[k, G_R6:G_R6 + 9].copy().reshape(3, 3)
        a6 = geo[k, G_S6] * R6[:, 2]
        cz = abs(a6[0] * Rs[k, 0, 2] + a6[1] * Rs[k, 1, 2] + a6[2] * Rs[k, 2, 2])
        low5 = ps[k] @ a6 - (cz * geo[k, G_H5] + geo[k, G_R5] * math.sqrt(max(0.0, 1.0 - cz * cz)))
        gaps[k] = low5 - (geo[k, G_P6:G_P6 + 3] @ a6 + geo[k, G_H6])
    return Rs, ps, gaps


@njit(cache=True)
def pose_and_facets(R_K6_K5, p_K6_K5, R0, p_J_K5, p_D0, geo):
    """:func:`joint_from_pose` and :func:`facet_poses` in one call (HIL hot path)."""
    R_J, p_J, q = joint_from_pose(R_K6_K5, p_K6_K5, R0, p_J_K5, p_D0)
    Rs, ps, gaps = facet_poses(R_J, p_J, geo)
    return R_J, p_J, q, Rs, ps, gaps


@njit(cache=True)
def hil_wrench(twist, has_twist, J_K5, q, J, R, t, use, disc_k, lig_PJ, lig_P6, lig_l0, lig_E, lig_F,
               lig_par, law, contacts, geo, given, load, lig_out, fac_out):
    """The HIL wrench in one call: joint rates from the twist at K5 (J_K5 qdot = twist),
    :func:`tissue_forces`, and the wrench about K5 in K6 axes (J_K5^T w = tau).

    J_K5: pinocchio's LOCAL_WORLD_ALIGNED frame Jacobian of K5; J: the WORLD
    joint Jacobian the assembly works with.
    """
    v = np.linalg.solve(J_K5, twist) if has_twist else np.zeros(6)
    tau = tissue_forces(q, v, J, R, t, use, disc_k, lig_PJ, lig_P6, lig_l0, lig_E, lig_F, lig_par,
                        law, contacts, geo, given, load, False, lig_out, fac_out)[0]
    return np.linalg.solve(J_K5.T, tau)
