"""Compiled hot path of the improved controller (the 1 kHz loop of six legs).

The relations of :class:`platform_ctrl.actuator_model.ActuatorModel` (its
compiled kernels for eq. 4.38 and eq. 4.36; V(s) and f2 of eq. 4.21 by
Horner), on arrays stacked over the actuators so that one call serves all six
legs; :func:`pack` builds them from the models.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from platform_ctrl.actuator_model import GAMMA, S_SCALE_M, grid_cell, inverse_f1_k, pressure_for_force_k


class PackedModels(NamedTuple):
    """n identified actuator models stacked for the compiled controller (SI; row i: actuator i).

    A named tuple of floats and arrays, so a compiled kernel takes it as one argument
    and reads its fields by name.
    """

    s0: float            # first stroke of the force grids [m]
    ds: float            # stroke step of the grids [m]
    p0: np.ndarray       # (n,) first pressure of each grid [Pa]
    dp: float            # pressure step of the grids [Pa]
    Qg: np.ndarray       # (n, n_s, n_p) g(s, p) on the grids [N], pressure rows padded at the end
    npv: np.ndarray      # (n,) the number of real pressure columns of each grid
    ug: np.ndarray       # (n, n_u) voltages of the step tables [V]
    k: np.ndarray        # (n, 3, n_u) k1 [Pa], k2 [1/s], k3 [Pa] (eq. 4.31)
    l: np.ndarray        # (n, 3, n_u) l1 [Pa], l2 [1/s], l3 [Pa] (eq. 4.33)
    pm_s: np.ndarray     # (n, m) strokes of the buckling offset table [m]
    pm_p: np.ndarray     # (n, m) the lowest trusted pressure there, p_offs(s) [Pa]
    lo: np.ndarray       # (n,) lower end of p_range [Pa]
    hi: np.ndarray       # (n,) upper end of p_range [Pa]
    dv: np.ndarray       # (n, c) dV/ds coefficients in s / S_SCALE_M [m^2]
    iv: np.ndarray       # (n, c + 1) V(s) - V0 coefficients in s / S_SCALE_M [m^3]
    V0: np.ndarray       # (n,) V(s = 0) [m^3]
    hy: np.ndarray       # (n, 2) the force's pressure hysteresis: Dahl width [Pa], amplitude [N]
                         # (ActuatorModel.force_hysteresis; amplitude 0: none)


def pack(models) -> PackedModels:
    """Stack the identified models into arrays for :func:`improved_step`."""
    for m in models:
        if m._grid is None:
            m._build_grid()
    s0, ds, _, dp, _ = models[0]._grid
    if any(m._grid[0] != s0 or m._grid[1] != ds or m._grid[3] != dp for m in models):
        raise ValueError("models with different force grids cannot be stacked")
    grids = [np.asarray(m._grid[4]) for m in models]
    width = max(g.shape[1] for g in grids)
    # pad each grid's pressure rows with its last column (clamped there anyway)
    Qg = np.array([np.pad(g, ((0, 0), (0, width - g.shape[1])), mode="edge") for g in grids])
    p0 = np.array([m._grid[2] for m in models])
    npv = np.array([g.shape[1] for g in grids], dtype=np.int64)
    n_u = max(len(m.u_grid) for m in models)
    if any(len(m.u_grid) != n_u for m in models):
        raise ValueError("models with different voltage grids cannot be stacked")
    ug = np.array([m.u_grid for m in models])
    k = np.array([m.k for m in models])
    l = np.array([m.l for m in models])
    pm_s = np.array([m.p_min_table[0] if m.p_min_table is not None else np.array([-1.0, 1.0]) for m in models])
    pm_p = np.array([m.p_min_table[1] if m.p_min_table is not None else np.full(2, m.p_range[0]) for m in models])
    lo = np.array([m.p_range[0] for m in models])
    hi = np.array([m.p_range[1] for m in models])
    dv = np.array([m.dVds_coef for m in models])
    iv = np.array([np.polynomial.polynomial.polyint(m.dVds_coef) * S_SCALE_M for m in models])
    V0 = np.array([m.V0 for m in models])
    hy = np.zeros((len(models), 2))
    hy[:, 0] = 1.0                          # a width for the legs without a term (unused there)
    for i, m in enumerate(models):
        for inp, w, a in m.force_hysteresis:
            if inp == "pressure":           # the stroke's is left to the integral (improved_step)
                hy[i] = w, a
    return PackedModels(float(s0), float(ds), p0, float(dp), Qg, npv, ug, k, l, pm_s, pm_p, lo, hi, dv, iv, V0, hy)


N_STATE = 9     # columns of the improved controller's state (improved_step)


@njit(cache=True)
def _dahl(z, dx, w):
    """The Dahl state z in [-1, 1] after an increment dx of its input (memory width w > 0):
    dz/dx = (1 - z sgn dx) / w, exact for one step of constant sign (as
    spinehil.residual.effects.dahl_state, which identifies it)."""
    if dx == 0.0:
        return z
    sg = 1.0 if dx > 0.0 else -1.0
    return sg + (z - sg) * np.exp(-abs(dx) / w)


@njit(cache=True)
def _horner(c, x):
    v = 0.0
    for i in range(len(c) - 1, -1, -1):
        v = v * x + c[i]
    return v


@njit(cache=True)
def improved_step(arr, st, gains, Q, p, s, F_T, F_goal, dt):
    """One step of :class:`~platform_ctrl.control.ImprovedController` for all actuators.

    arr: the models (:class:`PackedModels`); Q [N], p [Pa], s [m]: the measured
    forces, pressures and strokes (n,); F_T, F_goal: the force targets now and
    ahead [N]; dt: the step [s]. Eqs. 4.38 (p^T), 4.21 (f1 = pdot + f2 ds/dt)
    and 4.36 (u from f1) with the pressure reference and integral correction.

    st (n, N_STATE) state: p_ref, p_ref_dot, dp_I, s_f, s_dot, pT_prev, has_prev (0/1),
    z_p (the pressure hysteresis' state) and the p_ref it last saw;
    gains: k_pressure, k_force_i, ref_bandwidth, rate_fraction, stroke_filter.
    Returns the valve voltages (n,).

    Pressure hysteresis of the force (``arr.hy``, from the model file's Dahl term): the force
    the model expects is g(s, p) + Q_h, Q_h = a z_p with z_p the Dahl state of the pressure
    reference, so the pressure is aimed at g_s^-1(F - Q_h) and the integral corrects only
    what the model still misses. A hysteresis in the stroke is not compensated: it is
    friction-like, the damping the platform's loop relies on, and compensating it (even a
    quarter of it) drove the implant runs to the safe state (docs/hil.md, "Rendering accuracy").
    """
    s0, ds, p0, dp, Qg, npv = arr.s0, arr.ds, arr.p0, arr.dp, arr.Qg, arr.npv
    ug, k, l, pm_s, pm_p, lo_, hi_ = arr.ug, arr.k, arr.l, arr.pm_s, arr.pm_p, arr.lo, arr.hi
    dv, iv, V0 = arr.dv, arr.iv, arr.V0
    k_p, k_i, bw, frac, tau_s = gains[0], gains[1], gains[2], gains[3], gains[4]
    n = Q.shape[0]
    u = np.empty(n)
    a = dt / (tau_s + dt)
    hy = arr.hy
    for i in range(n):
        s_new = st[i, 3] + a * (s[i] - st[i, 3])
        st[i, 4] = (s_new - st[i, 3]) / dt
        st[i, 3] = s_new
        Qh = 0.0
        if hy[i, 1] != 0.0:
            if st[i, 6] > 0.5:
                st[i, 7] = _dahl(st[i, 7], st[i, 0] - st[i, 8], hy[i, 0])
            st[i, 8] = st[i, 0]
            Qh = hy[i, 1] * st[i, 7]
        lo = max(lo_[i], np.interp(s[i], pm_s[i], pm_p[i]))
        pT = pressure_for_force_k(Qg[i], npv[i], s0, ds, p0[i], dp, lo, hi_[i], s[i], F_goal[i] - Qh)
        dpT = (pT - st[i, 5]) / dt if st[i, 6] > 0.5 else 0.0
        st[i, 5] = pT
        st[i, 6] = 1.0
        x = s[i] / S_SCALE_M
        V = V0[i] + _horner(iv[i], x)
        vs = V / V0[i]
        nu = ug.shape[1]
        k2i, p_inf = k[i, 1, nu - 1], k[i, 0, nu - 1] + k[i, 2, nu - 1]
        l2d, p_low = l[i, 1, 0], l[i, 2, 0]
        r_max = frac * max(k2i * (p_inf - st[i, 0]), 1e4) / vs
        r_min = -frac * max(l2d * (st[i, 0] - p_low), 1e4) / vs
        rate = dpT + bw * (pT - st[i, 0])
        st[i, 1] = min(r_max, max(r_min, rate))
        st[i, 0] += dt * st[i, 1]
        F_ref, dQdp = grid_cell(Qg[i], npv[i], s0, ds, p0[i], dp, s[i], st[i, 0])
        dQdp = min(dQdp, -5e-5)
        e = F_ref + Qh - Q[i]
        p_cmd = st[i, 0] + st[i, 2]
        pdot = st[i, 1] + k_p * (p_cmd - p[i])
        f2 = GAMMA * p[i] / V * _horner(dv[i], x)
        f1 = pdot + f2 * st[i, 4]
        u[i] = inverse_f1_k(ug[i], k[i], l[i], f1 * vs, p[i])
        if not (u[i] <= ug[i, 0] + 1e-9 or u[i] >= ug[i, nu - 1] - 1e-9):
            st[i, 2] += dt * k_i * e / dQdp
    return u


def volume_k_check(arr, i: int, s: float) -> float:
    """V(s) of actuator i from the packed arrays (for the tests)."""
    iv, V0 = arr.iv, arr.V0
    return float(V0[i] + np.polynomial.polynomial.polyval(s / S_SCALE_M, iv[i]))

