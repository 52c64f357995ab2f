"""The virtual coupling of the model node: measured TCP pose and twist -> the legs' target wrench.

The segment is far stiffer (up to ~800 N/mm) than a pneumatic force loop can render
against a 5 kg platform, so the tissues act through a virtual coupling (Colgate's: a
spring K_c between the measured TCP and a quasi-static virtual C6 x_v):
W(x_v) + K_c (x - x_v) = 0, one warm-started Newton step per cycle with the tangent
of W refreshed one column every TANGENT_EVERY cycles, and the legs exert
W(x_v) - D twist_f, a damper on the twist low-passed at DAMPER_CUTOFF_HZ, sized for
the stiffness the platform meets (:func:`coupling_damper`). At rest x = x_v and the
twist is zero, so static poses and loads are the segment's exactly; the coupling
only softens the dynamics. docs/hil.md (Modes and frames, Implant mode) gives the
reasons and the measurements behind each constant.

:func:`step` is the whole algorithm as a function of the coupling's parameters
(:class:`Params`), its state (:class:`State`) and the cycle's inputs; it returns the
new state and the target. It knows nothing of messages (:class:`spinehil.hil.nodes.ModelNode`
decodes the pose, calls it and encodes the answer). Units SI: m, rad, N, Nm, s;
wrenches at the TCP in K0 axes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from numba import njit

from spinehil.core.errors import InputError
from spinehil.core.spatial import bryant_matrix, cross, so3_exp, so3_log

# Coupling stiffness K_c: N/m x3, Nm/rad x3; stable with margin on the simulated rig
# (docs/hil.md, Stability margin).
COUPLING_STIFFNESS = np.array([20e3, 20e3, 20e3, 20.0, 20.0, 20.0])
# Damping ratio of the rendered damper, for the stiffness the platform meets (the tissues'
# tangent in series with K_c: coupling_damper), on the twist low-passed at DAMPER_CUTOFF_HZ:
# undamped the virtual specimen rocks, unfiltered the damper destabilises the force loop, and
# one sized for K_c alone dominates the motion where the tissues are nearly free
# (docs/hil.md, "Why the damper" and "The damper's size").
COUPLING_DAMPING_RATIO = 0.3
# [kg x3, kg m^2 x3] the mass and inertia the damper is sized against: a design value of the
# coupling, not the platform's data (platform_ctrl/params/hexaspine_2010.toml: 5 kg, 0.021,
# 0.021, 0.042 kg m^2). The damping ratios and the 40 Nm/rad articulating stiffness were
# tuned and their margins measured with it; the file's values move the implant tests by up
# to 0.32 deg (docs/hil.md, "The coupling's design inertia").
COUPLING_DESIGN_INERTIA = np.array([5.0] * 3 + [0.03] * 3)
DAMPER_CUTOFF_HZ = 5.0
NEWTON_STEPS = 1          # at most, per cycle on the coupled virtual C6 (warm-started)
VIRTUAL_TAU = 0.005       # [s] time constant of the virtual C6 against the coupling
TANGENT_EVERY = 4         # cycles between refreshes of one tangent column (a full one in 24 ms)
SHARE_TAU = 0.1           # [s] implant mode: time constant of the implant-share low-pass
SHARE_AXES = ("all", "forces")
# implant mode with an articulating implant: damping ratio of the coupling's rotations
ARTICULATING_DAMPING_RATIO = 0.3
# ... and the coupling's rotational stiffness [Nm/rad] (the translations have none: the
# virtual C6 turns about the implant's centre). 2x the virtual mode's: the platform's
# rotation sees the tissues in series with it, so stiffer is more accurate; not stiffer,
# because over Zenoh (a target some ms old, some poses unanswered) a stiffer one trips
# (docs/hil.md, "The articulating implant's coupling").
ARTICULATING_COUPLING_NM_PER_RAD = 40.0

STEP_LIMIT = np.array([5e-4] * 3 + [1e-2] * 3)     # [m, rad] at most 0.5 mm / 0.6 deg per Newton step
RESIDUAL_SCALE = np.array([1.0] * 3 + [10.0] * 3)  # residual norm: N and Nm / 0.1 m
RESIDUAL_TOL = 1e-3                                 # [N] the coupling's balance counts as met


@njit(cache=True)
def _residual_norm(r, scale):
    """The coupling residual's size [N]: forces and moments / 0.1 m (``scale``, RESIDUAL_SCALE)."""
    acc = 0.0
    for i in range(r.shape[0]):
        acc += (r[i] * scale[i]) ** 2
    return math.sqrt(acc)


@njit(cache=True)
def _coupling_newton(K_t, K_c, P, r, limit):
    A = 0.5 * (K_t + K_t.T)
    for i in range(r.shape[0]):
        A[i, i] += K_c[i] + P[i]
    return np.minimum(np.maximum(np.linalg.solve(A, r), -limit), limit)


def _coupling_step(K_t: np.ndarray, K_c: np.ndarray, P: np.ndarray, r: np.ndarray,
                   scale: np.ndarray = RESIDUAL_SCALE, limit: np.ndarray = STEP_LIMIT) -> np.ndarray | None:
    """One Newton step [m, rad] on the virtual C6's coordinates for the coupling residual
    r [N, Nm]: (sym(K_t) + K_c + P)^-1 r, clipped to ``limit`` (STEP_LIMIT); None when r
    is already within RESIDUAL_TOL. Compiled: it runs every cycle (docs/hil.md, Cheaper
    hot paths)."""
    if _residual_norm(r, scale) < RESIDUAL_TOL:
        return None
    return _coupling_newton(K_t, K_c, P, r, limit)


def coupling_damper(K_t: np.ndarray, K_c: np.ndarray, m: np.ndarray, zeta: float) -> np.ndarray:
    """The rendered damper D [Ns/m, Nms/rad; n x n] at damping ratio ``zeta`` for the
    stiffness the platform meets through the coupling: the tissues' tangent K_t (n x n,
    its symmetric part, negative directions clipped) in series with the coupling's
    diagonal K_c, K_s = K_t (K_t + K_c)^-1 K_c, against the diagonal mass/inertia m
    [kg, kg m^2]: D = 2 zeta M^1/2 sqrt(M^-1/2 K_s M^-1/2) M^1/2, so each mode of the
    platform on the rendered tissues is damped at zeta, a stiff one (facets engaged)
    as much as K_c allows and a free one (a joint's neutral zone) hardly at all
    (docs/hil.md, "The damper's size"). Compiled: it runs every TANGENT_EVERY cycles."""
    return _damper(np.ascontiguousarray(K_t, dtype=np.float64), np.asarray(K_c, dtype=np.float64),
                   np.asarray(m, dtype=np.float64), float(zeta))


@njit(cache=True)
def _damper(K_t, K_c, m, zeta):
    sm = np.sqrt(m)
    lam, V = np.linalg.eigh(0.5 * (K_t + K_t.T) / np.outer(sm, sm))   # mass-normalised
    Kt = (V * np.maximum(lam, 0.0)) @ V.T                              # its stiff directions
    kc = np.diag(K_c / m)
    Ks = Kt @ np.linalg.solve(Kt + kc, kc)                             # Kt + kc: positive definite
    lam, V = np.linalg.eigh(0.5 * (Ks + Ks.T))
    return 2 * zeta * sm.reshape(-1, 1) * ((V * np.sqrt(np.maximum(lam, 0.0))) @ V.T) * sm.reshape(1, -1)


@njit(cache=True)
def _displacement(pose, p_EE0):
    """The measured TCP pose [m, rad: x, y, z, Bryant angles] as (R, p [m]) and as the
    displacement x = [p - p_EE0, rotation vector of R] from the neutral TCP (compiled: every cycle)."""
    R = bryant_matrix(pose[3:])
    pos = pose[:3].copy()
    x = np.empty(6)
    x[:3] = pos - p_EE0
    x[3:] = so3_log(R)
    return R, pos, x


@dataclass
class Params:
    """What the coupling is: fixed for a run (:func:`params` makes it for a mode and implant).

    ``K_c`` [N/m x3, Nm/rad x3] the coupling's stiffness; ``m_q`` [kg, kg m^2] the platform's
    mass and inertia on the coordinates q (six, or the three rotations of an articulating
    implant); ``zeta`` the rendered damper's ratio; ``share_centre`` [m, K6] the centre of an
    articulating implant (None: the virtual C6 is free in six axes); ``implant``: hold the
    implant's share (implant mode, six-axis coupling); ``p_EE0`` [m, K0] the neutral TCP;
    ``share_tau`` [s] the share's and the centre's low-pass; ``dt_nominal`` [s] the pose period.
    """

    K_c: np.ndarray
    m_q: np.ndarray
    zeta: float
    p_EE0: np.ndarray
    share_centre: np.ndarray | None = None
    implant: bool = False
    share_tau: float = SHARE_TAU
    dt_nominal: float = 1e-3


def params(mode: str, p_EE0: np.ndarray, share_axes: str = "all", share_centre=None,
           stiffness=None) -> Params:
    """The coupling of a model node in ``mode`` (virtual or implant). ``share_axes``: how the
    implant's share is taken over: ``all`` six axes (a low-pass of the tissues' wrench at the
    measured pose), or ``forces`` for an articulating implant (ball and socket) that transmits
    forces through its centre ``share_centre`` [m, K6] and no moment beyond its friction: the
    virtual C6 then turns about that centre (a centre given makes it so), the coupling's
    rotations are ARTICULATING_COUPLING_NM_PER_RAD stiff (unless ``stiffness`` is given) and
    the damper acts on the rotations only (the ball holds the translations); a ball and socket
    has no rotational stiffness of its own and little damping, so without the damper the
    platform's rotation about the ball, held by the rendered tissues alone, oscillates with
    the hose delay (docs/hil.md). ``stiffness``: K_c [N/m x3, Nm/rad x3], default
    COUPLING_STIFFNESS."""
    if share_axes not in SHARE_AXES:
        raise InputError(f"model node: share_axes {share_axes!r}: expected one of {', '.join(SHARE_AXES)}")
    if share_axes == "forces" and share_centre is None:
        raise InputError("model node: share_axes 'forces' needs the implant's centre (share_centre, K6, m)")
    k_c = COUPLING_STIFFNESS if stiffness is None else np.asarray(stiffness, float)
    K_c = k_c.copy()
    m_q = COUPLING_DESIGN_INERTIA.copy()
    zeta = COUPLING_DAMPING_RATIO
    centre = None if share_centre is None else np.asarray(share_centre, float)
    if centre is not None:
        if stiffness is None:
            K_c[3:] = ARTICULATING_COUPLING_NM_PER_RAD
        m_q = COUPLING_DESIGN_INERTIA[3:].copy()
        zeta = ARTICULATING_DAMPING_RATIO
    return Params(K_c=K_c, m_q=m_q, zeta=zeta, p_EE0=np.asarray(p_EE0, float), share_centre=centre,
                  implant=mode == "implant")


@dataclass
class State:
    """Where the coupling is between two cycles (all None / zero before the first pose).

    ``q``: the virtual C6's coordinates (its TCP displacement [m, rad], or the rotation vector
    [rad, K0] of an articulating implant's virtual C6); ``K_t``: -dg/dq, the coupling's tangent,
    refreshed a column (``k_col``) every TANGENT_EVERY cycles (``n_cycle``); ``D_q``: the rendered
    damper on q (stale when a column was refreshed since); ``W_v``: W(x_v) [N, Nm], evaluated at
    ``W_at`` = (q, load, centre_f); ``share`` [N, Nm]: what the implant carries (implant mode);
    ``centre_f`` [m, K0]: an articulating implant's centre, low-passed, ``centre_span`` [s] since
    it was moved; ``twist_f``: the twist low-passed at DAMPER_CUTOFF_HZ (the damper's input);
    ``t_prev``, ``t_share`` [s]: sample times of the last pose answered and share update.
    """

    q: np.ndarray | None = None
    K_t: np.ndarray | None = None
    k_col: int = 0
    n_cycle: int = 0
    D_q: np.ndarray | None = None
    D_stale: bool = True
    W_v: np.ndarray = field(default_factory=lambda: np.zeros(6))
    W_at: tuple | None = None
    share: np.ndarray = field(default_factory=lambda: np.zeros(6))
    centre_f: np.ndarray | None = None
    centre_span: float = 0.0
    twist_f: np.ndarray = field(default_factory=lambda: np.zeros(6))
    t_prev: float | None = None
    t_share: float | None = None


def x_v(p: Params, centre_f: np.ndarray | None, q: np.ndarray) -> np.ndarray:
    """The virtual C6's TCP displacement x_v [m, rad] for its coordinates q: x_v itself, or
    (articulating implant) the rotation vector [rad, K0] of a virtual C6 turned about the
    implant's centre, at ``centre_f`` [m, K0]: where it is measured, low-passed (SHARE_TAU,
    moved every TANGENT_EVERY cycles with the tangent, so W(x_v) can be reused between).
    Low-passed, not as measured: the virtual translation as measured renders the facets'
    stiffness straight against the stiff ball (10 kN/mm), and the target rings with the
    hose delay (docs/hil.md, "The articulating implant's coupling")."""
    if p.share_centre is None:
        return q
    R_v = so3_exp(np.ascontiguousarray(q))
    return np.concatenate([centre_f - R_v @ p.share_centre - p.p_EE0, q])


def g_of(p: Params, q: np.ndarray, W: np.ndarray) -> np.ndarray:
    """The generalized force on q of the wrench W at x_v(q): W itself, or its moment about the
    articulating implant's centre [Nm]."""
    if p.share_centre is None:
        return W
    R_v = so3_exp(np.ascontiguousarray(q))
    return W[3:] - cross(R_v @ p.share_centre, W[:3])


def generalized(p: Params, centre_f, q: np.ndarray, wrench: Callable) -> tuple[np.ndarray, np.ndarray]:
    """(W(x_v), g): the wrench on the platform at x_v [N, Nm at the TCP, K0] and its
    generalized force on q (:func:`g_of`)."""
    W = wrench(x_v(p, centre_f, q))
    return W, g_of(p, q, W)


def _tangent_column(p: Params, s: State, j: int, wrench: Callable) -> None:
    """Column j of s.K_t = -dg/dq at the virtual C6 (central differences), in place."""
    h = 2e-6 if (len(s.q) == 6 and j < 3) else 2e-5
    d = np.zeros(len(s.q))
    d[j] = h
    s.K_t[:, j] = -(generalized(p, s.centre_f, s.q + d, wrench)[1]
                    - generalized(p, s.centre_f, s.q - d, wrench)[1]) / (2 * h)
    s.D_stale = True


def step(p: Params, state: State, pose: np.ndarray, twist: np.ndarray, t_sample: float | None,
         wrench: Callable[[np.ndarray], np.ndarray], load: np.ndarray) -> tuple[State, np.ndarray]:
    """One cycle of the coupling: (the new state, the legs' target wrench at the TCP, K0 axes [N, Nm]).

    ``pose``: the measured TCP pose [m, rad: x, y, z, Bryant angles] in K0; ``twist`` [m/s,
    rad/s, K0]; ``t_sample`` [s] the pose's sample time (None: one nominal period since the
    last). ``wrench(x)``: W(x), what tissues and protocol load put on the platform at TCP
    displacement x = [dp (m), rotation vector (rad)] from neutral [N, Nm at the TCP, K0];
    ``load``: the protocol load it includes (W(x_v) is reused while x_v, load and centre are
    unchanged). ``state`` is not changed.

    The virtual C6, the damper's filter and the share low-pass advance by the time since the
    last pose answered (``dt_nominal`` at least, 20 ms at most), so that a model that skips
    poses (behind, over Zenoh) keeps its dynamics in time rather than in steps.

    Implant mode: the coupling also holds the implant's share (below). For an articulating
    implant (``share_centre``) the virtual C6 is not free in six axes: it turns about the
    implant's centre, which stays where it is measured (the implant holds it), and the
    coupling acts on the rotation only: g(q) + K_c,rot (theta - q) = 0 with g the moment of
    W(x_v) about the centre.
    """
    s = State.__new__(State)                    # a shallow copy (dataclasses.replace costs ~4 us)
    s.__dict__.update(state.__dict__)
    if s.K_t is not None:
        s.K_t = s.K_t.copy()                    # refreshed in place below
    R, pos, x = _displacement(np.asarray(pose, dtype=np.float64), p.p_EE0)
    art = p.share_centre is not None
    x_q = x[3:] if art else x                  # the measured pose in the coordinates q
    K_c = p.K_c[3:] if art else p.K_c
    dt = p.dt_nominal
    if t_sample is not None and s.t_prev is not None:
        dt = min(max(t_sample - s.t_prev, p.dt_nominal), 0.02)
    if t_sample is not None:
        s.t_prev = t_sample
    s.centre_span += dt
    if s.q is None:
        if art:
            s.centre_f = pos + R @ p.share_centre
        s.q = x_q.copy()
        s.K_t = np.zeros((len(x_q), len(x_q)))
        for j in range(len(x_q)):
            _tangent_column(p, s, j, wrench)
    else:                                   # refresh one column every TANGENT_EVERY cycles
        s.n_cycle += 1
        if s.n_cycle % TANGENT_EVERY == 0:
            if art:                         # the centre, low-passed, moves with the tangent
                a_c = min(1.0, s.centre_span / p.share_tau)
                s.centre_f = s.centre_f + a_c * (pos + R @ p.share_centre - s.centre_f)
                s.centre_span = 0.0
            _tangent_column(p, s, s.k_col, wrench)
            s.k_col = (s.k_col + 1) % len(x_q)
    # proximal (implicit-Euler) term: the virtual C6 moves against a viscosity
    # K_c * VIRTUAL_TAU, so x_v cannot jump from cycle to cycle when a stiff
    # contact (the facets) engages; at rest it vanishes
    P = K_c * VIRTUAL_TAU / dt
    q_prev = s.q.copy()
    share = np.zeros(3) if art else s.share

    def resid(q):
        W, g = generalized(p, s.centre_f, q, wrench)
        return W, g + K_c * (x_q - q) + share - P * (q - q_prev)

    if (s.W_at is not None and s.W_at[0] is s.q and s.W_at[2] is s.centre_f
            and s.W_at[1] == load.tolist()):
        # W(x_v) is known from the last accepted step (same x_v, same load, same
        # centre): one wrench evaluation fewer per cycle
        W = s.W_v
        r = g_of(p, s.q, W) + K_c * (x_q - s.q) + share - P * (s.q - q_prev)
    else:
        W, r = resid(s.q)
    scale, limit = (RESIDUAL_SCALE[3:], STEP_LIMIT[3:]) if art else (RESIDUAL_SCALE, STEP_LIMIT)
    refreshed = False
    it = 0
    while it < NEWTON_STEPS:
        it += 1
        dq = _coupling_step(s.K_t, K_c, P, r, scale, limit)
        if dq is None:
            break
        improved = False
        for _ in range(3):                           # backtrack if the residual grows
            W_n, r_n = resid(s.q + dq)
            if _residual_norm(r_n, scale) < _residual_norm(r, scale):
                improved = True
                break
            dq = 0.5 * dq
        if improved:
            s.q, W, r = s.q + dq, W_n, r_n
        elif not refreshed:
            # a stale tangent (a contact engaged since): refresh it whole, try again
            for j in range(len(x_q)):
                _tangent_column(p, s, j, wrench)
            refreshed = True
            it -= 1
        else:
            # no descent even with a fresh tangent (a kink of the contact law):
            # creep by the last, smallest step rather than freeze the virtual C6
            s.q, W, r = s.q + dq, W_n, r_n
            break
    if p.implant and not art and s.n_cycle % TANGENT_EVERY == TANGENT_EVERY // 2:
        # The implant, physically in the slot, carries part of the load; at rest the
        # coupling spring would carry it instead (x_v != x: the tissues evaluated at
        # the wrong pose). So the coupling also holds S, a low-pass (SHARE_TAU) of minus
        # the tissues' wrench at the MEASURED pose: at rest W(x_v) + K_c (x - x_v) = W(x)
        # has x_v = x, and the legs exert the tissues' wrench at the measured pose,
        # exactly; above 1/SHARE_TAU the tissues still act through the soft coupling.
        # Evaluated every TANGENT_EVERY cycles (one more wrench each time). An
        # articulating implant needs no share: the virtual C6 turns about its centre
        # (above), so the implant takes every force the legs exert at once, and no moment.
        span = TANGENT_EVERY * p.dt_nominal
        if t_sample is not None and s.t_share is not None:
            span = min(max(t_sample - s.t_share, span), 0.1)
        s.t_share = t_sample
        a = min(1.0, span / p.share_tau)
        S = -wrench(x)
        s.share = s.share + a * (S - s.share)
    s.W_v = W
    s.W_at = (s.q, load.tolist(), s.centre_f)
    a = dt / (1.0 / (2 * math.pi * DAMPER_CUTOFF_HZ) + dt)
    s.twist_f = s.twist_f + a * (np.asarray(twist, float) - s.twist_f)
    if s.D_stale:
        s.D_q = coupling_damper(s.K_t, K_c, p.m_q, p.zeta)
        s.D_stale = False
    out = s.W_v.copy()
    if art:
        out[3:] -= s.D_q @ s.twist_f[3:]
    else:
        out -= s.D_q @ s.twist_f
    return s, out
