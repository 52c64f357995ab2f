"""The benchmark corpus of ``spinehil bench residual``: records from a generator of its own.

Separate from the test fixtures of :mod:`spinehil.residual.synth` (its own excitation code:
multisine, ramp-and-hold and step styles; its own plants; its own seeds), each record is what
a rig would measure with one or two effects injected physically (in the plant, the valve, the
specimen, the legs or the sensor), plus sensor noise. A case says what was injected and what a
right answer names: the family of :mod:`spinehil.residual.space` and, for element, input and
leg effects, the element (e.g. ``ligament CL_left``, ``valve 1``, ``leg 4``). Cases flagged
``outside`` carry an effect no member of the space has (a periodic disturbance, a fixture
slipping at one instant, a wandering external force): the right answer is ``unexplained
structure`` located on the channel that carries it.

Plants: actuator -- the identified model of actuator 1 integrated open loop at 10 substeps
per 1 ms sample (the analysis uses 4) from a valve command that sets the pressure through the
valve's steady state; its identified parameters changed for element cases (the same
definitions as the space's: :func:`space.modified_actuator`). Vertebra -- rotations
prescribed, translations solved for a pure axial compression on a 10 Hz grid and
interpolated, the load minus the tissue wrench of a segment whose element parameters are
changed for element cases. Platform -- a pose trajectory, strokes from inverse kinematics,
leg forces about the weight-holding ones, the TCP wrench J^-T Q minus the weight.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.signal import lfilter

STYLES = ("multisine", "ramp_hold", "steps")
NOISE = {"p": 200.0, "s": 1e-5, "Q": 0.5, "force": 0.2, "moment": 0.005, "length": 2e-7,
         "angle": math.radians(0.0002), "leg_s": 2e-7, "leg_Q": 0.3, "tcp_force": 0.2, "tcp_moment": 0.01}


# ====================================================================== excitation

def excitation(style: str, t: np.ndarray, rng: np.random.Generator, lo: float, hi: float,
               smooth_s: float = 0.0) -> np.ndarray:
    """A signal between lo and hi of one style: ``multisine`` (five random-phase sines,
    0.04-0.8 Hz), ``ramp_hold`` (ramps of 1-3 s to random levels, holds of 3-8 s), ``steps``
    (random levels held 1-5 s; ``smooth_s`` > 0: raised-cosine transitions of that length)."""
    dt = float(t[1] - t[0])
    if style == "multisine":
        f = np.sort(rng.uniform(0.04, 0.8, 5))
        x = sum(f_ ** -0.5 * np.sin(2 * math.pi * f_ * t + rng.uniform(0, 2 * math.pi)) for f_ in f)
        x = (x - x.min()) / (x.max() - x.min())
        return lo + (hi - lo) * x
    pts_t, pts_v = [0.0], [rng.uniform(0.3, 0.7)]
    while pts_t[-1] < t[-1]:
        if style == "ramp_hold":
            pts_t += [pts_t[-1] + rng.uniform(1.0, 3.0)]
            pts_v += [rng.uniform(0.0, 1.0)]
            pts_t += [pts_t[-1] + rng.uniform(3.0, 8.0)]
            pts_v += [pts_v[-1]]
        elif style == "steps":
            hold = rng.uniform(1.0, 5.0)
            pts_t += [pts_t[-1] + hold, pts_t[-1] + hold + max(smooth_s, dt)]
            pts_v += [pts_v[-1], rng.uniform(0.0, 1.0)]
        else:
            raise ValueError(f"unknown excitation style {style!r}; expected one of {', '.join(STYLES)}")
    x = np.interp(t, pts_t, pts_v)
    if style == "steps" and smooth_s > 0:
        w = max(3, int(round(smooth_s / dt)))
        k = 0.5 * (1 - np.cos(2 * math.pi * np.arange(w) / (w - 1)))
        x = np.convolve(np.pad(x, (w, w), mode="edge"), k / k.sum(), mode="same")[w:-w]
    return lo + (hi - lo) * x


def _rate(x, dt):
    return np.gradient(x, dt)


def _lag(x, dt, tau):
    """First-order lag (exact zero-order-hold discretisation), from rest at x[0]."""
    a = math.exp(-dt / tau)
    y, _ = lfilter([1 - a], [1, -a], x, zi=[a * x[0]])
    return y


def _second_order(x, dt, f, zeta):
    """Second-order low-pass (bilinear transform of w^2 / (s^2 + 2 zeta w s + w^2)), from rest."""
    from scipy.signal import bilinear
    w = 2 * math.pi * f
    b, a = bilinear([w * w], [1, 2 * zeta * w, w * w], fs=1 / dt)
    from scipy.signal import lfilter_zi
    y, _ = lfilter(b, a, x, zi=lfilter_zi(b, a) * x[0])
    return y


def _dahl(x, sigma, Fc):
    """Dahl friction force along a path x: dF/dx = sigma (1 - F/Fc sgn dx)."""
    F = np.zeros(len(x))
    f = 0.0
    dx = np.diff(x, prepend=x[0])
    for k in range(len(x)):
        s = 1.0 if dx[k] > 0 else -1.0
        f += sigma * dx[k] * (1 - f / Fc * s)
        F[k] = f
    return F


def _maxwell(x, dt, k, tau):
    """Force of a Maxwell element (spring k, dashpot k tau) driven by the displacement x."""
    a = math.exp(-dt / tau)
    dx = np.diff(x, prepend=x[0])
    y = lfilter([1.0], [1, -a], dx)             # spring deflection, relaxing with tau
    return k * y


# ====================================================================== actuator

def actuator_record(style: str, effects: dict, seed: int, duration_s: float = 60.0) -> dict:
    """One actuator at 1 kHz. The muscle's force falls with the stroke (dg/ds < 0 in the
    identified model): friction, creep and a stiffening past a knee enter with that sign
    (they oppose the stroke, as the truth plant's braid friction)."""
    from platform_ctrl import IDENTIFIED_DIR
    from platform_ctrl.actuator_model import ActuatorModel
    from spinehil.residual.space import modified_actuator
    m = ActuatorModel.load(IDENTIFIED_DIR / "actuator_1.toml")
    rng = np.random.default_rng(seed)
    dt = 1e-3
    n = int(round(duration_s / dt))
    t = np.arange(n) * dt
    s = excitation(style, t, rng, -0.012, 0.012, smooth_s=0.4)
    p_tgt = excitation(style, t, rng, 1.6e5, 4.2e5)
    ug = np.asarray(m.u_grid, float)
    pss = np.array([m.steady_pressure(u) for u in ug])
    u = np.interp(p_tgt, pss, ug) + 0.02 * np.sin(2 * math.pi * 2.3 * t) + 0.015 * np.sin(2 * math.pi * 7.1 * t)
    ue = u.copy()
    e = effects
    if "transport_delay" in e:
        ue = np.interp(t - e["transport_delay"]["delay_s"], t, ue)
    if "valve_lag" in e:
        ue = _lag(ue, dt, e["valve_lag"]["tau_s"])
    if "valve_dynamics" in e:
        ue = _second_order(ue, dt, e["valve_dynamics"]["f_Hz"], 0.7)
    if "dead_band" in e:
        c, w = e["dead_band"]["centre_V"], e["dead_band"]["width_V"]
        d = ue - c
        ue = c + np.sign(d) * np.maximum(np.abs(d) - w / 2, 0.0)
    if "saturation_high" in e:
        ue = np.minimum(ue, e["saturation_high"]["u_max_V"])
    mt = m
    if "actuator_parameter" in e:
        mt = modified_actuator(m, [{e["actuator_parameter"]["name"]: e["actuator_parameter"]["factor"]}])
    p = mt.predict_pressure(ue, s, float(p_tgt[0]), dt, n_sub=10)
    s_true = s + (e["stroke_zero"]["offset_m"] if "stroke_zero" in e else 0.0)
    Q = m.force_series(s_true, p)
    v = _rate(s, dt)
    if "hysteresis" in e:
        Q = Q - _dahl(s, e["hysteresis"]["F_c_N"] / e["hysteresis"]["x_c_m"], e["hysteresis"]["F_c_N"])
    if "coulomb_friction" in e:
        Q = Q - e["coulomb_friction"]["F_N"] * np.tanh(v / 1e-3)
    if "viscous_friction" in e:
        Q = Q - e["viscous_friction"]["b_Ns_per_m"] * v
    if "creep" in e:
        Q = Q - _maxwell(s, dt, e["creep"]["k_N_per_m"], e["creep"]["tau_s"])
    if "hinge_above" in e:
        Q = Q - e["hinge_above"]["k_N_per_m"] * np.maximum(s - e["hinge_above"]["knee_m"], 0.0)
    rd = np.random.default_rng(seed + 7919)
    Qr = Q.copy()
    if "sensor_gain" in e:
        Qr = e["sensor_gain"]["gain"] * Qr + e["sensor_gain"]["offset_N"]
    if "sensor_lag" in e:
        Qr = _lag(Qr, dt, e["sensor_lag"]["tau_s"])
    if "drift" in e:
        Qr = Qr + e["drift"]["offset_N"] * (1 - np.exp(-t / e["drift"]["tau_s"]))
    if "ramp" in e:
        Qr = Qr + e["ramp"]["rate_N_per_s"] * t
    if "periodic" in e:                      # outside the space: a 3.7 Hz disturbance
        Qr = Qr + e["periodic"]["amplitude_N"] * np.sin(2 * math.pi * e["periodic"]["f_Hz"] * t)
    Qr = Qr + rd.normal(0, NOISE["Q"], n)
    if "quantisation" in e:
        q = e["quantisation"]["step_N"]
        Qr = q * np.round(Qr / q)
    return {"t": t, "u1": np.r_[u[0], u[:-1]], "p1": p + rd.normal(0, NOISE["p"], n),
            "s1": s + rd.normal(0, NOISE["s"], n), "Q1": Qr}


# ====================================================================== vertebra

def _segment(effects: dict):
    from vertebra_model.model import Segment
    from vertebra_model.parameters import load_params, with_facet_gap
    P = load_params()
    if "element_stiffness" in effects or "element_reference_length" in effects:
        ligs = []
        for g in P.ligaments:
            es = effects.get("element_stiffness", {})
            er = effects.get("element_reference_length", {})
            if es.get("ligament") == g.name:
                f = es["factor"]
                g = dataclasses.replace(g, F_A=g.F_A * f, F_B=g.F_B * f, F_max=g.F_max * f)
            if er.get("ligament") == g.name:
                g = dataclasses.replace(g, l0=g.l0 * (1 + er["change"]))
            ligs.append(g)
        P = dataclasses.replace(P, ligaments=tuple(ligs))
        if "disc" in effects.get("element_stiffness", {}):
            es = effects["element_stiffness"]
            P = dataclasses.replace(P, disc=dataclasses.replace(P.disc, **{es["disc"]: getattr(P.disc, es["disc"]) * es["factor"]}))
    if "element_gap" in effects:
        P = with_facet_gap(P, effects["element_gap"]["gap_m"])
    return Segment(P)


def vertebra_record(style: str, effects: dict, seed: int, duration_s: float = 60.0) -> dict:
    from spinehil.residual.synth import _load_at, _solve_translations
    from vertebra_model.statics import solve_equilibrium
    e = effects
    seg = _segment(e)
    rng = np.random.default_rng(seed)
    dt = 0.01
    n = int(round(duration_s / dt))
    t = np.arange(n) * dt
    q_eq = solve_equilibrium(seg, seg.load(np.zeros(3), np.zeros(3))).q
    A = math.radians(3.0)
    theta = np.stack([excitation(style, t, rng, -a * A, a * A, smooth_s=0.5) for a in (0.8, 1.0, 0.7)], axis=1)
    fade = np.clip(t / 1.5, 0, 1)
    theta = theta * fade[:, None]
    P = 60.0 + 30.0 * np.sin(2 * math.pi * t / 29.0 + rng.uniform(0, 2 * math.pi))
    step = 10                                     # translations solved at 10 Hz, interpolated
    idx = np.r_[np.arange(0, n, step), n - 1]
    X = np.zeros((len(idx), 3))
    x_prev, jac = q_eq[:3].copy(), [None]
    from spinehil.core.errors import SolverError
    for j, k in enumerate(idx):
        try:
            q = _solve_translations(seg, q_eq[3:] + theta[k], float(P[k]), x_prev, jac)
            x_prev = q[:3].copy()
        except SolverError:          # at a jump of the facet force: the last translations held
            jac[0] = None
        X[j] = x_prev
    from scipy.interpolate import CubicSpline
    Xs = CubicSpline(t[idx], X, axis=0)(t)
    W = np.zeros((n, 6))
    pose = np.zeros((n, 6))
    for k in range(n):
        q = np.r_[Xs[k], q_eq[3:] + theta[k]]
        W[k] = _load_at(seg, q)
        pose[k] = seg.displacement(q)
    om = np.stack([_rate(theta[:, a], dt) for a in range(3)], axis=1)
    kr = np.array([12.0, 10.0, 25.0])            # Nm/rad scale of the effects per axis
    if "viscous_friction" in e:
        W[:, 3:] += e["viscous_friction"]["fraction"] * kr * om
    if "creep" in e:
        for a in range(3):
            W[:, 3 + a] += _maxwell(theta[:, a], dt, e["creep"]["fraction"] * kr[a], e["creep"]["tau_s"])
    if "hysteresis" in e:
        for a in range(3):
            W[:, 3 + a] += _dahl(theta[:, a], e["hysteresis"]["M_c_Nm"] / e["hysteresis"]["x_c_rad"], e["hysteresis"]["M_c_Nm"])
    if "hinge_above" in e:                         # one-sided stiffening in flexion past a knee
        a = 1
        W[:, 3 + a] += e["hinge_above"]["k_Nm_per_rad"] * np.maximum(theta[:, a] - e["hinge_above"]["knee_rad"], 0.0)
    if "step" in e:                                # outside the space: the fixture slips once
        W[:, 3] += np.where(t > e["step"]["t_s"], e["step"]["M_Nm"], 0.0)
    if "sensor_gain" in e:
        W = e["sensor_gain"]["gain"] * W + e["sensor_gain"]["offset"]
    if "crosstalk" in e:
        W = W @ np.asarray(e["crosstalk"]["C"]).T
    if "mount_rotation" in e:
        from spinehil.core.spatial import rot_z
        R = rot_z(e["mount_rotation"]["theta_z_rad"])
        W = np.c_[W[:, :3] @ R.T, W[:, 3:] @ R.T]
    if "sensor_lag" in e:
        j = ("Fx", "Fy", "Fz", "Mx", "My", "Mz").index(e["sensor_lag"]["channel"])
        W[:, j] = _lag(W[:, j], dt, e["sensor_lag"]["tau_s"])
    rd = np.random.default_rng(seed + 104729)
    W = W + rd.normal(0, 1, (n, 6)) * np.r_[[NOISE["force"]] * 3, [NOISE["moment"]] * 3]
    pose = pose + rd.normal(0, 1, (n, 6)) * np.r_[[NOISE["length"]] * 3, [NOISE["angle"]] * 3]
    ch = {"t": t}
    for j, c in enumerate(("x", "y", "z", "phix", "phiy", "phiz")):
        ch[c] = pose[:, j]
    for j, c in enumerate(("Fx", "Fy", "Fz", "Mx", "My", "Mz")):
        ch[c] = W[:, j]
    return ch


# ====================================================================== platform

def platform_record(style: str, effects: dict, seed: int, duration_s: float = 60.0) -> dict:
    from platform_ctrl import kinetostatics as ks
    from platform_ctrl.geometry import load_platform
    e = effects
    g = load_platform()
    rng = np.random.default_rng(seed)
    dt = 0.01
    n = int(round(duration_s / dt))
    t = np.arange(n) * dt
    pose = np.stack([excitation(style, t, rng, -a, a, smooth_s=0.5)
                     for a in [3e-3] * 3 + [math.radians(2.0)] * 3], axis=1)
    dQ = np.stack([excitation(style if style != "steps" else "multisine", t, rng, -100.0, 100.0) for _ in range(6)], axis=1)
    vel = np.stack([_rate(pose[:, j], dt) for j in range(6)], axis=1)
    S, Qm, W = np.empty((n, 6)), np.empty((n, 6)), np.empty((n, 6))
    gain = np.ones(6)
    off = np.zeros(6)
    ds = np.zeros(6)
    if "leg_force_gain" in e:
        gain[e["leg_force_gain"]["leg"] - 1] += e["leg_force_gain"]["gain_error"]
    if "leg_force_offset" in e:
        off[e["leg_force_offset"]["leg"] - 1] = e["leg_force_offset"]["offset_N"]
    if "leg_length_offset" in e:
        ds[e["leg_length_offset"]["leg"] - 1] = e["leg_length_offset"]["offset_m"]
    for k in range(n):
        R, p = ks.pose_matrix(np.r_[g.p_EE0 + pose[k, :3], pose[k, 3:]])
        S[k] = ks.inverse_kinematics(g, R, p) - g.rho_mid - ds      # the stroke sensor's zero is off by ds
        ww = g.weight_wrench(R, p)
        Qm[k] = ks.leg_forces(g, R, p, ww) + dQ[k]                  # the legs' load cells
        W[k] = ks.wrench_of_leg_forces(g, R, p, Qm[k] * gain + off) - ww
    if "viscous_friction" in e:
        W -= np.r_[[e["viscous_friction"]["b_N_s_per_m"]] * 3, [e["viscous_friction"]["b_Nm_s_per_rad"]] * 3] * vel
    if "wander" in e:                              # outside the space: a wandering external force
        rw = np.cumsum(np.random.default_rng(seed + 3).normal(0, 1, n))
        rw = _lag(rw - rw.mean(), dt, 0.5)
        W[:, 1] += e["wander"]["F_N"] * rw / np.std(rw)
    if "crosstalk" in e:
        W = W @ np.asarray(e["crosstalk"]["C"]).T
    if "mount_rotation" in e:
        from spinehil.core.spatial import rot_z
        R = rot_z(e["mount_rotation"]["theta_z_rad"])
        W = np.c_[W[:, :3] @ R.T, W[:, 3:] @ R.T]
    rd = np.random.default_rng(seed + 1299709)
    ch = {"t": t}
    for i in range(6):
        ch[f"s{i + 1}"] = S[:, i] + rd.normal(0, NOISE["leg_s"], n)
        ch[f"Q{i + 1}"] = Qm[:, i] + rd.normal(0, NOISE["leg_Q"], n)
    for j, c in enumerate(("Fx", "Fy", "Fz", "Mx", "My", "Mz")):
        ch[c] = W[:, j] + rd.normal(0, NOISE["tcp_force" if j < 3 else "tcp_moment"], n)
    return ch


GENERATORS = {"actuator": actuator_record, "vertebra": vertebra_record, "platform": platform_record}


# ====================================================================== the cases

def _xt(i, j, c):
    C = np.eye(6)
    C[i, j] = c
    return C.tolist()


def cases() -> list[dict]:
    """The corpus: id, model kind, class, excitation style, effects {name: parameters}, and the
    right answer: ``expect`` [(family names, element substring or None)] (each must be named),
    or ``outside`` with the channel that carries the effect."""
    A, V, P = "actuator", "vertebra", "platform"
    L = []

    def add(kind, cls, style, effects, expect=(), outside=None):
        L.append({"id": f"{kind}-{cls}-{style}", "kind": kind, "class": cls, "style": style, "effects": effects,
                  "expect": [(tuple(f if isinstance(f, tuple) else (f,)), tg) for f, tg in expect],
                  "outside": outside})
    for st in STYLES:
        add(A, "null", st, {})
        add(V, "null", st, {})
        add(P, "null", st, {})
    # ---- actuator: sensor, time, input, element, regime
    add(A, "sensor_gain", "multisine", {"sensor_gain": {"gain": 1.05, "offset_N": 4.0}}, [("sensor_gain", "Q1")])
    add(A, "sensor_lag", "steps", {"sensor_lag": {"tau_s": 0.03}}, [("sensor_lag", "Q1")])
    add(A, "quantisation", "multisine", {"quantisation": {"step_N": 5.0}}, [("quantisation", "Q1")])
    add(A, "drift", "ramp_hold", {"drift": {"offset_N": 10.0, "tau_s": 15.0}}, [("drift", "Q1")])
    add(A, "ramp", "multisine", {"ramp": {"rate_N_per_s": 0.2}}, [("ramp", "Q1")])
    add(A, "transport_delay", "steps", {"transport_delay": {"delay_s": 0.015}}, [("transport_delay", "valve 1")])
    add(A, "valve_lag", "multisine", {"valve_lag": {"tau_s": 0.04}}, [("valve_lag", "valve 1")])
    add(A, "valve_dynamics", "steps", {"valve_dynamics": {"f_Hz": 6.0}}, [("valve_dynamics", "valve 1")])
    add(A, "dead_band", "multisine", {"dead_band": {"centre_V": 4.3, "width_V": 0.2}}, [("dead_band", "valve 1")])
    add(A, "saturation", "ramp_hold", {"saturation_high": {"u_max_V": 4.5}}, [("saturation_high", "valve 1")])
    add(A, "element_fill_rate", "steps", {"actuator_parameter": {"name": "k2", "factor": 0.8}},
        [("actuator_parameter", "actuator 1 k2")])
    add(A, "element_dead_volume", "multisine", {"actuator_parameter": {"name": "V0", "factor": 1.3}},
        [("actuator_parameter", "actuator 1 V0")])
    add(A, "element_stroke_zero", "ramp_hold", {"stroke_zero": {"offset_m": 1.5e-3}},
        [("actuator_parameter", "actuator 1 stroke zero")])
    add(A, "hysteresis", "multisine", {"hysteresis": {"F_c_N": 12.0, "x_c_m": 0.6e-3}}, [("hysteresis", "Q1")])
    add(A, "coulomb", "multisine", {"coulomb_friction": {"F_N": 6.0}}, [("coulomb_friction", "Q1")])
    add(A, "viscous", "multisine", {"viscous_friction": {"b_Ns_per_m": 600.0}}, [("viscous_friction", "Q1")])
    add(A, "creep", "ramp_hold", {"creep": {"k_N_per_m": 1500.0, "tau_s": 4.0}}, [("creep", "Q1")])
    add(A, "hinge", "multisine", {"hinge_above": {"k_N_per_m": 2000.0, "knee_m": 0.004}}, [("hinge_above", "Q1")])
    add(A, "two_delay_drift", "steps", {"transport_delay": {"delay_s": 0.012}, "drift": {"offset_N": 8.0, "tau_s": 20.0}},
        [("transport_delay", "valve 1"), ("drift", "Q1")])
    add(A, "two_lag_gain", "multisine", {"valve_lag": {"tau_s": 0.03}, "sensor_gain": {"gain": 0.96, "offset_N": -3.0}},
        [("valve_lag", "valve 1"), ("sensor_gain", "Q1")])
    add(A, "two_deadband_hysteresis", "ramp_hold", {"dead_band": {"centre_V": 4.3, "width_V": 0.2},
                                                     "hysteresis": {"F_c_N": 10.0, "x_c_m": 0.5e-3}},
        [("dead_band", "valve 1"), ("hysteresis", "Q1")])
    add(A, "outside_periodic", "multisine", {"periodic": {"amplitude_N": 3.0, "f_Hz": 3.7}}, outside="Q1")
    # ---- vertebra
    add(V, "element_ligament", "multisine", {"element_stiffness": {"ligament": "CL_left", "factor": 1.5}},
        [("element_stiffness", "ligament CL_left")])
    add(V, "element_disc", "ramp_hold", {"element_stiffness": {"disc": "k_phiy_plus", "factor": 1.3}},
        [("element_stiffness", "disc k_phiy+")])
    add(V, "element_gap", "multisine", {"element_gap": {"gap_m": 2e-4}}, [("element_gap", "facet gap")])
    add(V, "sensor_gain", "steps", {"sensor_gain": {"gain": 1.04, "offset": np.r_[0.3, -0.2, 0.5, 0.02, -0.01, 0.015]}},
        [("sensor_gain", None)])
    add(V, "crosstalk", "multisine", {"crosstalk": {"C": _xt(4, 3, 0.05)}}, [("crosstalk", "row My")])
    add(V, "mount_rotation", "multisine", {"mount_rotation": {"theta_z_rad": math.radians(3.0)}}, [("mount_rotation", None)])
    add(V, "sensor_lag", "steps", {"sensor_lag": {"channel": "My", "tau_s": 0.05}}, [("sensor_lag", "My")])
    add(V, "creep", "ramp_hold", {"creep": {"fraction": 0.3, "tau_s": 4.0}}, [("creep", None)])
    add(V, "viscous", "multisine", {"viscous_friction": {"fraction": 0.2}}, [("viscous_friction", None)])
    add(V, "hysteresis", "multisine", {"hysteresis": {"M_c_Nm": 0.08, "x_c_rad": 0.003}}, [("hysteresis", None)])
    add(V, "hinge", "multisine", {"hinge_above": {"k_Nm_per_rad": 20.0, "knee_rad": 0.01}}, [(("hinge_above",), "My")])
    add(V, "two_creep_gain", "ramp_hold", {"creep": {"fraction": 0.3, "tau_s": 4.0},
                                           "sensor_gain": {"gain": 1.04, "offset": np.zeros(6)}},
        [("creep", None), ("sensor_gain", None)])
    add(V, "two_ligament_rotation", "multisine", {"element_stiffness": {"ligament": "CL_left", "factor": 1.5},
                                                  "mount_rotation": {"theta_z_rad": math.radians(3.0)}},
        [("element_stiffness", "ligament CL_left"), ("mount_rotation", None)])
    add(V, "outside_step", "multisine", {"step": {"t_s": 37.0, "M_Nm": 0.15}}, outside="Mx")
    # ---- platform
    add(P, "leg_gain", "multisine", {"leg_force_gain": {"leg": 4, "gain_error": 0.06}}, [("leg_force_gain", "leg 4")])
    add(P, "leg_offset", "ramp_hold", {"leg_force_offset": {"leg": 2, "offset_N": 8.0}}, [("leg_force_offset", "leg 2")])
    add(P, "leg_length", "multisine", {"leg_length_offset": {"leg": 5, "offset_m": 1e-3}}, [("leg_length_offset", "leg 5")])
    add(P, "crosstalk", "multisine", {"crosstalk": {"C": _xt(0, 2, 0.03)}}, [("crosstalk", "row Fx")])
    add(P, "mount_rotation", "steps", {"mount_rotation": {"theta_z_rad": math.radians(2.0)}}, [("mount_rotation", None)])
    add(P, "viscous", "multisine", {"viscous_friction": {"b_N_s_per_m": 400.0, "b_Nm_s_per_rad": 4.0}},
        [("viscous_friction", None)])
    add(P, "two_leg_gain_rotation", "multisine", {"leg_force_gain": {"leg": 4, "gain_error": 0.06},
                                                  "mount_rotation": {"theta_z_rad": math.radians(2.0)}},
        [("leg_force_gain", "leg 4"), ("mount_rotation", None)])
    add(P, "outside_wander", "multisine", {"wander": {"F_N": 3.0}}, outside="Fy")
    return L


def null_cases(n: int, seed0: int = 50_000) -> list[dict]:
    """n null records across kinds, styles and seeds (none of the corpus's)."""
    kinds = ("actuator", "vertebra", "platform")
    return [{"id": f"null-{kinds[i % 3]}-{STYLES[(i // 3) % 3]}-{seed0 + i}", "kind": kinds[i % 3], "class": "null",
             "style": STYLES[(i // 3) % 3], "effects": {}, "expect": [], "outside": None, "seed": seed0 + i}
            for i in range(n)]


def record(case: dict, seed: int, duration_s: float = 60.0) -> dict:
    return GENERATORS[case["kind"]](case["style"], case["effects"], case.get("seed", seed), duration_s)
