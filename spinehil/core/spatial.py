"""Spatial math: the one home of rotations, cross products and wrench transport.

Compiled with numba so that the hot paths (the HIL model node, the platform's forward kinematics,
the truth plant) call them without leaving machine code; every function is also callable from
Python with NumPy arrays. Angles in rad, lengths in m, wrenches [F; M] in N and Nm.

- skew / cross: [p]x and a x b.
- so3_exp / so3_log: Rodrigues' formula and its inverse, exact over the whole of SO(3), the angle pi
  included (the log returns the rotation vector of angle in [0, pi]).
- so3_left_jacobian_inv: J_l^-1 of SO(3), log(exp(dphi) exp(theta)) = theta + J_l^-1 dphi + O(dphi^2).
- rot_x / rot_y / rot_z, bryant_matrix / bryant_angles: Bryant (Cardan) x-y-z angles,
  R = Rx(phi_x) Ry(phi_y) Rz(phi_z) (Singh 2010, section 5.1), |phi_y| < 90 deg.
- transport: a wrench's moment moved to another point, M_b = M_a + (a - b) x F.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def skew(p):
    """The cross-product matrix [p]x, [p]x b = p x b (3, 3)."""
    S = np.zeros((3, 3))
    S[0, 1], S[0, 2] = -p[2], p[1]
    S[1, 0], S[1, 2] = p[2], -p[0]
    S[2, 0], S[2, 1] = -p[1], p[0]
    return S


@njit(cache=True)
def cross(a, b):
    """a x b of two 3-vectors."""
    out = np.empty(3)
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


@njit(cache=True)
def so3_exp(theta):
    """Rodrigues: the rotation matrix exp([theta]x) of a rotation vector theta [rad]."""
    a = math.sqrt(theta[0] * theta[0] + theta[1] * theta[1] + theta[2] * theta[2])
    S = skew(theta)
    if a < 1e-8:
        return np.eye(3) + S + 0.5 * (S @ S)
    return np.eye(3) + (math.sin(a) / a) * S + ((1.0 - math.cos(a)) / (a * a)) * (S @ S)


@njit(cache=True)
def so3_log(R):
    """The rotation vector theta [rad] with exp([theta]x) = R, |theta| in [0, pi].

    sin and cos of the angle come from the skew and the trace (atan2, accurate at small angles);
    within 1e-6 rad of pi, where the skew part vanishes, the axis comes from the symmetric part
    (R + R^T)/2 - cos(a) I = (1 - cos(a)) n n^T, its sign from the skew part.
    """
    c = min(1.0, max(-1.0, 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)))
    v = np.empty(3)
    v[0] = 0.5 * (R[2, 1] - R[1, 2])
    v[1] = 0.5 * (R[0, 2] - R[2, 0])
    v[2] = 0.5 * (R[1, 0] - R[0, 1])
    s = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    a = math.atan2(s, c)
    if s < 1e-12 and c > 0.0:
        return v
    if math.pi - a > 1e-6:
        return v * (a / s)
    one_c = 1.0 - c
    i = 0
    for k in range(1, 3):
        if R[k, k] > R[i, i]:
            i = k
    n = np.empty(3)
    n[i] = math.sqrt(max(0.0, (R[i, i] - c) / one_c))
    for k in range(3):
        if k != i:
            n[k] = 0.5 * (R[i, k] + R[k, i]) / (one_c * n[i])
    n /= math.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
    if n[0] * v[0] + n[1] * v[1] + n[2] * v[2] < 0.0:
        n = -n
    return a * n


@njit(cache=True)
def so3_left_jacobian_inv(theta):
    """J_l^-1(theta): log(exp(dphi) exp(theta)) = theta + J_l^-1 dphi + O(dphi^2) (spatial dphi)."""
    a = math.sqrt(theta[0] * theta[0] + theta[1] * theta[1] + theta[2] * theta[2])
    S = skew(theta)
    if a < 1e-4:
        coef = 1.0 / 12.0 + a * a / 720.0
    else:
        coef = 1.0 / (a * a) - (1.0 + math.cos(a)) / (2.0 * a * math.sin(a))
    return np.eye(3) - 0.5 * S + coef * (S @ S)


@njit(cache=True)
def rot_x(a):
    """Rotation by a [rad] about x."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


@njit(cache=True)
def rot_y(a):
    """Rotation by a [rad] about y."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


@njit(cache=True)
def rot_z(a):
    """Rotation by a [rad] about z."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@njit(cache=True)
def bryant_matrix(phi):
    """R = Rx(phi_x) Ry(phi_y) Rz(phi_z) of Bryant angles x-y-z [rad] (Singh 2010, 5.1), closed form."""
    cx, sx = math.cos(phi[0]), math.sin(phi[0])
    cy, sy = math.cos(phi[1]), math.sin(phi[1])
    cz, sz = math.cos(phi[2]), math.sin(phi[2])
    return np.array([[cy * cz, -cy * sz, sy],
                     [cx * sz + sx * sy * cz, cx * cz - sx * sy * sz, -sx * cy],
                     [sx * sz - cx * sy * cz, sx * cz + cx * sy * sz, cx * cy]])


@njit(cache=True)
def bryant_angles(R):
    """Bryant x-y-z angles [rad] of R = Rx Ry Rz, the inverse of :func:`bryant_matrix` for |phi_y| < 90 deg."""
    s = min(1.0, max(-1.0, R[0, 2]))
    return np.array([math.atan2(-R[1, 2], R[2, 2]), math.asin(s), math.atan2(-R[0, 1], R[0, 0])])


@njit(cache=True)
def transport(wrench, from_point, to_point):
    """The same wrench [F; M] (N, Nm) with its moment about ``to_point`` instead of ``from_point`` [m]:
    M_to = M_from + (from - to) x F (rigid-body statics). Axes unchanged."""
    out = wrench.copy()
    out[3:] = wrench[3:] + cross(from_point - to_point, wrench[:3])
    return out
