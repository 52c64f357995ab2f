"""Kinetostatics of the Hexaspine platform (thesis 5.1, 3.3, 3.4), SI units.

Pose of the end effector: the TCP frame KEE in K0, rotation R (Bryant x-y-z,
thesis 5.1) and position p [m]. Twists t = [v (of the TCP); omega] and
wrenches w = [F; M (about the TCP)] are in K0 axes (world-aligned at the TCP).
Leg forces Q are positive when pushing (the leg pushes the platform away from
the base), as thesis 5.1. The compiled kernels work on one pose; the numpy
functions below them take (n, ...) batches for workspace studies.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from platform_ctrl.geometry import PlatformGeometry
from spinehil.core.errors import InputError, SolverError
from spinehil.core.spatial import bryant_angles, bryant_matrix, cross, so3_exp

FK_TOL_M = 1e-12
# Leg lengths beyond the strokes by more than this are refused (sensor tolerance) [m].
STROKE_SLACK_M = 1e-3
FK_MAX_IT = 20
# Characteristic length [m] that puts the rotational columns of J^-1 on the
# scale of the translational ones (the platform radius) for the distance to
# singularity.
L_CHAR = 0.1


# ----------------------------------------------------------------- compiled, one pose

@njit(cache=True)
def _legs(R, p, a, b, h_EE):
    """Platform joints B_i in K0, leg lengths rho_i, unit leg vectors u_i (A_i -> B_i)."""
    pP = p - h_EE * R[:, 2]
    B = np.empty((6, 3))
    u = np.empty((6, 3))
    rho = np.empty(6)
    for i in range(6):
        for k in range(3):
            B[i, k] = pP[k] + R[k, 0] * b[i, 0] + R[k, 1] * b[i, 1] + R[k, 2] * b[i, 2]
        d = B[i] - a[i]
        rho[i] = math.sqrt(d @ d)
        u[i] = d / rho[i]
    return B, rho, u


@njit(cache=True)
def _inverse_jacobian(p, B, u):
    """J_EE^-1 (6, 6): rho_dot = J^-1 t, rows [u_i^T, ((B_i - p) x u_i)^T] (eqs. 5.12-5.15)."""
    Jinv = np.empty((6, 6))
    for i in range(6):
        Jinv[i, :3] = u[i]
        Jinv[i, 3:] = cross(B[i] - p, u[i])
    return Jinv


@njit(cache=True)
def ik_jacobian(R, p, a, b, h_EE):
    """Leg lengths [m] (eq. 5.4) and J_EE^-1 at the TCP pose (R, p)."""
    B, rho, u = _legs(R, p, a, b, h_EE)
    return rho, _inverse_jacobian(p, B, u)


@njit(cache=True)
def leg_forces_of_jacobian(Jinv, w):
    """Q = J_EE^T w (eq. 5.16) from a known J_EE^-1: solve J_EE^-T Q = w."""
    return np.linalg.solve(np.ascontiguousarray(Jinv.T), w)


@njit(cache=True)
def leg_forces_kernel(R, p, a, b, h_EE, w):
    """Leg lengths, J_EE^-1 and the leg forces Q = J_EE^T w (eq. 5.16) for a target wrench w."""
    rho, Jinv = ik_jacobian(R, p, a, b, h_EE)
    return rho, Jinv, leg_forces_of_jacobian(Jinv, w)


@njit(cache=True)
def fk_kernel(rho_meas, R0, p0, a, b, h_EE, u0, tol, max_it):
    """Newton on SE(3): t = J_EE (rho_meas - rho(X)), p += v, R = exp(omega) R.

    Returns (R, p, iterations, residual [m], distance to singularity (smallest
    singular value of J^-1 with rotational columns / L_CHAR), largest
    spherical-joint angle [rad], J_EE^-1 at (R, p)); iterations = -1 if not converged.
    """
    R = R0.copy()
    p = p0.copy()
    res = 0.0
    for it in range(max_it + 1):
        B, rho, u = _legs(R, p, a, b, h_EE)
        r = rho_meas - rho
        res = np.abs(r).max()
        Jinv = _inverse_jacobian(p, B, u)
        if res < tol:
            Js = Jinv.copy()
            Js[:, 3:] /= L_CHAR
            ang = 0.0
            for i in range(6):
                c = (R[0, :] * u[i, 0] + R[1, :] * u[i, 1] + R[2, :] * u[i, 2]) @ u0[i]
                ang = max(ang, math.acos(min(1.0, max(-1.0, c))))
            # smallest singular value from the Gram matrix's smallest eigenvalue (a third
            # of an SVD's cost; squared, it loses nothing at the 1e-3 threshold)
            sigma_min = math.sqrt(max(np.linalg.eigvalsh(Js.T @ Js)[0], 0.0))
            return R, p, it, res, sigma_min, ang, Jinv
        if it == max_it:
            break
        t = np.linalg.solve(Jinv, r)
        p = p + t[:3]
        R = so3_exp(t[3:]) @ R
    return R, p, -1, res, 0.0, 0.0, np.zeros((6, 6))


# ----------------------------------------------------------------- public, documented

def pose_matrix(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(x, y, z [m], phix, phiy, phiz [rad]) -> (R, p); R = Rx Ry Rz (thesis 5.1)."""
    pose = np.asarray(pose, dtype=float)
    return bryant_matrix(pose[3:]), pose[:3].copy()


def pose_vector(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(R, p) -> (x, y, z [m], phix, phiy, phiz [rad])."""
    return np.concatenate([p, bryant_angles(np.ascontiguousarray(R))])


def _check_pose(R, p):
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(p))):
        raise InputError(f"platform pose is not finite: p = {p}, R = {R.tolist()}")


def inverse_kinematics(g: PlatformGeometry, R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Leg lengths rho_i = |-a_i + r_P + R_P b_i| [m] (eq. 5.4) at the TCP pose (R, p [m])."""
    _check_pose(R, p)
    return ik_jacobian(R, p, g.a, g.b, g.h_EE)[0]


def inverse_jacobian(g: PlatformGeometry, R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """J_EE^-1 [1 | m]: leg rates [m/s] from the TCP twist [m/s, rad/s] (eqs. 5.12-5.15)."""
    _check_pose(R, p)
    return ik_jacobian(R, p, g.a, g.b, g.h_EE)[1]


def leg_forces(g: PlatformGeometry, R: np.ndarray, p: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Pushing leg forces Q = J_EE^T w_EE [N] (eq. 5.16) for the wrench w = [F (N); M (Nm)]
    the platform is to exert at the TCP."""
    _check_pose(R, p)
    return leg_forces_kernel(R, p, g.a, g.b, g.h_EE, checked_wrench(w))[2]


def checked_wrench(w) -> np.ndarray:
    """w as a float array, or InputError unless it is 6 finite numbers [N, Nm]."""
    w = np.asarray(w, dtype=float)
    if w.shape != (6,) or not np.isfinite(w).all():
        raise InputError(f"wrench must be 6 finite numbers [N, Nm], got {w!r}")
    return w


def wrench_of_leg_forces(g: PlatformGeometry, R: np.ndarray, p: np.ndarray,
                         Q: np.ndarray) -> np.ndarray:
    """The TCP wrench [N, Nm] of pushing leg forces Q [N]: w = J_EE^-T Q."""
    return inverse_jacobian(g, R, p).T @ np.asarray(Q, dtype=float)


def stiffness(g: PlatformGeometry, R: np.ndarray, p: np.ndarray,
              leg_stiffness: np.ndarray | float | None = None) -> np.ndarray:
    """End-effector stiffness K_EE = J_EE^-T K_rho J_EE^-1 (eq. 5.17) [N/m, N, Nm/rad]."""
    k = g.leg_stiffness if leg_stiffness is None else leg_stiffness
    Jinv = inverse_jacobian(g, R, p)
    return Jinv.T @ (np.broadcast_to(k, 6)[:, None] * Jinv)


def manipulability(g: PlatformGeometry, R: np.ndarray, p: np.ndarray) -> tuple[float, float]:
    """(Yoshikawa index det J_EE^-1 in mm^3 as the thesis quotes it, distance to singularity).

    The distance is the smallest singular value of J^-1 with its rotational
    columns divided by L_CHAR = 0.1 m (dimensionless; 0 at a singularity).
    """
    Jinv = inverse_jacobian(g, R, p)
    det_mm = float(np.linalg.det(Jinv) * 1e9)
    scaled = Jinv.copy()
    scaled[:, 3:] /= L_CHAR
    return det_mm, float(np.linalg.svd(scaled, compute_uv=False)[-1])


def forward_kinematics(g: PlatformGeometry, rho: np.ndarray, R0: np.ndarray | None = None,
                       p0: np.ndarray | None = None, min_distance: float = 1e-3
                       ) -> tuple[np.ndarray, np.ndarray, int]:
    """TCP pose (R, p [m]) from six leg lengths [m] by Newton, warm-started at (R0, p0).

    Raises InputError for non-finite lengths or lengths outside the strokes
    (+-1 mm), SolverError if Newton does not converge, if the solution is near
    a singularity (distance below ``min_distance``, see :func:`manipulability`)
    or needs spherical-joint angles past their limit (no reachable pose has
    these lengths).
    """
    return forward_kinematics_jacobian(g, rho, R0, p0, min_distance)[:3]


def forward_kinematics_jacobian(g: PlatformGeometry, rho: np.ndarray, R0: np.ndarray | None = None,
                                p0: np.ndarray | None = None, min_distance: float = 1e-3
                                ) -> tuple[np.ndarray, np.ndarray, int, np.ndarray]:
    """:func:`forward_kinematics` and J_EE^-1 (6x6, eq. 5.13) at the pose found, which
    Newton's last iteration has computed anyway (the controller maps wrenches to leg
    forces and back with it every cycle). Returns (R, p, iterations, J_EE^-1)."""
    rho = np.asarray(rho, dtype=float)
    if rho.shape != (6,) or not np.isfinite(rho).all():
        raise InputError(f"leg lengths must be 6 finite numbers [m], got {rho!r}")
    if rho.min() < g.rho_min - STROKE_SLACK_M or rho.max() > g.rho_max + STROKE_SLACK_M:
        raise InputError(f"leg lengths {np.round(rho * 1e3, 2).tolist()} mm lie outside the strokes "
                         f"{g.rho_min * 1e3:.1f}-{g.rho_max * 1e3:.1f} mm (+-{STROKE_SLACK_M * 1e3:.0f} mm): "
                         f"no pose of the platform has them")
    R0 = np.eye(3) if R0 is None else np.ascontiguousarray(R0, dtype=float)
    p0 = g.p_EE0 if p0 is None else np.asarray(p0, dtype=float)
    R, p, it, res, dist, sph, Jinv = fk_kernel(rho, R0, p0, g.a, g.b, g.h_EE, g.u0, FK_TOL_M, FK_MAX_IT)
    if it < 0:
        raise SolverError(f"forward kinematics did not converge for leg lengths "
                          f"{np.round(rho * 1e3, 3).tolist()} mm (residual {res:.2e} m): "
                          f"no pose near the start has these lengths")
    if dist < min_distance:
        raise SolverError(f"forward kinematics: pose near a singularity (distance {dist:.2e})")
    if sph > g.joint_limit + 1e-9:
        raise SolverError(f"forward kinematics: leg lengths {np.round(rho * 1e3, 3).tolist()} mm "
                          f"need spherical-joint angles up to {math.degrees(sph):.1f} deg "
                          f"(limit {math.degrees(g.joint_limit):.0f} deg): no reachable pose has them")
    return R, p, it, Jinv


def actuator_limits(g: PlatformGeometry, rho: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Leg force limits [N] at lengths rho [m]: (pull at full pressure, eq. 3.5; push of
    the pre-stressed spring, eq. 3.4). Forces between them are achievable."""
    s, c0, a2, a1, a0 = g.actuator
    rho = np.asarray(rho, dtype=float)
    return a2 * rho ** 2 + a1 * rho + a0, s * rho + c0


# ----------------------------------------------------------------- batches (numpy)

def batch_legs(g: PlatformGeometry, poses: np.ndarray):
    """For (n, 6) poses relative to the neutral TCP [m, rad]: B (n, 6, 3), rho (n, 6),
    u (n, 6, 3), p (n, 3), R (n, 3, 3) in K0 (R = Rx Ry Rz written out, vectorised)."""
    poses = np.asarray(poses, dtype=float)
    cx, sx = np.cos(poses[:, 3]), np.sin(poses[:, 3])
    cy, sy = np.cos(poses[:, 4]), np.sin(poses[:, 4])
    cz, sz = np.cos(poses[:, 5]), np.sin(poses[:, 5])
    R = np.empty((len(poses), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 0, 2] = cy * cz, -cy * sz, sy
    R[:, 1, 0] = cx * sz + sx * sy * cz
    R[:, 1, 1] = cx * cz - sx * sy * sz
    R[:, 1, 2] = -sx * cy
    R[:, 2, 0] = sx * sz - cx * sy * cz
    R[:, 2, 1] = sx * cz + cx * sy * sz
    R[:, 2, 2] = cx * cy
    p = g.p_EE0 + poses[:, :3]
    pP = p - g.h_EE * R[:, :, 2]
    B = pP[:, None, :] + np.einsum("nij,kj->nki", R, g.b)
    d = B - g.a[None]
    rho = np.linalg.norm(d, axis=2)
    return B, rho, d / rho[..., None], p, R


def batch_inverse_jacobian(B: np.ndarray, u: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(n, 6, 6) J_EE^-1 for batches from :func:`batch_legs`."""
    return np.concatenate([u, np.cross(B - p[:, None, :], u)], axis=2)


def joint_angles(g: PlatformGeometry, u: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Swaying angles [rad] of the spherical joints (leg against its neutral direction,
    in KP) and of the universal joints (in K0), (n, 6) each.

    Each joint is taken as mounted centred on the neutral leg direction
    (mid-stroke, zero orientation; the thesis does not say, docs/platform.md);
    the 25 deg limit of 3.4 (5) applies to the spherical joints.
    """
    u0 = g.u0
    u_P = np.einsum("nji,nkj->nki", R, u)   # R^T u in KP
    sph = np.arccos(np.clip(np.einsum("nki,ki->nk", u_P, u0), -1.0, 1.0))
    uni = np.arccos(np.clip(np.einsum("nki,ki->nk", u, u0), -1.0, 1.0))
    return sph, uni
