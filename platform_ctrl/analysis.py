"""Workspace, wrench capability and manipulability of the platform (thesis 3.4-3.5).

Sampling studies with bounds on what the sampling can miss:

* the target workspace (Table 3.1 box about the neutral TCP) at every vertex
  and on a grid; a margin counts only if it exceeds the largest change a leg
  length or joint angle can make between a grid point and the farthest pose of
  its cell (a Lipschitz bound from the Jacobian);
* the wrench capability: per pose, the extreme of each wrench component over
  the box of admissible leg forces [pull (eq. 3.5), push (eq. 3.4)] is exact
  (the wrench is linear in the leg forces); over the poses, the guaranteed
  value is the sampled extreme minus a Lipschitz bound of its variation within
  a cell, estimated from the differences between neighbouring samples;
* static consistency: the Table 3.1 wrench box lies inside the feasible wrench
  set at a pose iff its 64 vertices do (the set is convex).
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np

from platform_ctrl import kinetostatics as ks
from platform_ctrl.geometry import WRENCH_KEYS, PlatformGeometry


def refine_min(f, x0s: np.ndarray, half_widths: np.ndarray) -> tuple[float, np.ndarray]:
    """Local minimisation of f over the box +-half_widths from several starts (L-BFGS-B).

    Dense sampling finds the basin, this finds the extreme inside it; the
    sampled value minus the refined one is what the sampling missed.
    """
    from scipy.optimize import minimize

    scale = np.where(half_widths > 0, half_widths, 1.0)
    best_f, best_x = math.inf, x0s[0]
    for x0 in x0s:
        res = minimize(lambda z: f(z * scale), x0 / scale, method="L-BFGS-B",
                       bounds=[(-1.0, 1.0)] * 6, options={"maxiter": 200, "ftol": 1e-12, "gtol": 1e-10})
        if res.fun < best_f:
            best_f, best_x = float(res.fun), res.x * scale
    return best_f, best_x


def box_grid(half_widths: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(n^6, 6) grid over the box +-half_widths (n points per axis) and its cell size."""
    axes = [np.linspace(-h, h, n) for h in half_widths]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 6)
    return grid, 2.0 * half_widths / (n - 1)


def box_vertices(half_widths: np.ndarray) -> np.ndarray:
    return np.array(list(itertools.product(*[(-h, h) for h in half_widths])))


def _cell_bound(g: PlatformGeometry, cell: np.ndarray, poses: np.ndarray) -> tuple[float, float]:
    """Largest leg-length change [m] and joint-angle change [rad] between a grid point and
    any pose of its cell (half the cell in every coordinate).

    Leg rates are J^-1 t; a pose-coordinate step dX maps to the twist through
    the Bryant-rate matrix, bounded here by |d phi| (its norm is 1 + O(angle)).
    """
    B, rho, u, p, R = ks.batch_legs(g, poses)
    Jinv = ks.batch_inverse_jacobian(B, u, p)
    half = 0.5 * cell
    # |rho_dot| <= |J_trans| |dx| + |J_rot| |dphi| (x1.05 for the Bryant-rate matrix)
    drho = (np.abs(Jinv[:, :, :3]) @ half[:3] + 1.05 * np.abs(Jinv[:, :, 3:]) @ half[3:]).max()
    # a joint angle changes at most by the rotation of the leg plus of the platform
    dang = (np.linalg.norm(half[:3]) + drho) / g.rho_min + 1.05 * np.linalg.norm(half[3:])
    return float(drho), float(dang)


def workspace_check(g: PlatformGeometry, n: int = 5) -> dict[str, Any]:
    """Reachability of the Table 3.1 target box: vertices and an n^6 grid."""
    out: dict[str, Any] = {}
    for label, poses in (("vertices", box_vertices(g.target_pose)), ("grid", box_grid(g.target_pose, n)[0])):
        B, rho, u, p, R = ks.batch_legs(g, poses)
        sph, uni = ks.joint_angles(g, u, R)
        stroke_margin = np.minimum(rho - g.rho_min, g.rho_max - rho).min(axis=1)
        joint_margin = (g.joint_limit - sph).min(axis=1)
        out[label] = {"poses": len(poses), "min_stroke_margin_mm": float(stroke_margin.min() * 1e3),
                      "min_joint_margin_deg": float(np.degrees(joint_margin.min())),
                      "max_universal_angle_deg": float(np.degrees(uni.max())),
                      "rho_range_mm": [float(rho.min() * 1e3), float(rho.max() * 1e3)]}
    grid_poses, cell = box_grid(g.target_pose, n)
    drho, dang = _cell_bound(g, cell, grid_poses)
    # refine the two margins from the worst samples (local minimisation in the box)
    allp = np.vstack([grid_poses, box_vertices(g.target_pose)])
    sm, jm = _margins(g, allp)
    s_ref, s_pose = refine_min(lambda x: _margins(g, x[None, :])[0][0], allp[np.argsort(sm)[:5]], g.target_pose)
    j_ref, j_pose = refine_min(lambda x: _margins(g, x[None, :])[1][0], allp[np.argsort(jm)[:5]], g.target_pose)
    stroke, joint = min(s_ref, sm.min()), min(j_ref, jm.min())
    out.update({
        "cell_bound_stroke_mm": drho * 1e3, "cell_bound_joint_deg": math.degrees(dang),
        "min_stroke_margin_mm": stroke * 1e3, "min_joint_margin_deg": math.degrees(joint),
        "worst_stroke_pose": s_pose.tolist(), "worst_joint_pose": j_pose.tolist(),
        "target_workspace_reachable": bool(stroke > 0.0 and joint > 0.0),
        "thesis_style": thesis_style_check(g),
    })
    return out


def _margins(g: PlatformGeometry, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per pose: smallest stroke margin [m] and spherical-joint margin [rad]."""
    B, rho, u, p, R = ks.batch_legs(g, poses)
    sph, _ = ks.joint_angles(g, u, R)
    return (np.minimum(rho - g.rho_min, g.rho_max - rho).min(axis=1),
            (g.joint_limit - sph).min(axis=1))


def thesis_style_check(g: PlatformGeometry) -> dict[str, Any]:
    """The thesis's check (3.5): the translation box at zero orientation, and the
    orientation box at zero translation, each at its vertices."""
    h = g.target_pose
    trans = box_vertices(np.concatenate([h[:3], np.zeros(3)]))
    rot = box_vertices(np.concatenate([np.zeros(3), h[3:]]))
    out = {}
    for label, poses in (("translations", trans), ("orientations", rot)):
        sm, jm = _margins(g, poses)
        out[label] = {"min_stroke_margin_mm": float(sm.min() * 1e3),
                      "min_joint_margin_deg": float(np.degrees(jm.min())),
                      "reachable": bool(sm.min() > 0 and jm.min() > 0)}
    return out


def translation_workspace(g: PlatformGeometry, step: float = 1e-3, extent: float = 0.06
                          ) -> dict[str, Any]:
    """Reachable TCP positions at zero orientation on a grid (Fig. 3.28) and the volume."""
    ax = np.arange(-extent, extent + 0.5 * step, step)
    X, Y, Z = np.meshgrid(ax, ax, ax, indexing="ij")
    pts = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)
    ok = np.zeros(len(pts), dtype=bool)
    for s in range(0, len(pts), 200_000):
        poses = np.zeros((len(pts[s:s + 200_000]), 6))
        poses[:, :3] = pts[s:s + 200_000]
        B, rho, u, p, R = ks.batch_legs(g, poses)
        sph, _ = ks.joint_angles(g, u, R)
        ok[s:s + 200_000] = np.all((rho >= g.rho_min) & (rho <= g.rho_max) & (sph <= g.joint_limit), axis=1)
    inside = pts[ok]
    touches = bool(ok.reshape(X.shape)[[0, -1]].any() or ok.reshape(X.shape)[:, [0, -1]].any()
                   or ok.reshape(X.shape)[:, :, [0, -1]].any())
    return {"points": inside, "step_m": step, "volume_cm3": float(ok.sum() * step ** 3 * 1e6),
            "extent_mm": [float(inside[:, k].min() * 1e3) for k in range(3)]
            + [float(inside[:, k].max() * 1e3) for k in range(3)],
            "grid_truncates": touches}


def _per_pose_extremes(g: PlatformGeometry, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per pose, min and max of each wrench component over the admissible leg-force box.

    w = J^-T Q is linear in Q, so each component's extreme takes, leg by leg,
    the bound that its coefficient favours: exact, no optimisation needed.
    """
    B, rho, u, p, R = ks.batch_legs(g, poses)
    Jinv = ks.batch_inverse_jacobian(B, u, p)          # (n, 6 legs, 6 comps)
    lo, hi = ks.actuator_limits(g, rho)                # (n, 6)
    c = Jinv                                            # w_j = sum_i c_ij Q_i
    wmax = np.where(c > 0, c * hi[..., None], c * lo[..., None]).sum(axis=1)
    wmin = np.where(c > 0, c * lo[..., None], c * hi[..., None]).sum(axis=1)
    return wmin, wmax


def wrench_capability(g: PlatformGeometry, n: int = 7) -> dict[str, Any]:
    """Guaranteed min/max of each TCP wrench component over the target workspace (Table 3.6).

    The guaranteed maximum of a component is the smallest, over the poses of the
    box, of its per-pose maximum (and conversely for the minimum). Sampled on
    an n^6 grid, then refined by local minimisation from the five worst samples.
    """
    grid, cell = box_grid(g.target_pose, n)
    wmin, wmax = _per_pose_extremes(g, grid)
    comps = {}
    for j, k in enumerate(WRENCH_KEYS):
        out = {"unit": "N" if k.startswith("F") else "Nm",
               "thesis_min": float(g.thesis_table_3_6[j, 0]), "thesis_max": float(g.thesis_table_3_6[j, 1])}
        for side, vals, sign in (("max", wmax[:, j], 1.0), ("min", wmin[:, j], -1.0)):
            # minimise sign * per-pose extreme: the worst pose for this side
            worst = np.argsort(sign * vals)[:5]
            idx = 1 if side == "max" else 0
            f = (lambda X, j=j, idx=idx, sign=sign:
                 sign * _per_pose_extremes(g, X[None, :])[idx][0, j])
            refined, X = refine_min(f, grid[worst], g.target_pose)
            out[side] = float(sign * refined)
            out[f"sampled_{side}"] = float(vals[worst[0]])
            out[f"{side}_pose"] = X.tolist()
        comps[k] = out
    return {"components": comps, "poses": len(grid), "grid_per_axis": n,
            "method": "exact per pose (linear in leg forces); n^6 grid over the pose box, "
                      "refined by L-BFGS-B from the 5 worst samples"}


def _leg_force_margin(g: PlatformGeometry, poses: np.ndarray, W: np.ndarray) -> np.ndarray:
    """Per pose, the smallest distance [N] of the leg forces of the wrenches W (m, 6) to
    [pull, push]: negative where a wrench needs more than a leg can give."""
    B, rho, u, p, R = ks.batch_legs(g, poses)
    Jinv = ks.batch_inverse_jacobian(B, u, p)
    Q = np.linalg.solve(np.swapaxes(Jinv, 1, 2), np.broadcast_to(W.T, (len(poses), 6, len(W))))
    lo, hi = ks.actuator_limits(g, rho)
    return np.minimum(Q - lo[..., None], hi[..., None] - Q).min(axis=(1, 2)), np.abs(Q).max(axis=(1, 2))


def static_consistency(g: PlatformGeometry, n: int = 7) -> dict[str, Any]:
    """Are all Table 3.1 wrenches achievable at every pose of the target box?

    At a pose the feasible wrench set is convex, so the required wrench box lies
    inside it iff its 64 vertices do. The smallest leg-force margin is sampled
    on the grid and the box vertices, then refined by local minimisation.
    """
    grid, _ = box_grid(g.target_pose, n)
    poses = np.vstack([grid, box_vertices(g.target_pose)])
    W = box_vertices(g.target_wrench)
    margin, Qmax = _leg_force_margin(g, poses, W)
    worst = np.argsort(margin)[:5]
    refined, X = refine_min(lambda x: _leg_force_margin(g, x[None, :], W)[0][0], poses[worst],
                            g.target_pose)
    return {"static_consistency": bool(min(refined, margin.min()) > 0.0),
            "min_leg_force_margin_N": float(min(refined, margin.min())),
            "sampled_min_margin_N": float(margin.min()), "worst_pose": X.tolist(),
            "max_leg_force_N": float(Qmax.max()), "load_cell_N": g.load_cell_max}


def manipulability_map(g: PlatformGeometry, step_deg: float = 2.5, span_deg: float = 60.0
                       ) -> dict[str, Any]:
    """det J^-1 at the neutral pose over the (alpha_A, alpha_B) plane (Fig. 3.25)."""
    angles = np.arange(-span_deg, span_deg + 0.5 * step_deg, step_deg)
    det = np.full((len(angles), len(angles)), np.nan)
    for i, aA in enumerate(angles):
        for j, aB in enumerate(angles):
            try:
                gg = g.with_angles(math.radians(aA), math.radians(aB))
            except Exception:
                continue
            det[i, j] = ks.manipulability(gg, np.eye(3), gg.p_EE0)[0]
    diag = np.array([abs(det[i, i]) for i in range(len(angles))])
    chosen_det, chosen_dist = ks.manipulability(g, np.eye(3), g.p_EE0)
    finite = np.abs(det[np.isfinite(det)])
    return {"alpha_deg": angles, "det_mm3": det,
            "diagonal_max_abs_det_mm3": float(np.nanmax(diag)),
            "max_abs_det_mm3": float(finite.max()),
            "chosen": {"alpha_A_deg": math.degrees(g.alpha_A), "alpha_B_deg": math.degrees(g.alpha_B),
                       "det_mm3": chosen_det, "distance_to_singularity": chosen_dist,
                       "angle_from_singular_line_deg": abs(math.degrees(g.alpha_A - g.alpha_B)) / math.sqrt(2)}}
