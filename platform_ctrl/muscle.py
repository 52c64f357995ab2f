"""The actuator's quasi-static characteristic: fluidic muscle + pre-stressed coil spring.

Pure functions in SI units. Stroke s [m] is measured from the operating point
(rho = 645.5 mm on the platform), positive when the actuator lengthens; p [Pa]
is the relative muscle pressure; forces are positive when pushing (thesis
4.3.1).

The muscle model (chosen where the thesis gives only measurements; the
reasons in docs/actuator_notes.md, "The muscle characteristic"): the force
is affine in pressure above a threshold,

    F_m(s, p) = A(s) (p - p0(s)),  limited below at -F_b       [N]

with A(s) = -dV/ds the effective area (so the pressure part is exactly eq.
4.24, F_m = -p dV/ds) and p0(s) the pressure the rubber's elasticity absorbs
(F_el = A p0: the pressure-independent part of the virtual work, F_m ds =
p dV - dE_el). Below p0 the muscle is slack (buckles at a fixed length, as
the thesis observed at high contraction and low pressure, 4.3.1): the tube
carries a little compression (Table 4.2's first point, 1.2 bar, has the
muscle pushing 28 N), up to its buckling load F_b = 40 N, where it folds; a
softplus of width 3 N keeps the limit C1. A(s) and p0(s) are quadratics in s,
given by their values at s = -20, 0, +20 mm.

The spring, eq. 4.26: F_s = -c (s_p + s); the actuator, eq. 4.27:
Q = F_s - F_m.

:func:`calibrate_to_thesis` fits A and p0 to the thesis's sources at once
(Table 4.2, the operating point of 3.6, the envelope eq. 3.5 at a fitted full
pressure); :func:`calibration_report` gives the mismatch to every source,
including the DMSP-20 force map of Martens and Boblan (Actuators 2017, appendix A1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

S_NODES_M = (-0.02, 0.0, 0.02)   # where A and p0 are given
BUCKLE_FORCE_N = 40.0            # compression the tube carries before it folds (docs/actuator_notes.md)
BUCKLE_WIDTH_N = 3.0             # softplus width of the fold
RHO_OPERATING_M = 0.6455         # actuator length at s = 0 (thesis 3.3/3.6)
MUSCLE_NOMINAL_LENGTH_M = 0.25   # MAS-20, 250 mm tube (thesis 3.6)
CONTRACTION_AT_S0 = 0.02         # 20 mm contraction at the operating point (3.6)


def quadratic_through(nodes: tuple[float, float, float], values) -> np.ndarray:
    """Coefficients (c0, c1, c2) of c0 + c1 s + c2 s^2 through three (s, value) nodes."""
    V = np.array([[1.0, s, s * s] for s in nodes])
    return np.linalg.solve(V, np.asarray(values, dtype=float))


@dataclass(frozen=True)
class MuscleParams:
    """One actuator's characteristic in SI units (see the module docstring)."""

    A_nodes: tuple[float, float, float]     # effective area at s = -20, 0, 20 mm [m^2]
    p0_nodes: tuple[float, float, float]    # threshold pressure at the same strokes [Pa]
    V_s0: float                             # muscle volume at s = 0 [m^3]
    V_dead: float                           # hose and fitting volume [m^3]
    c_spring: float                         # spring stiffness [N/m]
    s_p: float                              # spring pre-stress stroke (negative) [m], eq. 4.26

    @property
    def A_coef(self) -> np.ndarray:
        return quadratic_through(S_NODES_M, self.A_nodes)

    @property
    def p0_coef(self) -> np.ndarray:
        return quadratic_through(S_NODES_M, self.p0_nodes)

    def vector(self) -> np.ndarray:
        """Packed for the compiled kernels: A coef (3), p0 coef (3), V_s0, V_dead, c, s_p."""
        return np.concatenate([self.A_coef, self.p0_coef, [self.V_s0, self.V_dead, self.c_spring, self.s_p]])


# ------------------------------------------------------------------ compiled scalar kernels

@njit(cache=True)
def _poly2(c0, c1, c2, s):
    return c0 + s * (c1 + s * c2)


@njit(cache=True)
def softplus(x, w):
    """w log(1 + exp(x / w)), overflow-safe."""
    z = x / w
    if z > 30.0:
        return x
    if z < -30.0:
        return w * math.exp(z)
    return w * math.log1p(math.exp(z))


@njit(cache=True)
def area_k(m, s):
    """Effective area A(s) = -dV/ds [m^2] (eq. 4.24)."""
    return _poly2(m[0], m[1], m[2], s)


@njit(cache=True)
def threshold_k(m, s):
    """Threshold pressure p0(s) [Pa]."""
    return _poly2(m[3], m[4], m[5], s)


@njit(cache=True)
def volume_k(m, s):
    """Air volume V(s) [m^3] = V(0) + V_dead - integral_0^s A (dV/ds = -A, eq. 4.25)."""
    return m[6] + m[7] - (m[0] * s + m[1] * s * s / 2.0 + m[2] * s * s * s / 3.0)


@njit(cache=True)
def muscle_force_k(m, s, p, p0_scale):
    """F_m [N] at stroke s [m], relative pressure p [Pa]; p0_scale multiplies p0 (drift)."""
    lin = area_k(m, s) * (p - p0_scale * threshold_k(m, s))
    return softplus(lin + BUCKLE_FORCE_N, BUCKLE_WIDTH_N) - BUCKLE_FORCE_N


@njit(cache=True)
def spring_force_k(m, s):
    """Eq. 4.26: F_s = -c (s_p + s) [N]."""
    return -m[8] * (m[9] + s)


@njit(cache=True)
def actuator_force_k(m, s, p, p0_scale):
    """Eq. 4.27: Q = F_s - F_m [N], push positive."""
    return spring_force_k(m, s) - muscle_force_k(m, s, p, p0_scale)


# ------------------------------------------------------------------ public numpy wrappers

def effective_area(mp: MuscleParams, s) -> np.ndarray:
    """A(s) = -dV/ds [m^2] at stroke s [m] (eq. 4.24)."""
    c = mp.A_coef
    s = np.asarray(s, float)
    return c[0] + s * (c[1] + s * c[2])


def threshold_pressure(mp: MuscleParams, s) -> np.ndarray:
    """p0(s) [Pa]: the pressure below which the muscle is slack."""
    c = mp.p0_coef
    s = np.asarray(s, float)
    return c[0] + s * (c[1] + s * c[2])


def volume(mp: MuscleParams, s) -> np.ndarray:
    """V(s) [m^3] of muscle and dead volume (integral of eq. 4.24's dV/ds)."""
    c = mp.A_coef
    s = np.asarray(s, float)
    return mp.V_s0 + mp.V_dead - (c[0] * s + c[1] * s ** 2 / 2 + c[2] * s ** 3 / 3)


def muscle_force(mp: MuscleParams, s, p) -> np.ndarray:
    """F_m [N] at stroke s [m] and relative pressure p [Pa] (folds at -F_b)."""
    lin = effective_area(mp, s) * (np.asarray(p, float) - threshold_pressure(mp, s))
    return BUCKLE_WIDTH_N * np.logaddexp(0.0, (lin + BUCKLE_FORCE_N) / BUCKLE_WIDTH_N) - BUCKLE_FORCE_N


def spring_force(mp: MuscleParams, s) -> np.ndarray:
    """Eq. 4.26: F_s = -c (s_p + s) [N]."""
    return -mp.c_spring * (mp.s_p + np.asarray(s, float))


def actuator_force(mp: MuscleParams, s, p) -> np.ndarray:
    """Eq. 4.27: Q(s, p) = F_s - F_m [N], push positive."""
    return spring_force(mp, s) - muscle_force(mp, s, p)


def pressure_for_force(mp: MuscleParams, s: float, Q: float) -> float:
    """Inverse of eq. 4.27 at fixed stroke [Pa] (the truth characteristic; >= 0).

    Forces the muscle cannot reach (folded tube) give the pressure at the fold.
    """
    Fm = max(float(spring_force(mp, s)) - Q, -0.5 * BUCKLE_FORCE_N)
    lo, hi = -1e5, 2e6
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if float(muscle_force(mp, s, mid)) < Fm:
            lo = mid
        else:
            hi = mid
    return max(0.0, 0.5 * (lo + hi))


def fold_pressure(mp: MuscleParams, s) -> np.ndarray:
    """Pressure [Pa] below which the tube folds at a fixed stroke (F_m = -F_b)."""
    return threshold_pressure(mp, s) - BUCKLE_FORCE_N / effective_area(mp, s)


# ------------------------------------------------------------------ calibration to the thesis

def _eq_3_4(rho_m):
    return -7e3 * rho_m + 4768.5


def _eq_3_5(rho_m):
    r = rho_m * 1e3
    return -0.304 * r ** 2 + 361.3 * r - 107095.7


# DMSP-20-300 force map (Martens and Boblan, Actuators 2017, appendix A1): contraction -> force [N] at 6 bar.
DMSP20_6BAR = ((0.013, 1460.0), (0.06, 1004.0), (0.11, 715.0), (0.167, 444.0))


def calibrate_to_thesis(table_s_m, table_p_Pa, table_Q_N, c_spring=7e3, F_op=251.0, p_op=2.5e5):
    """Fit A(s), p0(s) and the envelope's full pressure to the thesis's sources.

    Least squares over (weights are the tolerances):
      * Table 4.2 (measured Q over p at s = -8 mm), 1 N;
      * the operating point of 3.6: F_m(0, 2.5 bar) = 251 N, 1 N;
      * the pull envelope eq. 3.5, Q(s, p_full) for s = -20..20 mm, 40 N;
    with the spring of eq. 3.4 (c = 7 N/mm, 251 N at s = 0, which fixes s_p)
    and p0 >= 0.1 bar at the stroke ends. Returns (A_nodes [m^2],
    p0_nodes [Pa], p_full [Pa], s_p [m]).
    """
    from scipy.optimize import least_squares

    s_p = -F_op / c_spring
    s_tab, p_tab, Q_tab = (np.asarray(x, float) for x in (table_s_m, table_p_Pa, table_Q_N))
    s_env = np.linspace(-0.02, 0.02, 21)

    def unpack(y):
        return (np.array(y[0:3]) * 1e-5, np.array(y[3:6]) * 1e5, y[6] * 1e5)

    def model(A_n, p0_n, s, p):
        a = quadratic_through(S_NODES_M, A_n)
        b = quadratic_through(S_NODES_M, p0_n)
        A = a[0] + s * (a[1] + s * a[2])
        p0 = b[0] + s * (b[1] + s * b[2])
        return -c_spring * (s_p + s) - A * (p - p0)

    def res(y):
        A_n, p0_n, p_full = unpack(y)
        r1 = model(A_n, p0_n, s_tab, p_tab) - Q_tab
        Fs0 = -c_spring * s_p
        r2 = [Fs0 - model(A_n, p0_n, 0.0, p_op) - F_op]
        r3 = (model(A_n, p0_n, s_env, p_full) - _eq_3_5(RHO_OPERATING_M + s_env)) / 40.0
        r4 = [10.0 * min(0.0, (p0_n[0] - 1e4) / 1e5), 10.0 * min(0.0, (p0_n[2] - 1e4) / 1e5)]
        return np.concatenate([r1, r2, r3, r4])

    y0 = [120.0, 190.0, 300.0, 1.7, 1.2, 0.8, 5.5]
    sol = least_squares(res, y0, bounds=([0, 0, 0, 0, 0, 0, 4.0], [1e3] * 6 + [7.0]))
    A_n, p0_n, p_full = unpack(sol.x)
    return tuple(A_n), tuple(p0_n), float(p_full), float(s_p)


def calibration_report(mp: MuscleParams, p_full: float, table_s_m, table_p_Pa, table_Q_N) -> dict:
    """Mismatch of the characteristic against each source [N unless stated]."""
    s_tab, p_tab, Q_tab = (np.asarray(x, float) for x in (table_s_m, table_p_Pa, table_Q_N))
    e_tab = actuator_force(mp, s_tab, p_tab) - Q_tab
    s_env = np.linspace(-0.02, 0.02, 21)
    e_env = actuator_force(mp, s_env, p_full) - _eq_3_5(RHO_OPERATING_M + s_env)
    e_push = spring_force(mp, s_env) - _eq_3_4(RHO_OPERATING_M + s_env)
    dmsp = []
    for kappa, F_ref in DMSP20_6BAR:
        s = CONTRACTION_AT_S0 - kappa * MUSCLE_NOMINAL_LENGTH_M
        if -0.0225 <= s <= 0.0225:
            F = float(muscle_force(mp, s, 6e5))
            dmsp.append({"contraction": kappa, "s_mm": s * 1e3, "model_N": F, "dmsp20_N": F_ref,
                         "ratio": F / F_ref})
    return {
        "table_4_2_max_N": float(np.abs(e_tab).max()),
        "table_4_2_rms_N": float(np.sqrt(np.mean(e_tab ** 2))),
        "operating_point_N": float(muscle_force(mp, 0.0, 2.5e5) - 251.0),
        "eq_3_5_envelope_max_N": float(np.abs(e_env).max()),
        "eq_3_4_push_max_N": float(np.abs(e_push).max()),
        "full_pressure_bar": p_full / 1e5,
        "dmsp20_6bar": dmsp,
        "area_N_per_bar": [a * 1e5 for a in mp.A_nodes],
        "threshold_bar": [p / 1e5 for p in mp.p0_nodes],
        "volume_cm3": [float(volume(mp, s)) * 1e6 for s in S_NODES_M],
    }
