"""The simulated rig: a truth plant richer than any controller's model (issue 4).

Per actuator (valve + hose + muscle + spring, SI units inside):

* valve: set-point 0-10 V -> spool (second order, 95 Hz) -> ISO 6358 supply
  and exhaust edges with a leak-balance closed centre and a soft dead zone
  (:mod:`platform_ctrl.pneumatics`); supply pressure wandering in 6.1-7.0 bar;
* muscle: eq. 4.9 in absolute pressure with V(s) and the characteristic of
  :mod:`platform_ctrl.muscle` (F_m = -p dV/ds above the rubber threshold);
* switchable effects the thesis's controller model lacks (:class:`Effects`):
  higher-order valve dynamics (pilot lag and spool backlash), braid
  hysteresis (Dahl, in pressure and length), hose transport delay, warm/cold
  drift of the rubber, per-actuator parameter spread (seeded), sensor models
  (offset, noise, 16-bit A/D over 0-10 V, saturation, 1 ms sampling).

Mechanics: the uniaxial test bed of 4.5 (:class:`TestBed`, the plate held by
the stroke adjustment unit of finite stiffness, stroke adjustable) and the
whole platform (:class:`PlatformRig`: rigid body, legs along their lines, a
specimen between TCP and rack: a stiff shaft, a linear 6x6 spring or the
C5-C6 model).

The compiled kernels integrate with a fixed substep (0.1 ms, semi-implicit
Euler); the Python wrappers advance by one sample (1 ms) and return the
sampled sensors. Nothing in this module is visible to a controller except
the sensor values.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from numba import njit

from platform_ctrl import muscle as mu, params_path
from platform_ctrl import pneumatics as pn
from platform_ctrl.geometry import GRAVITY, load_platform
from platform_ctrl.kinetostatics import _legs
from platform_ctrl.signals import Measurement
from spinehil.core.spatial import so3_exp, so3_log
from spinehil.core.errors import InputError
from spinehil.core.paramfile import read_tables

DEFAULT_TRUTH = params_path("actuator_truth")

TRUTH_SCHEMA = {
    "muscle": {"A_minus20": "area", "A_0": "area", "A_plus20": "area",
               "p0_minus20": "pressure", "p0_0": "pressure", "p0_plus20": "pressure",
               "V_s0": "volume", "V_dead": "volume", "gamma": None},
    "spring": {"c": "stiffness", "s_p": "length"},
    "valve": {"C": "sonic_conductance", "b": None, "u_centre": "voltage", "u_span": "voltage",
              "overlap": None, "leak_fraction": None, "dead_zone": None, "f_spool": "frequency",
              "zeta_spool": None},
    "supply": {"p_min": "pressure", "p_max": "pressure", "period_min": "time", "period_max": "time"},
    "higher_order_valve": {"f_pilot": "frequency", "spool_play": None},
    "hysteresis": {"force_pressure": "force", "pressure_scale": "pressure",
                   "force_length": "force", "length_scale": "length"},
    "hose_delay": {"delay": "time"},
    "drift": {"T_cold": "temperature", "T_warm": "temperature", "tau": "time", "p0_per_K": None},
    "spread": {"area": None, "threshold": None, "valve_C": None, "u_centre": "voltage", "spring": None},
    "sensors": {"force_range": "force", "force_accuracy": "force", "pressure_range": "pressure",
                "pressure_accuracy": "pressure", "position_range": "length",
                "position_accuracy": "length", "adc_bits": None, "sample_time": "time"},
    "testbed": {"plate_mass": "mass", "frame_stiffness": "stiffness", "damping_ratio": None},
    "integration": {"substep": "time"},
}

EFFECT_NAMES = ("higher_order_valve", "hysteresis", "hose_delay", "drift", "spread", "sensors",
                "supply_variation")


@dataclass(frozen=True)
class Effects:
    """Which of the truth plant's extra effects are on (all by default)."""

    higher_order_valve: bool = True
    hysteresis: bool = True
    hose_delay: bool = True
    drift: bool = True
    spread: bool = True
    sensors: bool = True
    supply_variation: bool = True

    @classmethod
    def none(cls) -> "Effects":
        return cls(**{k: False for k in EFFECT_NAMES})

    @classmethod
    def parse(cls, text: str) -> "Effects":
        """'all', 'none', or a comma list like 'none,+hysteresis' / 'all,-drift'."""
        eff = cls()
        for tok in [t.strip() for t in text.split(",") if t.strip()]:
            if tok == "all":
                eff = cls()
            elif tok == "none":
                eff = cls.none()
            elif tok[0] in "+-" and tok[1:] in EFFECT_NAMES:
                eff = replace(eff, **{tok[1:]: tok[0] == "+"})
            else:
                raise InputError(f"effects: unknown item {tok!r}; expected all, none, "
                                 f"+NAME or -NAME with NAME in {', '.join(EFFECT_NAMES)}")
        return eff


def load_truth(path: str | Path = DEFAULT_TRUTH, overrides=None) -> dict:
    """The truth-plant parameter file in SI ({section: {key: value}})."""
    return read_tables(path, TRUTH_SCHEMA, overrides)


def nominal_muscle(t: dict) -> mu.MuscleParams:
    m, sp = t["muscle"], t["spring"]
    return mu.MuscleParams((m["A_minus20"], m["A_0"], m["A_plus20"]),
                           (m["p0_minus20"], m["p0_0"], m["p0_plus20"]),
                           m["V_s0"], m["V_dead"], sp["c"], sp["s_p"])


# indices into the per-actuator parameter vector (after the 10 muscle entries)
I_C, I_B, I_UC, I_US, I_OV, I_LEAK, I_DZ, I_W, I_Z, I_TPIL, I_PLAY = range(10, 21)
I_NDELAY, I_HP, I_DPH, I_HS, I_DSH, I_TC, I_TW, I_TAU, I_ALPHA, I_GAMMA = range(21, 31)
N_PAR = 31
# state: spool x, spool v, pilot y, backlash output, p_abs, z_p, z_s, T
X_SP, X_SV, X_PIL, X_PLAY, X_P, X_ZP, X_ZS, X_T = range(8)
N_STATE = 8
NBUF = 256


def actuator_vectors(t: dict, n: int, effects: Effects, seed: int, dt_sub: float) -> np.ndarray:
    """(n, N_PAR) parameter rows of n actuators, with the seeded spread if on."""
    rng = np.random.default_rng(seed)
    mp = nominal_muscle(t)
    v, sp = t["valve"], t["spread"]
    rows = np.zeros((n, N_PAR))
    for i in range(n):
        f = {k: 0.0 for k in ("area", "threshold", "valve_C", "u_centre", "spring")}
        if effects.spread:
            f = {k: float(rng.normal(0.0, sp[k])) for k in f}
        m_i = replace(mp, A_nodes=tuple(a * (1 + f["area"]) for a in mp.A_nodes),
                      p0_nodes=tuple(p * (1 + f["threshold"]) for p in mp.p0_nodes),
                      c_spring=mp.c_spring * (1 + f["spring"]))
        r = rows[i]
        r[:10] = m_i.vector()
        r[I_C] = v["C"] * (1 + f["valve_C"])
        r[I_B], r[I_UC], r[I_US] = v["b"], v["u_centre"] + f["u_centre"], v["u_span"]
        r[I_OV], r[I_LEAK], r[I_DZ] = v["overlap"], v["leak_fraction"], v["dead_zone"]
        r[I_W], r[I_Z] = 2 * math.pi * v["f_spool"], v["zeta_spool"]
        if effects.higher_order_valve:
            r[I_TPIL] = 1.0 / (2 * math.pi * t["higher_order_valve"]["f_pilot"])
            r[I_PLAY] = t["higher_order_valve"]["spool_play"]
        if effects.hose_delay:
            r[I_NDELAY] = round(t["hose_delay"]["delay"] / dt_sub)
        h = t["hysteresis"]
        if effects.hysteresis:
            r[I_HP], r[I_HS] = h["force_pressure"], h["force_length"]
        r[I_DPH], r[I_DSH] = h["pressure_scale"], h["length_scale"]
        d = t["drift"]
        r[I_TC], r[I_TW] = d["T_cold"], d["T_warm"]
        r[I_TAU] = d["tau"] if effects.drift else 0.0
        r[I_ALPHA] = d["p0_per_K"]
        r[I_GAMMA] = t["muscle"]["gamma"]
    if np.any(rows[:, I_NDELAY] >= NBUF):
        raise InputError(f"hose delay longer than {NBUF} substeps")
    return rows


# ------------------------------------------------------------------ compiled actuator substep

@njit(cache=True)
def _sign(x):
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


@njit(cache=True)
def actuator_substep(P, X, buf, k, u_V, s, s_dot, p_sup_abs, dt):
    """Advance one actuator by dt [s]; return its force Q [N] (push positive).

    P: parameter row, X: state row (updated), buf: its flow-delay ring buffer,
    k: the ring index; u_V: valve set-point [V]; s [m], s_dot [m/s]: stroke;
    p_sup_abs: supply pressure [Pa abs].
    """
    # valve: set-point -> (pilot lag) -> (backlash) -> second-order spool
    u = min(10.0, max(0.0, u_V))
    x_set = (u - P[I_UC]) / P[I_US]
    if P[I_TPIL] > 0.0:
        X[X_PIL] += dt * (x_set - X[X_PIL]) / P[I_TPIL]
        x_set = X[X_PIL]
    if P[I_PLAY] > 0.0:
        half = 0.5 * P[I_PLAY]
        if x_set - X[X_PLAY] > half:
            X[X_PLAY] = x_set - half
        elif X[X_PLAY] - x_set > half:
            X[X_PLAY] = x_set + half
        x_set = X[X_PLAY]
    w, z = P[I_W], P[I_Z]
    X[X_SV] += dt * (w * w * (x_set - X[X_SP]) - 2.0 * z * w * X[X_SV])
    X[X_SP] = min(1.0, max(-1.0, X[X_SP] + dt * X[X_SV]))
    # gas: warm-up drift, flow (through the hose delay), eq. 4.9
    if P[I_TAU] > 0.0:
        X[X_T] += dt * (P[I_TW] - X[X_T]) / P[I_TAU]
    T = X[X_T]
    p_abs = X[X_P]
    m_dot = pn.valve_mass_flow_k(X[X_SP], p_abs, p_sup_abs, P[I_C], P[I_B], P[I_DZ], P[I_OV],
                                 P[I_LEAK], pn.T_REF)
    nd = int(P[I_NDELAY])
    if nd > 0:
        buf[k % NBUF] = m_dot
        m_dot = buf[(k - nd) % NBUF]
    V = mu.volume_k(P, s)
    V_dot = -mu.area_k(P, s) * s_dot
    p_new = p_abs + dt * pn.pressure_rate(p_abs, m_dot, V, V_dot, T, P[I_GAMMA])
    p_new = min(max(p_new, 0.3 * pn.P_ATM), 12e5)
    # braid hysteresis (Dahl): states z in [-1, 1]
    dp = p_new - p_abs
    X[X_ZP] = min(1.0, max(-1.0, X[X_ZP] + dp / P[I_DPH] * (1.0 - X[X_ZP] * _sign(dp))))
    ds = s_dot * dt
    X[X_ZS] = min(1.0, max(-1.0, X[X_ZS] + ds / P[I_DSH] * (1.0 - X[X_ZS] * _sign(ds))))
    X[X_P] = p_new
    p_scale = 1.0 + P[I_ALPHA] * (T - P[I_TC])
    p_rel = p_new - pn.P_ATM
    Fm = mu.muscle_force_k(P, s, p_rel, p_scale)
    engaged = min(1.0, max(0.0, (Fm + 40.0) / 80.0))
    Fm = Fm - engaged * (P[I_HP] * X[X_ZP] - P[I_HS] * X[X_ZS])
    return mu.spring_force_k(P, s) - Fm


@njit(cache=True)
def advance_testbed(P, X, buf, k0, u_V, p_sup_abs, mech, dt, n):
    """n substeps of actuators on test beds; returns (Q (n_act,), k).

    mech (n_act, 5): s, s_dot, s_set [m], frame stiffness [N/m], plate mass [kg]
    (damping from column 5 [Ns/m]).
    """
    na = P.shape[0]
    Q = np.zeros(na)
    k = k0
    for _ in range(n):
        for i in range(na):
            s, sd = mech[i, 0], mech[i, 1]
            Q[i] = actuator_substep(P[i], X[i], buf[i], k, u_V[i], s, sd, p_sup_abs, dt)
            acc = (Q[i] - mech[i, 3] * (s - mech[i, 2]) - mech[i, 5] * sd) / mech[i, 4]
            mech[i, 1] = sd + dt * acc
            mech[i, 0] = s + dt * mech[i, 1]
        k += 1
    return Q, k


@njit(cache=True)
def _mv3(A, v):
    """A v for a 3x3 A (a loop: numba's @ calls BLAS, ~0.3 us each on this size)."""
    out = np.empty(3)
    for i in range(3):
        out[i] = A[i, 0] * v[0] + A[i, 1] * v[1] + A[i, 2] * v[2]
    return out


@njit(cache=True)
def _mm3(A, B):
    """A B for 3x3 A, B (A B^T: pass B.T, a view)."""
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]
    return out


@njit(cache=True)
def _solve3(A, b):
    """A^-1 b for a 3x3 A (Cramer's rule; the platform's inertia, well conditioned)."""
    c00 = A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1]
    c01 = A[1, 2] * A[2, 0] - A[1, 0] * A[2, 2]
    c02 = A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]
    det = A[0, 0] * c00 + A[0, 1] * c01 + A[0, 2] * c02
    out = np.empty(3)
    out[0] = (c00 * b[0] + (A[0, 2] * A[2, 1] - A[0, 1] * A[2, 2]) * b[1]
              + (A[0, 1] * A[1, 2] - A[0, 2] * A[1, 1]) * b[2]) / det
    out[1] = (c01 * b[0] + (A[0, 0] * A[2, 2] - A[0, 2] * A[2, 0]) * b[1]
              + (A[0, 2] * A[1, 0] - A[0, 0] * A[1, 2]) * b[2]) / det
    out[2] = (c02 * b[0] + (A[0, 1] * A[2, 0] - A[0, 0] * A[2, 1]) * b[1]
              + (A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]) * b[2]) / det
    return out


@njit(cache=True)
def platform_rates(R, p_EE, v_c, om, a, b, h_EE, com_P):
    """Leg lengths, unit vectors, joint points and stroke rates of the platform state."""
    B, rho, uvec = _legs(R, p_EE, a, b, h_EE)
    c = p_EE + _mv3(R, com_P - np.array([0.0, 0.0, h_EE]))
    rate = np.empty(6)
    for i in range(6):
        r0, r1, r2 = B[i, 0] - c[0], B[i, 1] - c[1], B[i, 2] - c[2]
        rate[i] = (uvec[i, 0] * (v_c[0] + om[1] * r2 - om[2] * r1)
                   + uvec[i, 1] * (v_c[1] + om[2] * r0 - om[0] * r2)
                   + uvec[i, 2] * (v_c[2] + om[0] * r1 - om[1] * r0))
    return rho, uvec, B, c, rate


@njit(cache=True)
def platform_wrench_accel(R, p_EE, v_c, om, Q, w_spec, a, b, h_EE, com_P, mass, I_P, g_z):
    """COM and angular acceleration (K0) of the platform under leg forces Q [N] and
    a specimen wrench w_spec at the TCP (K0 axes) (Newton-Euler about the COM)."""
    B, rho, uvec = _legs(R, p_EE, a, b, h_EE)
    c = p_EE + _mv3(R, com_P - np.array([0.0, 0.0, h_EE]))
    return _wrench_accel(R, p_EE, om, Q, w_spec, B, uvec, c, mass, I_P, g_z)


@njit(cache=True)
def _wrench_accel(R, p_EE, om, Q, w_spec, B, uvec, c, mass, I_P, g_z):
    """:func:`platform_wrench_accel` given the joints B, leg unit vectors and COM c of the pose."""
    F = np.zeros(3)
    M = np.zeros(3)
    for i in range(6):
        f0, f1, f2 = Q[i] * uvec[i, 0], Q[i] * uvec[i, 1], Q[i] * uvec[i, 2]
        F[0] += f0
        F[1] += f1
        F[2] += f2
        r0, r1, r2 = B[i, 0] - c[0], B[i, 1] - c[1], B[i, 2] - c[2]
        M[0] += r1 * f2 - r2 * f1
        M[1] += r2 * f0 - r0 * f2
        M[2] += r0 * f1 - r1 * f0
    r0, r1, r2 = p_EE[0] - c[0], p_EE[1] - c[1], p_EE[2] - c[2]
    f0, f1, f2 = w_spec[0], w_spec[1], w_spec[2]
    F[0] += f0
    F[1] += f1
    F[2] += f2 + mass * g_z
    M[0] += w_spec[3] + r1 * f2 - r2 * f1
    M[1] += w_spec[4] + r2 * f0 - r0 * f2
    M[2] += w_spec[5] + r0 * f1 - r1 * f0
    Iw = _mm3(_mm3(R, I_P), R.T)
    h = _mv3(Iw, om)
    M[0] -= om[1] * h[2] - om[2] * h[1]
    M[1] -= om[2] * h[0] - om[0] * h[2]
    M[2] -= om[0] * h[1] - om[1] * h[0]
    return F / mass, _solve3(Iw, M)


@njit(cache=True)
def advance_platform(P, X, buf, k0, u_V, p_sup_abs, st, geo, spec, dt, n):
    """n substeps of the platform with its six actuators and a linear specimen.

    st: state [p_EE (3), R (9, row-major), v_c (3), omega (3)] (updated);
    geo: (a (18), b (18), h_EE, com_P (3), mass, I_P (9), rho_op, g_z);
    spec: [p_ref (3), R_ref (9), w_ref (6), K (36), D (36)]: the specimen wrench
    on the platform w = w_ref - K [p - p_ref; log(R R_ref^T)] - D [v_EE; omega].
    Returns (Q (6,), k).
    """
    a = geo[0:18].reshape(6, 3)
    b = geo[18:36].reshape(6, 3)
    h_EE = geo[36]
    com_P = geo[37:40]
    mass = geo[40]
    I_P = geo[41:50].reshape(3, 3)
    rho_op, g_z = geo[50], geo[51]
    p_ref = spec[0:3]
    R_ref = spec[3:12].reshape(3, 3)
    w_ref = spec[12:18]
    K = spec[18:54].reshape(6, 6)
    D = spec[54:90].reshape(6, 6)
    Q = np.zeros(6)
    k = k0
    x = np.zeros(6)
    tw = np.zeros(6)
    for _ in range(n):
        p_EE = st[0:3].copy()
        R = st[3:12].reshape(3, 3).copy()
        v_c = st[12:15].copy()
        om = st[15:18].copy()
        rho, uvec, B, c, rate = platform_rates(R, p_EE, v_c, om, a, b, h_EE, com_P)
        for i in range(6):
            Q[i] = actuator_substep(P[i], X[i], buf[i], k, u_V[i], rho[i] - rho_op, rate[i],
                                    p_sup_abs, dt)
        r0, r1, r2 = p_EE[0] - c[0], p_EE[1] - c[1], p_EE[2] - c[2]
        x[:3] = p_EE - p_ref
        x[3:] = so3_log(_mm3(R, R_ref.T))
        tw[0] = v_c[0] + om[1] * r2 - om[2] * r1
        tw[1] = v_c[1] + om[2] * r0 - om[0] * r2
        tw[2] = v_c[2] + om[0] * r1 - om[1] * r0
        tw[3:] = om
        w_spec = w_ref.copy()
        for i in range(6):
            for j in range(6):
                w_spec[i] -= K[i, j] * x[j] + D[i, j] * tw[j]
        acc, alpha = _wrench_accel(R, p_EE, om, Q, w_spec, B, uvec, c, mass, I_P, g_z)
        v_c = v_c + dt * acc
        om = om + dt * alpha
        Rn = _mm3(so3_exp(om * dt), R)
        c_new = c + dt * v_c
        p_new = c_new - _mv3(Rn, com_P - np.array([0.0, 0.0, h_EE]))
        st[0:3] = p_new
        st[3:12] = Rn.ravel()
        st[12:15] = v_c
        st[15:18] = om
        k += 1
    return Q, k


# ------------------------------------------------------------------ sensors and supply

@njit(cache=True)
def _adc(Q, p_rel, s, offsets, noise, sd, ranges, lsb):
    """The channels (Q, p, s) of each actuator through offset, noise (``noise`` standard normal,
    scaled by ``sd``), saturation at ``ranges`` and the A/D's ``lsb``: (Q, p, s, saturated (n, 3))."""
    n = Q.shape[0]
    y = np.empty((3, n))
    sat = np.zeros((n, 3), np.bool_)
    for i in range(n):
        true = (Q[i], p_rel[i], s[i])
        for j in range(3):
            lo, hi = ranges[j, 0], ranges[j, 1]
            v = true[j] + offsets[i, j] + noise[i, j] * sd[j]
            sat[i, j] = v <= lo or v >= hi
            v = min(max(v, lo), hi)
            y[j, i] = lo + np.round((v - lo) / lsb[j]) * lsb[j]
    return y[0], y[1], y[2], sat

@dataclass
class SensorModel:
    """Force, pressure and position channels: offset, gain, noise, 16-bit A/D over
    0-10 V, saturation at the range ends (section 3.6, 4.5). Vectorised over actuators."""

    n: int
    t: dict
    on: bool
    rng: np.random.Generator
    offsets: np.ndarray = field(init=False)

    def __post_init__(self):
        s = self.t["sensors"]
        acc = np.array([s["force_accuracy"], s["pressure_accuracy"], s["position_accuracy"]])
        self.acc = acc
        self.ranges = np.array([[-s["force_range"], s["force_range"]],
                                [0.0, s["pressure_range"]],
                                [-0.5 * s["position_range"], 0.5 * s["position_range"]]])
        self.lsb = (self.ranges[:, 1] - self.ranges[:, 0]) / (2 ** int(s["adc_bits"]) - 1)
        self.offsets = self.rng.uniform(-0.5, 0.5, (self.n, 3)) * acc if self.on else np.zeros((self.n, 3))

    def sample(self, Q: np.ndarray, p_rel: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, ...]:
        """Measured (Q [N], p [Pa], s [m]) and a saturation flag per channel (n, 3)."""
        if not self.on:
            return Q.copy(), p_rel.copy(), s.copy(), np.zeros((self.n, 3), bool)
        return _adc(Q, p_rel, s, self.offsets, self.rng.normal(0.0, 1.0, (self.n, 3)), self.acc / 5.0,
                    self.ranges, self.lsb)


class Supply:
    """Supply pressure [Pa abs] wandering between p_min and p_max (thesis 4.5): a sum of
    three seeded sines with periods between period_min and period_max."""

    def __init__(self, t: dict, on: bool, rng: np.random.Generator):
        s = t["supply"]
        self.mid = 0.5 * (s["p_min"] + s["p_max"]) + pn.P_ATM
        self.amp = 0.5 * (s["p_max"] - s["p_min"]) / 3.0 if on else 0.0
        self.w = 2 * math.pi / rng.uniform(s["period_min"], s["period_max"], 3)
        self.ph = rng.uniform(0, 2 * math.pi, 3)
        self._terms = list(zip(self.w.tolist(), self.ph.tolist()))

    def __call__(self, t: float) -> float:
        return self.mid + self.amp * sum(math.sin(w * t + ph) for w, ph in self._terms)


@njit(cache=True)
def _valve_input(u):
    """Valve set-points [V] clipped to 0..10 V, a non-finite one at the valve's 5 V mid position."""
    out = np.empty(u.shape[0])
    for i in range(u.shape[0]):
        out[i] = min(max(u[i], 0.0), 10.0) if math.isfinite(u[i]) else 5.0
    return out


# ------------------------------------------------------------------ thin stateful wrappers

class _ActuatorBank:
    def __init__(self, n: int, truth: dict | None, effects: Effects, seed: int):
        self.t = load_truth() if truth is None else truth
        self.effects = effects
        self.dt_sub = self.t["integration"]["substep"]
        self.dt = self.t["sensors"]["sample_time"]
        self.n_sub = int(round(self.dt / self.dt_sub))
        rng = np.random.default_rng(seed)
        self.P = actuator_vectors(self.t, n, effects, int(rng.integers(2 ** 31)), self.dt_sub)
        self.X = np.zeros((n, N_STATE))
        self.X[:, X_P] = pn.P_ATM
        self.X[:, X_T] = self.t["drift"]["T_cold"]
        self.buf = np.zeros((n, NBUF))
        self.k = NBUF
        self.time = 0.0
        self.sensors = SensorModel(n, self.t, effects.sensors, np.random.default_rng(rng.integers(2 ** 31)))
        self.supply = Supply(self.t, effects.supply_variation, np.random.default_rng(rng.integers(2 ** 31)))
        self.Q = np.zeros(n)
        self.u_last = np.full(n, 5.0)

    def _check_u(self, u_V) -> np.ndarray:
        u = np.asarray(u_V, dtype=float).reshape(-1)
        if u.shape != self.Q.shape:
            raise InputError(f"valve command: expected {self.Q.size} voltages, got {u.size}")
        # a NaN command is a broken controller: the valve's own fail-safe is its
        # mid position (Festo MPYE operating instructions), 5 V.
        return _valve_input(u)

    def set_pressure(self, p_rel: np.ndarray) -> None:
        """Start from a given relative muscle pressure [Pa] (a pre-inflated muscle)."""
        self.X[:, X_P] = np.asarray(p_rel, float) + pn.P_ATM

    @property
    def p_rel(self) -> np.ndarray:
        return self.X[:, X_P] - pn.P_ATM


class TestBed(_ActuatorBank):
    """n actuators, each on its own uniaxial test stand (thesis 4.5), stroke s_set [m]."""

    __test__ = False   # not a pytest class

    def __init__(self, n: int = 1, s_set: float = 0.0, truth: dict | None = None,
                 effects: Effects = Effects(), seed: int = 0):
        super().__init__(n, truth, effects, seed)
        tb = self.t["testbed"]
        k, m = tb["frame_stiffness"], tb["plate_mass"]
        self.mech = np.zeros((n, 6))
        self.mech[:, 0] = self.mech[:, 2] = s_set
        self.mech[:, 3], self.mech[:, 4] = k, m
        self.mech[:, 5] = 2 * tb["damping_ratio"] * math.sqrt(k * m)

    def set_stroke(self, s_set: float | np.ndarray) -> None:
        """Turn the stroke adjustment unit [m] (the plate settles there, force-free)."""
        self.mech[:, 2] = s_set
        self.mech[:, 0] = s_set
        self.mech[:, 1] = 0.0

    @property
    def stroke(self) -> np.ndarray:
        return self.mech[:, 0].copy()

    def step(self, u_V) -> Measurement:
        """Hold the valve set-points u_V [V] for one sample (1 ms); return the sensors."""
        u = self._check_u(u_V)
        self.Q, self.k = advance_testbed(self.P, self.X, self.buf, self.k, u, self.supply(self.time),
                                         self.mech, self.dt_sub, self.n_sub)
        self.time += self.dt
        self.u_last = u
        return self.measure()

    def measure(self) -> Measurement:
        """The sensors now (no time passes)."""
        Q, p, s, sat = self.sensors.sample(self.Q, self.p_rel, self.mech[:, 0])
        return Measurement(Q=Q, p=p, s=s, saturated=sat, t=self.time)

    def truth(self) -> dict:
        return {"Q": self.Q.copy(), "p": self.p_rel.copy(), "s": self.mech[:, 0].copy(),
                "T": self.X[:, X_T].copy()}


# ------------------------------------------------------------------ the platform rig

@dataclass
class LinearSpecimen:
    """A specimen between TCP and rack that acts as a linear 6x6 spring-damper about a
    reference TCP pose: w = w_ref - K [dp; dtheta] - D [v; omega] (K0 axes, at the TCP).

    K [N/m, N/rad, Nm/m, Nm/rad], D likewise per m/s, rad/s. ``update`` may
    change w_ref each sample, and K with it (a nonlinear specimen linearised on the fly).
    """

    K: np.ndarray
    D: np.ndarray
    name: str = "spring"

    def update(self, R: np.ndarray, p: np.ndarray, twist: np.ndarray) -> np.ndarray | None:
        return None


def rigid_shaft(k_trans: float = 5e6, k_rot: float = 5e3, zeta: float = 0.02, geometry=None) -> LinearSpecimen:
    """The thesis's chapter-5 junction: the platform fixed to the rack by a shaft.

    A stiff but finite shaft and rack (steel shaft, clamps and rack in series;
    the thesis gives no figure, docs/actuator_notes.md): ``k_trans`` [N/m] in
    translation, ``k_rot`` [Nm/rad] in rotation, damped at ``zeta`` of critical
    against the platform's mass and inertia (``geometry``, default the
    parameter file's: :attr:`~platform_ctrl.geometry.PlatformGeometry.mass_diag`).
    """
    m = (load_platform() if geometry is None else geometry).mass_diag
    k = np.array([k_trans] * 3 + [k_rot] * 3)
    return LinearSpecimen(np.diag(k), np.diag(2 * zeta * np.sqrt(k * m)), "shaft")


class C5C6Specimen(LinearSpecimen):
    """The C5-C6 model as the specimen: C5 rides on the TCP, C6 sits on the rack.

    Each sample the model's wrench at the measured TCP displacement from the
    clamp pose is the affine term, and K, its tangent by central differences,
    carries it across the substeps. K is taken at the clamp pose and again
    wherever the pose has moved more than :attr:`RETANGENT` from where it was last
    taken: a tangent at a contact's onset (a set whose facets just touch at the
    unloaded pose) is half the stiffness the platform meets once in contact, and
    with that one the platform bounced (docs/actuator_notes.md). D: ``zeta_D``
    of critical against the platform's mass and inertia (``geometry``, default
    the parameter file's) with the clamp pose's K, for the jig's structural damping.
    """

    RETANGENT = np.array([1e-5] * 3 + [5e-4] * 3)     # [m x3, rad x3]

    def __init__(self, segment, R_ref: np.ndarray, p_ref: np.ndarray, zeta_D: float = 0.05, geometry=None):
        from vertebra_model.statics import solve_equilibrium
        self.seg = segment
        eq = solve_equilibrium(segment, segment.load(np.zeros(3), np.zeros(3)))   # the unloaded pose
        self.R56, self.p56 = segment.pose_from_q(eq.q)
        self.R_ref, self.p_ref = R_ref, p_ref
        self.x_K = np.zeros(6)
        K = self._tangent(self.x_K)
        # zeta_D of critical against the platform's mass and inertia (the jig's structural damping)
        D = 2 * zeta_D * np.sqrt(np.abs(np.diag(K)) * (load_platform() if geometry is None else geometry).mass_diag)
        super().__init__(K, np.diag(D), "c5c6")

    def _w(self, x: np.ndarray) -> np.ndarray:
        R = so3_exp(np.ascontiguousarray(x[3:])) @ self.R56
        return self.seg.wrench(R, self.p56 + x[:3])

    def _tangent(self, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
        """-dW/dx at TCP displacement x [m, rad], symmetrised [N/m, N/rad, Nm/m, Nm/rad]."""
        K = np.zeros((6, 6))
        for j in range(6):
            d = np.zeros(6)
            d[j] = h
            K[:, j] = -(self._w(x + d) - self._w(x - d)) / (2 * h)
        return 0.5 * (K + K.T)

    def update(self, R, p, twist):
        x = np.concatenate([p - self.p_ref, so3_log(np.ascontiguousarray(R @ self.R_ref.T))])
        if np.any(np.abs(x - self.x_K) > self.RETANGENT):
            self.x_K = x
            self.K = self._tangent(x)
        return self._w(x) + self.K @ x


class PlatformRig(_ActuatorBank):
    """The Hexaspine platform with six actuators and a specimen between TCP and rack.

    The platform (rigid body, mass and inertia of the geometry file, gravity)
    starts at the neutral TCP pose with every leg at its operating point
    (s = 0) and the muscles at the pressure that makes each leg force zero
    (``carry_weight``: the leg forces that hold the platform's weight).
    """

    def __init__(self, geometry=None, specimen: LinearSpecimen | None = None, truth: dict | None = None,
                 effects: Effects = Effects(), seed: int = 0, carry_weight: bool = False):
        super().__init__(6, truth, effects, seed)
        g = load_platform() if geometry is None else geometry
        self.g = g
        self.specimen = rigid_shaft(geometry=g) if specimen is None else specimen
        self.rho_op = g.rho_mid
        R0, p0 = np.eye(3), g.p_EE0
        self.R_ref, self.p_ref = R0, p0
        self.geo = np.concatenate([g.a.ravel(), g.b.ravel(), [g.h_EE], g.com_P, [g.mass],
                                   g.inertia.ravel(), [self.rho_op, -GRAVITY]])
        self.st = np.concatenate([p0, R0.ravel(), np.zeros(6)])
        self._hold_table = None
        self.spec = np.concatenate([p0, R0.ravel(), np.zeros(6), self.specimen.K.ravel(),
                                    self.specimen.D.ravel()])
        Q0 = np.zeros(6)
        if carry_weight:     # the legs start carrying the platform (nothing else holds it)
            from platform_ctrl.kinetostatics import leg_forces
            Q0 = leg_forces(g, R0, p0, g.weight_wrench(R0, p0))
        for i in range(6):
            m = self.P[i]
            self.X[i, X_P] = pn.P_ATM + (mu.spring_force_k(m, 0.0) - Q0[i]) / mu.area_k(m, 0.0) + mu.threshold_k(m, 0.0)

    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self.st[3:12].reshape(3, 3).copy(), self.st[0:3].copy()

    def hold_voltages(self) -> np.ndarray:
        """The valve voltages whose leak balance holds the present pressures [V] (what a
        rig driver sends before a controller takes over, and when commands stop)."""
        if self._hold_table is None:
            p_sup = self.supply(0.0)
            ug = np.linspace(0.0, 10.0, 201)
            tab = np.empty((6, len(ug)))
            for i in range(6):
                P = self.P[i]
                v = pn.ValveParams(C=P[I_C], b=P[I_B], u_centre_V=P[I_UC], u_span_V=P[I_US], overlap=P[I_OV],
                                   leak_fraction=P[I_LEAK], dead_zone=P[I_DZ])
                tab[i] = [pn.steady_pressure(u, p_sup, v) for u in ug]
            self._hold_table = (ug, np.maximum.accumulate(tab, axis=1))
        ug, tab = self._hold_table
        return np.array([np.interp(self.X[i, X_P], tab[i], ug) for i in range(6)])

    def strokes(self) -> np.ndarray:
        R, p = self.pose()
        return _legs(R, p, self.g.a, self.g.b, self.g.h_EE)[1] - self.rho_op

    def step(self, u_V) -> Measurement:
        """Hold the six valve set-points [V] for one sample (1 ms); return the 18 sensors."""
        u = self._check_u(u_V)
        R, p = self.pose()
        w = self.specimen.update(R, p, self.st[12:18])
        if w is not None:
            self.spec[12:18] = w
            self.spec[18:54] = self.specimen.K.ravel()      # the tangent it was linearised with
        self.Q, self.k = advance_platform(self.P, self.X, self.buf, self.k, u, self.supply(self.time),
                                          self.st, self.geo, self.spec, self.dt_sub, self.n_sub)
        self.time += self.dt
        self.u_last = u
        return self.measure()

    def measure(self) -> Measurement:
        """The 18 sensors now (no time passes)."""
        Q, p, s, sat = self.sensors.sample(self.Q, self.p_rel, self.strokes())
        return Measurement(Q=Q, p=p, s=s, saturated=sat, t=self.time)

    def truth(self) -> dict:
        R, p = self.pose()
        return {"Q": self.Q.copy(), "p": self.p_rel.copy(), "s": self.strokes(), "R": R, "p_EE": p,
                "T": self.X[:, X_T].copy()}
