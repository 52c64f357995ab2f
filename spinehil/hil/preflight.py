"""What the specimen does under a protocol's loads, checked before anything moves.

The protocol loader (:mod:`spinehil.hil.protocol`) checks the loads themselves; this module
predicts the motion they cause and checks it against the protocol's motion limits (declared or
default) and the platform's strokes, so that a protocol that would drive the rig to its end stops
or the specimen past its range is refused before the first valve opens:

- virtual mode: the C5-C6 model's static equilibrium (Newton, :mod:`vertebra_model.statics`);
- implant mode: the implanted equilibrium (:func:`vertebra_model.implants.implanted_equilibrium`);
- wrench mode: the specimen's stiffness (a spring: K^-1 w; the shaft does not move).

Each protocol load taken is a per-axis extreme of the program (the preload included); the motion is
the TCP's displacement from the neutral pose, as the controller's guard measures it ([m, rad],
Bryant angles). The legs' strokes at the predicted pose must lie within
:data:`platform_ctrl.control.Limits.stroke`.
"""
from __future__ import annotations

import math

import numpy as np

from spinehil.core.errors import ParameterError, SolverError
from spinehil.core.spatial import bryant_angles

MOTION_AXES = ("x", "y", "z", "phix", "phiy", "phiz")


def extreme_loads(protocol, dt: float = 0.01) -> np.ndarray:
    """(n, 6) loads [N, Nm]: the preload and, per axis, the program's largest and smallest value
    (sampled every ``dt`` s, each phase's ends included), without repeats."""
    t = np.concatenate([np.arange(0.0, protocol.duration, dt), [ph.t_end - 1e-9 for ph in protocol.phases]])
    w = protocol.targets(np.clip(t, 0.0, None))
    picks = [protocol.preload]
    for j in range(6):
        picks += [w[int(np.argmax(w[:, j]))], w[int(np.argmin(w[:, j]))]]
    out: list[np.ndarray] = []
    for p in picks:
        if not any(np.allclose(p, q, atol=1e-9) for q in out):
            out.append(np.asarray(p, float))
    return np.array(out)


def _tcp_displacement(R65: np.ndarray, p65: np.ndarray, R_0K5: np.ndarray, p_0K5: np.ndarray,
                      p_EE0: np.ndarray) -> np.ndarray:
    """TCP displacement [m, Bryant rad] from the neutral pose, K5 fixed at (R_0K5, p_0K5) in K0 and
    at (R65, p65) in K6 (the TCP frame)."""
    R = R_0K5 @ R65.T
    p = p_0K5 - R @ p65
    return np.concatenate([p - p_EE0, bryant_angles(np.ascontiguousarray(R))])


def predicted_motion(protocol, mode: str | None = None, implant=None, facets: str = "cylinder"
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(loads (n, 6) [N, Nm], TCP displacements (n, 6) [m, rad]) at :func:`extreme_loads`.

    Raises :class:`ParameterError` naming the load when the specimen's model finds no
    equilibrium under it (a load beyond what the model can carry)."""
    from platform_ctrl.geometry import load_platform
    from spinehil.hil.specimens import implant_of, reference_K5, tissue_params
    mode = mode or protocol.mode
    g = load_platform()
    loads = extreme_loads(protocol)
    motion = np.zeros_like(loads)
    if mode in ("virtual", "implant"):
        from vertebra_model.model import Segment
        from vertebra_model.parameters import resolve_params
        sp = resolve_params(tissue_params(protocol) if mode == "implant" else None)    # as assembly.build
        R_0K5, p_0K5 = reference_K5(g, sp)
        if mode == "virtual":
            from vertebra_model.statics import solve_equilibrium
            seg = Segment(facets=facets)

            def pose(w, q0):
                eq = solve_equilibrium(seg, seg.load(w[:3], w[3:]), q0)
                return seg.pose_from_q(eq.q), eq.q
        else:
            from vertebra_model.implants import implanted_equilibrium
            seg = Segment(sp, facets=facets, disc=False)
            imp = implant if implant is not None and not isinstance(implant, str) else implant_of(protocol, implant)

            def pose(w, q0):
                eq = implanted_equilibrium(seg, imp, (w[:3], w[3:]), q0, state="current")
                return (eq.R, eq.p), eq.q
        q_pre = None
        for k, w in enumerate(loads):
            try:
                (R65, p65), q = pose(w, q_pre)
            except SolverError as exc:
                raise ParameterError(f"protocol {protocol.name}: the {mode} specimen finds no static "
                                     f"equilibrium under {_words(w)} ({exc}); the load is beyond what "
                                     "the model carries") from None
            if k == 0:
                q_pre = q
            motion[k] = _tcp_displacement(R65, p65, R_0K5, p_0K5, g.p_EE0)
    else:
        sp = getattr(protocol, "specimen", None)
        if sp is not None and sp.stiffness is not None:
            K = np.asarray(sp.stiffness, float)
            motion = np.linalg.solve(K, loads.T).T
        # the shaft (and any other rigid specimen) holds the TCP where it is
    return loads, motion


def check(protocol, mode: str | None = None, implant=None, facets: str = "cylinder") -> dict:
    """Refuse (:class:`ParameterError`) a run whose predicted motion passes a motion limit of the
    protocol or needs a leg beyond the guard's stroke limit; else the prediction, in thesis units."""
    from platform_ctrl import kinetostatics as ks
    from platform_ctrl.control import Limits
    from platform_ctrl.geometry import load_platform
    g = load_platform()
    loads, motion = predicted_motion(protocol, mode, implant, facets)
    lim = protocol.limits.motion
    stroke = Limits().stroke
    worst_stroke = 0.0
    for w, d in zip(loads, motion):
        for j, a in enumerate(MOTION_AXES):
            if not abs(d[j]) <= lim[j] * (1 + 1e-9):
                unit, f = ("mm", 1e3) if j < 3 else ("deg", 180.0 / math.pi)
                which = "default" if a in protocol.limits.defaulted else "declared"
                raise ParameterError(
                    f"protocol {protocol.name}: under {_words(w)} the specimen would move the TCP "
                    f"{a} = {d[j] * f:.3g} {unit}, beyond the {which} motion limit {lim[j] * f:.3g} {unit}")
        R, p = ks.pose_matrix(np.concatenate([g.p_EE0 + d[:3], d[3:]]))
        s = ks.inverse_kinematics(g, R, p) - g.rho_mid
        worst_stroke = max(worst_stroke, float(np.abs(s).max()))
        if np.abs(s).max() > stroke:
            i = int(np.argmax(np.abs(s)))
            raise ParameterError(
                f"protocol {protocol.name}: under {_words(w)} leg {i + 1} would need a stroke of "
                f"{s[i] * 1e3:+.2f} mm, beyond the guard's {stroke * 1e3:.1f} mm")
    return {"loads": loads.tolist(), "max_motion_mm_deg": (np.abs(motion).max(axis=0)
                                                           * np.array([1e3] * 3 + [180 / math.pi] * 3)).tolist(),
            "max_stroke_mm": worst_stroke * 1e3}


def _words(w: np.ndarray) -> str:
    names = ("Fx", "Fy", "Fz", "Mx", "My", "Mz")
    parts = [f"{n} = {x:.4g} {'N' if n[0] == 'F' else 'Nm'}" for n, x in zip(names, w) if abs(x) > 1e-9]
    return "the load " + (", ".join(parts) if parts else "zero")
