"""Biofidelic implant test: an implant-mode protocol in lockstep, with the implant's
motion and load sharing against the intact model's (and the implanted model's)
static prediction under the same load (``spinehil implant-test``).

The run: the simulated rig carries a model implant (``vertebra_model.implants``)
between TCP and rack; the model node renders the tissues without the disc
(ligaments and facets) through the virtual coupling; the legs' target is minus
(tissues + protocol load). At the extremes of each protocol phase the report
takes, from what a lab measures:

- motion: C5 relative to C6 from the measured TCP pose (forward kinematics of
  the strokes), relative to the implanted reference (the intact segment's
  unloaded pose, ``nodes.reference_K5``), rotation vector [deg] and
  translation [mm] in K6 axes;
- the implant's load: from the six load cells, the legs' TCP wrench minus the
  platform's weight is what the implant holds (quasi-static: the platform's
  inertia is neglected), expressed on C5 about the K5 origin, K6 axes.

and sets them beside two static predictions at the same load (thesis 2.2 model,
``vertebra_model.implants``): the implanted segment (tissues without disc +
the same implant model) and the intact segment (its disc carries the share).
"""

from __future__ import annotations

import numpy as np

from spinehil.core.errors import InputError
from spinehil.core.spatial import so3_log

DEG = np.pi / 180.0
AXES = ("Fx", "Fy", "Fz", "Mx", "My", "Mz")
# [s] the implant's load is the load cells' mean over this window up to each instant: a
# stiff implant rings in the force loop, and the window spans two periods of that ringing
# while a 0.5 Hz cycle moves little within it (docs/implants.md, "The implant test's load").
LOAD_WINDOW_S = 0.012


def _rotvec(R: np.ndarray) -> np.ndarray:
    return so3_log(np.ascontiguousarray(R))


def _c5_in_c6(pose: np.ndarray, R_0K5: np.ndarray, p_0K5: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """K5 in K6 (R, p [m]) from the TCP pose [m, Bryant rad] (K6 is the TCP frame)."""
    from platform_ctrl import kinetostatics as ks
    R, p = ks.pose_matrix(pose)
    return R.T @ R_0K5, R.T @ (p_0K5 - p)


def _motion(R65, p65, R_ref, p_ref) -> np.ndarray:
    """[dx, dy, dz (mm), rotation vector (deg)] of C5 on C6 from the reference, K6 axes."""
    return np.concatenate([(p65 - p_ref) * 1e3, _rotvec(R65 @ R_ref.T) / DEG])


def _instants(protocol, dt: float = 0.01) -> list[tuple[float, str, int]]:
    """(t, phase, principal axis index) at each extreme of the principal moment of every
    phase that moves a moment axis: the last maximum and the last minimum in the phase."""
    out = []
    for ph in protocol.phases:
        t = np.arange(ph.t_start, ph.t_end - 1e-9, dt)
        if len(t) < 2:
            continue
        axes = [a for a in protocol.principal_axes(t[len(t) // 2]) if a.startswith("M")]
        if not axes:
            continue
        j = AXES.index(axes[0])
        w = protocol.targets(t)[:, j]
        for k in (len(w) - 1 - int(np.argmax(w[::-1])), len(w) - 1 - int(np.argmin(w[::-1]))):
            if abs(w[k]) > 1e-6 and all(abs(t[k] - o[0]) > dt for o in out):
                out.append((float(t[k]), ph.name, j))
    return sorted(out)


def implant_test(protocol_name: str = "implant_siskey", implant: str | None = None, effects: str = "all",
                 seed: int = 0, progress: bool = False) -> dict:
    """Run ``protocol_name`` in implant mode (lockstep, simulated rig) and compare the
    implant's motion and load share at the extremes with the static predictions."""
    from platform_ctrl import kinetostatics as ks
    from platform_ctrl.plant import Effects
    from spinehil.hil.assembly import build
    from spinehil.hil.lockstep import Lockstep
    from spinehil.hil.protocol import load_protocol
    from spinehil.hil.specimens import implant_name, implant_of
    from vertebra_model.implants import implanted_equilibrium, intact_equilibrium
    from vertebra_model.model import Segment

    proto = load_protocol(protocol_name)
    inst = _instants(proto)
    if not inst:
        raise InputError(f"protocol {proto.name}: no phase moves a moment axis; nothing to compare")
    name = implant_name(proto, implant)
    rig_implant = implant_of(name=name)
    ls = Lockstep(build("implant", proto, implant=rig_implant, effects=Effects.parse(effects), seed=seed))
    R_0K5, p_0K5 = ls.model.R_0K5, ls.model.p_0K5
    R_ref, p_ref = _c5_in_c6(np.concatenate([ls.ctrl.g.p_EE0, np.zeros(3)]), R_0K5, p_0K5)
    samples = {}
    todo = [int(round(t / ls.dt)) for t, _, _ in inst]
    n_avg = max(1, int(round(LOAD_WINDOW_S / ls.dt)))
    window = {k - i: k for k in todo for i in range(n_avg)}   # sample -> the instant it belongs to
    sums: dict[int, np.ndarray] = {}

    def tap(l):
        if l.k not in window:
            return
        c = l.ctrl
        R, p = ks.pose_matrix(c.pose)
        F_tcp = ks.wrench_of_leg_forces(c.g, R, p, c.meas.Q) - c.weight_wrench()
        R65, p65 = _c5_in_c6(c.pose, R_0K5, p_0K5)
        F6, M6 = R.T @ F_tcp[:3], R.T @ F_tcp[3:]
        w5 = np.concatenate([F6, M6 - np.cross(p65, F6)])          # implant on C5, about K5
        sums[window[l.k]] = sums.get(window[l.k], 0.0) + w5 / n_avg
        if l.k in todo:                                            # the window's last sample
            samples[l.k] = {"load": l.model.load.copy(), "motion": _motion(R65, p65, R_ref, p_ref),
                            "implant_wrench": sums[l.k], "fault": c.guard.reason}
            if progress:
                print(f"  t = {l.now:6.2f} s  sampled", flush=True)

    ls.sup.arm()
    ls.sup.start(0.0)
    ls.run(inst[-1][0] + 2 * ls.dt, tap)
    if ls.ctrl.guard.reason is not None:
        raise InputError(f"the implant run ended in the safe state: {ls.ctrl.guard.reason}")

    tissues, intact = Segment(disc=False), Segment()
    pred_implant = implant_of(name=name)
    q_s = None
    st = getattr(pred_implant, "initial_state", None)
    unl = implanted_equilibrium(tissues, pred_implant, (np.zeros(3), np.zeros(3)), state=st)
    q_i, st, prev = unl.q, unl.implant_state, unl.load
    rows = []
    for (t, phase, j), k in zip(inst, todo):
        s = samples[k]
        F, M = s["load"][:3], s["load"][3:]
        e_i = implanted_equilibrium(tissues, pred_implant, (F, M), q_i, st, from_load=prev)
        q_i, st, prev = e_i.q, e_i.implant_state, e_i.load
        e_s = intact_equilibrium(intact, (F, M), q_s)
        q_s = e_s.q
        m_i, m_s = _motion(e_i.R, e_i.p, R_ref, p_ref), _motion(e_s.R, e_s.p, R_ref, p_ref)
        w_hil, w_imp, w_disc = s["implant_wrench"], e_i.shares[e_i.carrier], e_s.shares["disc"]
        applied_M, comp = float(s["load"][j]), -float(F[2])

        def share(w):
            return {"compression_N": float(w[2]),
                    "compression_share": float(w[2]) / comp if comp > 0 else None,
                    "moment_Nm": float(-w[j]),
                    "moment_share": float(-w[j]) / applied_M if abs(applied_M) > 1e-9 else None}
        rows.append({
            "t_s": t, "phase": phase, "axis": AXES[j], "moment_Nm": applied_M, "compression_N": comp,
            "rotation_deg": {"hil": float(s["motion"][j]), "implanted_model": float(m_i[j]),
                             "intact_model": float(m_s[j])},
            "motion_hil": s["motion"].tolist(), "motion_implanted_model": m_i.tolist(),
            "motion_intact_model": m_s.tolist(),
            "implant_hil": share(w_hil), "implant_model": share(w_imp), "intact_disc": share(w_disc),
        })
    rot_err = [abs(r["rotation_deg"]["hil"] - r["rotation_deg"]["implanted_model"]) for r in rows]
    return {"protocol": proto.name, "implant": name, "effects": effects, "instants": rows,
            "rotation_error_deg_max": float(max(rot_err)),
            "notes": "motion: C5 on C6 from the intact unloaded pose, K6 axes (mm, deg); implant load "
                     "from the load cells (legs' TCP wrench minus weight, averaged over the "
                     f"{1e3 * LOAD_WINDOW_S:.0f} ms up to the instant) on C5 about K5; shares: "
                     "the carrier's compression / applied compression and its moment about K5 on "
                     "the principal axis / applied moment; models: static equilibria at the same load"}


def format_implant_test(res: dict) -> str:
    lines = [f"implant test: protocol {res['protocol']}, implant {res['implant']} (lockstep, simulated rig, "
             f"effects {res['effects']})",
             "rotation of C5 on C6 [deg] at each extreme: HIL (measured) | implanted model | intact model;"
             " load carried by the implant (HIL, implanted model) and by the intact disc:",
             f"{'t [s]':>6} {'phase':18} {'load':>12} {'HIL':>7} {'impl.':>7} {'intact':>7}   "
             f"{'Fz share HIL/impl./disc':>24}   {'M share HIL/impl./disc':>23}"]
    for r in res["instants"]:
        def pc(x):
            return "   -" if x is None else f"{100 * x:4.0f}"
        rd = r["rotation_deg"]
        lines.append(
            f"{r['t_s']:6.2f} {r['phase'][:18]:18} {r['axis']}={r['moment_Nm']:+5.2f} Nm "
            f"{rd['hil']:+7.2f} {rd['implanted_model']:+7.2f} {rd['intact_model']:+7.2f}   "
            f"{pc(r['implant_hil']['compression_share'])} {pc(r['implant_model']['compression_share'])} "
            f"{pc(r['intact_disc']['compression_share'])} %          "
            f"{pc(r['implant_hil']['moment_share'])} {pc(r['implant_model']['moment_share'])} "
            f"{pc(r['intact_disc']['moment_share'])} %")
    lines.append(f"largest |HIL - implanted model| rotation: {res['rotation_error_deg_max']:.3f} deg")
    return "\n".join(lines)
