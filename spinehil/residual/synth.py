"""Synthetic test data for the residual analysis: model-consistent records plus hidden effects.

Two generators produce what a test rig would record, as channel name -> numpy
array in SI units (the vocabulary of :mod:`spinehil.core.channels`), and a
separate ``truth`` dict saying what was injected (hand only the channels to
the tool under test):

* :func:`actuator_data`: one or more fluidic muscles on a pressure loop at
  1 kHz whose clean part obeys the identified :class:`ActuatorModel` exactly
  (eqs. 4.17/4.20/4.21 integrated at 0.1 ms, force g(s, p) of eq. 4.28), so
  the only discrepancies from the model are the injected effects and the
  sensor noise.
* :func:`vertebra_data`: a C5-C6 specimen test at 100 Hz (rotations
  prescribed, translations free under a varying axial compression) whose
  clean load is minus the tissues' static wrench of :class:`Segment`.

Effects are given by name, with optional parameters:
``effects=["drift", ("transport_delay", {"delay_s": 0.02})]`` (a comma
separated string works too). They are implemented physically in the
simulated plant or sensor (a delayed valve, a Dahl friction state, a Maxwell
element ...), not as regression features. :func:`spinehil.core.channels.write_csv`
writes a record as a human-unit channel CSV that :func:`spinehil.core.channels.read_csv` reads.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
from numba import njit

from platform_ctrl import IDENTIFIED_DIR
from platform_ctrl.actuator_model import EITHER, GAMMA, S_SCALE_M, ActuatorModel, grid_cell, valve_rate
from platform_ctrl.control_kernels import _horner
from spinehil.core.errors import InputError, SolverError


ACTUATOR_RATE_HZ = 1000.0
ACTUATOR_SUBSTEPS = 10                   # 0.1 ms Euler steps per 1 ms sample
VERTEBRA_RATE_HZ = 100.0

# effect name -> default parameters (SI unless the key says otherwise)
ACTUATOR_EFFECTS = {
    "transport_delay": {"delay_s": 0.012},
    "valve_dynamics": {"f_n_Hz": 8.0, "damping": 0.7},
    "hysteresis": {"F_c_N": 15.0, "x_c_m": 0.5e-3},          # Dahl: sigma = F_c / x_c
    "drift": {"offset_N": 12.0, "tau_s": 40.0},
    "sensor_gain": {"gain": 1.04, "offset_N": 6.0},
    "supply_variation": {"amplitude": 0.15, "period_s": 17.0},
}
VERTEBRA_EFFECTS = {
    "stiffening": {"fraction": 0.25, "theta_ref_deg": 4.0},
    "creep": {"fraction": 0.3, "tau_s": 2.0},
    "preload_dependence": {"fraction": 0.2, "F_ref_N": 100.0},
    "viscous": {"fraction": 0.15, "f_ref_Hz": 0.5},
    "coulomb": {"M_c_Nm": 0.08, "omega0_rad_s": 0.01},
    "sensor_gain": {"gain": 1.05, "offset_N": 0.3, "offset_Nm": 0.02},
}
# Sensor noise, 1 sigma. The recorded valve voltage is the command itself (no noise). The
# vertebra's pose noise is the HIL rig's pose resolution (its strokes through forward
# kinematics, averaged to 100 Hz); more would turn the segment's stiffness and nonlinearity
# into predicted-force noise and a bias that mimics an effect (docs/residual.md, "Errors in
# variables": the noise levels and why).
ACTUATOR_NOISE = {"p": 200.0, "s": 1e-5, "Q": 0.5, "u": 0.0}             # Pa, m, N, V (1 sigma)
VERTEBRA_NOISE = {"force": 0.2, "moment": 0.005, "length": 2e-7, "angle": math.radians(0.0002)}


def parse_effects(effects, known: Mapping[str, dict], extra: tuple[str, ...] = ()) -> dict[str, dict]:
    """Effect spec -> {name: parameters with defaults filled in}.

    ``effects``: names or (name, {param: value}) pairs, or one comma separated
    string; ``known``: name -> default parameters; ``extra``: parameter names
    every effect also accepts (the actuator effects' ``actuators``). Unknown
    names or parameters are an :class:`InputError` naming them.
    """
    if isinstance(effects, str):
        effects = [e.strip() for e in effects.split(",") if e.strip()]
    out: dict[str, dict] = {}
    for item in effects or ():
        name, params = (item, {}) if isinstance(item, str) else (item[0], dict(item[1]))
        if name not in known:
            raise InputError(f"effects: unknown effect {name!r}; expected one of {', '.join(known)}")
        allowed = set(known[name]) | set(extra)
        bad = sorted(set(params) - allowed)
        if bad:
            raise InputError(f"effects: {name}: unknown parameter(s) {', '.join(bad)}; "
                             f"expected {', '.join(sorted(allowed))}")
        out[name] = {**known[name], **params}
    return out


def _noise_levels(defaults: Mapping[str, float], override: Mapping[str, float] | None) -> dict:
    """Default noise levels with ``override`` applied; unknown keys or negative values are errors."""
    out = dict(defaults)
    for key, val in (override or {}).items():
        if key not in defaults:
            raise InputError(f"noise_sd: unknown channel group {key!r}; expected {', '.join(defaults)}")
        if not (math.isfinite(val) and val >= 0.0):
            raise InputError(f"noise_sd: {key}={val}: expected a finite value >= 0")
        out[key] = float(val)
    return out


# ====================================================================== actuator

def default_actuator_model(i: int = 1) -> ActuatorModel:
    """The identified model of actuator i (``platform_ctrl/params/identified/actuator_i.toml``)."""
    return ActuatorModel.load(IDENTIFIED_DIR / f"actuator_{i}.toml")


def multisine(t: np.ndarray, freqs_Hz, amps, phases) -> tuple[np.ndarray, np.ndarray]:
    """sum a sin(2 pi f t + phi) and its time derivative, at times t [s]."""
    x = np.zeros_like(t)
    dx = np.zeros_like(t)
    for f, a, ph in zip(freqs_Hz, amps, phases):
        w = 2.0 * math.pi * f
        x += a * np.sin(w * t + ph)
        dx += a * w * np.cos(w * t + ph)
    return x, dx


@njit(cache=True)
def _f1(ug, k, l, u, p, fill_gain):
    """ActuatorModel.f1 on its tables at voltage u [V], pressure p [Pa]: eqs. 4.17/4.20
    (:func:`~platform_ctrl.actuator_model.valve_rate`), a rising rate scaled by fill_gain [Pa/s]."""
    return valve_rate(np.interp(u, ug, k[0]), np.interp(u, ug, k[1]), np.interp(u, ug, k[2]),
                      np.interp(u, ug, l[1]), np.interp(u, ug, l[2]), p, EITHER, fill_gain)


@njit(cache=True)
def _simulate_actuator(n_sub, h, s_sub, sdot_sub, p_target, u_extra, noise_p, p0, kp, u_lo, u_hi,
                       ug, k, l, dVds_c, vol_c, V0, Qg, s0g, dsg, p0g, dpg,
                       delay_sub, valve_on, wn, zeta, supply_amp, supply_period, sigma_h, Fc):
    """Sampled pressure loop plus plant (see :func:`actuator_data`).

    Per 1 ms sample k: the controller reads p + noise, commands u_cmd[k]
    (zero-order hold); then n_sub Euler steps of h seconds integrate the
    valve input chain (delay in substeps, optional 2nd-order low-pass), the
    pressure dp/dt = f1(u_valve, p) (filling scaled by the supply factor) +
    f2(s, p) ds/dt, and the Dahl state dF/dt = sigma ds/dt (1 - F/F_c sgn ds/dt).
    Returns (u_cmd, p_measured, p, g(s, p), F_h) at the samples.
    """
    n = len(p_target)
    npp = Qg.shape[1]
    u_cmd = np.empty(n)
    p_meas = np.empty(n)
    p_rec = np.empty(n)
    g_rec = np.empty(n)
    fh_rec = np.empty(n)
    p, fh = p0, 0.0
    y, ydot = 0.0, 0.0
    for i in range(n):
        j0 = i * n_sub
        s = s_sub[j0]
        p_meas[i] = p + noise_p[i]
        u = 5.0 + kp * (p_target[i] - p_meas[i]) + u_extra[i]
        u_cmd[i] = min(u_hi, max(u_lo, u))
        if i == 0:
            y = u_cmd[0]
        p_rec[i] = p
        g_rec[i] = grid_cell(Qg, npp, s0g, dsg, p0g, dpg, s, p)[0]
        fh_rec[i] = fh
        for m in range(n_sub):
            j = j0 + m
            jd = j - delay_sub
            u_in = u_cmd[0] if jd < 0 else u_cmd[jd // n_sub]
            if valve_on:
                ydot += h * (wn * wn * (u_in - y) - 2.0 * zeta * wn * ydot)   # semi-implicit Euler
                y += h * ydot
                u_v = y
            else:
                u_v = u_in
            supply = 1.0                  # the supply's factor on a rising rate
            if supply_amp != 0.0:
                supply += supply_amp * math.sin(2.0 * math.pi * j * h / supply_period)
            r = _f1(ug, k, l, u_v, p, supply)
            sj, vj = s_sub[j], sdot_sub[j]
            x = sj / S_SCALE_M
            f2 = GAMMA * p / (V0 + _horner(vol_c, x)) * _horner(dVds_c, x)
            p += h * (r + f2 * vj)
            if sigma_h > 0.0:
                sg = 1.0 if vj > 0.0 else (-1.0 if vj < 0.0 else 0.0)
                fh += h * sigma_h * vj * (1.0 - fh / Fc * sg)
    return u_cmd, p_meas, p_rec, g_rec, fh_rec


def _stroke(t: np.ndarray, rng: np.random.Generator, peak_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Smooth multisine stroke s [m] with peak |s| = peak_m, and ds/dt [m/s]."""
    freqs = np.array([0.05, 0.09, 0.17, 0.31, 0.53, 0.97])
    amps = freqs ** -0.5
    phases = rng.uniform(0.0, 2.0 * math.pi, len(freqs))
    s, sdot = multisine(t, freqs, amps, phases)
    scale = peak_m / max(np.abs(s).max(), 1e-12)
    return s * scale, sdot * scale


def _pressure_targets(n: int, dt: float, rng: np.random.Generator, lo: float, hi: float,
                      hold_s=(0.2, 1.5)) -> np.ndarray:
    """Random steps between lo and hi [Pa], each held a random 0.2-1.5 s."""
    out = np.empty(n)
    i = 0
    while i < n:
        m = max(1, int(round(rng.uniform(*hold_s) / dt)))
        out[i:i + m] = rng.uniform(lo, hi)
        i += m
    return out


def actuator_data(effects=(), duration_s: float = 60.0, seed: int = 0, model=None,
                  n_actuators: int = 1, noise: bool = True, *, kp_V_per_bar: float = 2.0,
                  p_target_bar: tuple[float, float] = (1.5, 4.5),
                  noise_sd: Mapping[str, float] | None = None,
                  record_supply: bool = False) -> tuple[dict, dict]:
    """Simulated actuator record at 1 kHz: the identified model plus the injected ``effects``.

    Each actuator i (1..n_actuators) is a muscle whose stroke s(t) [m] follows
    a smooth multisine (0.05-1 Hz, peak 14 mm, as the platform moves it) and
    whose valve voltage is a sampled pressure loop
    u = clip(5 V + kp (p_target - p_measured) + u_ms, 2 V, 8 V), with p_target
    random steps in ``p_target_bar`` held 0.2-1.5 s and u_ms a 0.05 V
    multisine (0.3-15 Hz). The pressure [Pa, relative] integrates
    dp/dt = f1(u_valve, p) + f2(s, p) ds/dt (eqs. 4.17/4.20/4.21 of the model,
    explicit Euler at 0.1 ms) and the force is Q = g(s, p)
    (:meth:`ActuatorModel.force_at`, eq. 4.28) [N]. With no effects and
    ``noise=False`` the record obeys the model to the integration error.

    The default target range stays inside the identified pressure range of
    the models (p_min 0.8-1.0 bar, p_max 4.8 bar; above p_max the force grid
    is clamped).

    effects (names of :data:`ACTUATOR_EFFECTS`, parameters optional, each
    may take ``actuators=[...]`` to hit only some actuators):

    - ``transport_delay`` (``delay_s`` 0.012): the valve receives u(t - delay);
      the recorded u is the command.
    - ``valve_dynamics`` (``f_n_Hz`` 8, ``damping`` 0.7): the valve acts on u
      through a second-order low-pass.
    - ``hysteresis`` (``F_c_N`` 15, ``x_c_m`` 0.5 mm): Dahl friction F_h,
      dF_h/dt = sigma ds/dt (1 - F_h/F_c sgn(ds/dt)), sigma = F_c/x_c;
      Q = g(s, p) - F_h (it opposes the stroke, as the truth plant's braid
      friction: Q = spring - (F_muscle - H_s z_s), :mod:`platform_ctrl.plant`;
      truth ``F_h`` is the force it adds, -F_h).
    - ``drift`` (``offset_N`` 12, ``tau_s`` 40): the force sensor reads an
      extra offset_N (1 - exp(-t/tau_s)).
    - ``sensor_gain`` (``gain`` 1.04, ``offset_N`` 6): the force sensor reads
      gain Q + offset_N.
    - ``supply_variation`` (``amplitude`` 0.15, ``period_s`` 17): the filling
      rate (f1 > 0) is scaled by 1 + amplitude sin(2 pi t / period_s).

    noise (white Gaussian, 1 sigma, seeded by ``seed``): p 2 mbar, s 0.01 mm,
    Q 0.5 N, u none: it is the command (:data:`ACTUATOR_NOISE`; ``noise_sd`` overrides entries,
    SI: {"p": Pa, "s": m, "Q": N, "u": V}); the controller sees the noisy
    pressure. ``kp_V_per_bar``: the loop gain.

    model: None (actuator i uses ``actuator_i.toml``), an ActuatorModel (used
    for every actuator) or a sequence of n_actuators models.

    Returns ``(channels, truth)``: channels ``t`` [s] from 0, ``u{i}`` [V],
    ``p{i}`` [Pa], ``s{i}`` [m], ``Q{i}`` [N]; truth (NOT for the tool under
    test): the effects with their parameters and the actuators they hit, the
    model names, and per actuator the noiseless ``p``, ``s``, ``Q`` (the model's
    g(s, p) plus physical effects, before sensor effects), ``p_target`` [Pa]
    and ``F_h`` [N].
    """
    if not 1 <= n_actuators <= 6:
        raise InputError(f"n_actuators={n_actuators}: expected 1..6")
    if not duration_s > 0.0:
        raise InputError(f"duration_s={duration_s}: expected > 0")
    fx = parse_effects(effects, ACTUATOR_EFFECTS, extra=("actuators",))
    sd_all = _noise_levels(ACTUATOR_NOISE, noise_sd)
    if model is None:
        models = [default_actuator_model(i) for i in range(1, n_actuators + 1)]
    elif isinstance(model, ActuatorModel):
        models = [model] * n_actuators
    else:
        models = list(model)
        if len(models) != n_actuators:
            raise InputError(f"model: {len(models)} models given for {n_actuators} actuators")

    dt = 1.0 / ACTUATOR_RATE_HZ
    h = dt / ACTUATOR_SUBSTEPS
    n = int(round(duration_s * ACTUATOR_RATE_HZ))
    t = np.arange(n) * dt
    t_sub = np.arange(n * ACTUATOR_SUBSTEPS) * h
    rng = np.random.default_rng(seed)
    channels: dict[str, np.ndarray] = {"t": t}
    truth: dict = {"kind": "actuator", "effects": {}, "models": [m.name for m in models],
                   "rate_Hz": ACTUATOR_RATE_HZ, "seed": seed, "noise": noise, "actuators": {}}
    for name, par in fx.items():
        hit = [int(a) for a in par.get("actuators", range(1, n_actuators + 1))]
        if not hit or any(not 1 <= a <= n_actuators for a in hit):
            raise InputError(f"effects: {name}: actuators={hit}: expected numbers in 1..{n_actuators}")
        for key, val in par.items():
            if key == "actuators":
                continue
            ok = (isinstance(val, (int, float)) and math.isfinite(val)
                  and (key.startswith("offset") or (val >= 0.0 if key == "delay_s" else val > 0.0)))
            if not ok:
                raise InputError(f"effects: {name}: {key}={val!r}: expected a finite number"
                                 f"{'' if key.startswith('offset') else ' > 0'}")
        truth["effects"][name] = {**par, "actuators": hit}

    for i, mdl in enumerate(models, start=1):
        r = np.random.default_rng(rng.integers(2 ** 63))
        on = {name: par for name, par in truth["effects"].items() if i in par["actuators"]}
        s_sub, sdot_sub = _stroke(t_sub, r, 0.014)
        p_target = _pressure_targets(n, dt, r, p_target_bar[0] * 1e5, p_target_bar[1] * 1e5)
        fu = np.geomspace(0.3, 15.0, 8)
        u_extra, _ = multisine(t, fu, np.full(8, 0.05 / math.sqrt(8)), r.uniform(0, 2 * math.pi, 8))
        nz = {c: (r.normal(0.0, sd, n) if noise else np.zeros(n)) for c, sd in sd_all.items()}

        if mdl._grid is None:
            mdl._build_grid()
        s0g, dsg, p0g, dpg, Qg = mdl._grid
        vol_c = np.polynomial.polynomial.polyint(mdl.dVds_coef) * S_SCALE_M
        delay = on.get("transport_delay", {}).get("delay_s", 0.0)
        valve = on.get("valve_dynamics")
        hyst = on.get("hysteresis")
        supply = on.get("supply_variation")
        u_cmd, p_meas, p_true, g, fh = _simulate_actuator(
            ACTUATOR_SUBSTEPS, h, s_sub, sdot_sub, p_target, u_extra, nz["p"], float(p_target[0]),
            kp_V_per_bar / 1e5, 2.0, 8.0,
            np.ascontiguousarray(mdl.u_grid, float), np.ascontiguousarray(mdl.k, float),
            np.ascontiguousarray(mdl.l, float), np.ascontiguousarray(mdl.dVds_coef, float),
            np.ascontiguousarray(vol_c, float), float(mdl.V0), Qg, s0g, dsg, p0g, dpg,
            int(round(delay / h)), valve is not None,
            2.0 * math.pi * valve["f_n_Hz"] if valve else 0.0, valve["damping"] if valve else 0.0,
            supply["amplitude"] if supply else 0.0, supply["period_s"] if supply else 1.0,
            hyst["F_c_N"] / hyst["x_c_m"] if hyst else 0.0, hyst["F_c_N"] if hyst else 1.0)

        Q = g - fh           # the braid's friction opposes the stroke (the truth plant's -H_s z_s)
        Q_read = Q.copy()
        if "sensor_gain" in on:
            Q_read = on["sensor_gain"]["gain"] * Q_read + on["sensor_gain"]["offset_N"]
        if "drift" in on:
            Q_read += on["drift"]["offset_N"] * (1.0 - np.exp(-t / on["drift"]["tau_s"]))
        s = s_sub[::ACTUATOR_SUBSTEPS]
        # the project's convention (recorder export, identification records): row k holds the
        # command that was applied during the interval ending at t_k, i.e. u_cmd[k - 1]
        channels[f"u{i}"] = np.r_[u_cmd[0], u_cmd[:-1]] + nz["u"]
        channels[f"p{i}"] = p_meas
        channels[f"s{i}"] = s + nz["s"]
        channels[f"Q{i}"] = Q_read + nz["Q"]
        truth["actuators"][i] = {"p": p_true, "s": s, "Q": Q, "F_h": -fh, "p_target": p_target,
                                 "p_range_Pa": (float(p_true.min()), float(p_true.max())),
                                 "model_p_range_Pa": tuple(mdl.p_range)}
    if record_supply:
        # the rig's supply gauge (6 bar nominal), noise as the muscle pressures: the filling
        # rate follows it when supply_variation is on, and nothing in the model uses it
        sup = truth["effects"].get("supply_variation")
        wav = (1.0 + sup["amplitude"] * np.sin(2 * math.pi * t / sup["period_s"])) if sup else np.ones(n)
        channels["psup"] = 6e5 * wav + (rng.normal(0.0, sd_all["p"], n) if noise else 0.0)
    return channels, truth


# ====================================================================== vertebra

# the wrench path's facet force can jump by a few N where coal's witness point
# switches branches; there the translations settle next to the jump
MAX_FORCE_RESIDUAL_N = 20.0


def _force_residual(seg, q: np.ndarray, P_N: float) -> np.ndarray:
    """Tissue force on C5 plus the machine's force (0, 0, -P_N) [N] at q (the wrench path)."""
    R, p = seg.pose_from_q(q)
    r = seg.wrench(R, p)[:3]
    r[2] -= P_N
    return r


def _fd_jacobian(seg, q: np.ndarray, P_N: float, r0: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """d(force residual)/d(translations) [N/m] by forward differences."""
    Jm = np.empty((3, 3))
    for j in range(3):
        qj = q.copy()
        qj[j] += h
        Jm[:, j] = (_force_residual(seg, qj, P_N) - r0) / h
    return Jm


def _solve_translations(seg, rot: np.ndarray, P_N: float, x0: np.ndarray, jac: list | None = None,
                        tol_N: float = 1e-3, max_iter: int = 30) -> np.ndarray:
    """Disc joint q with rotations ``rot`` [rad] whose translations carry F_load = (0, 0, -P_N).

    Solves tissue force + load force = 0 for the three translations [m] from
    x0, on the same force path as the recorded load (:meth:`Segment.wrench`),
    by a chord Newton method with backtracking: the Jacobian (finite
    differences) is kept in ``jac[0]`` between calls and refreshed when a step
    fails. Where the force jumps it returns the best point (|r| below
    :data:`MAX_FORCE_RESIDUAL_N`, else :class:`SolverError`). The analytic
    tangent of ``static_residual`` is not used: it runs coal's precise query,
    which can report a spurious deep facet contact near edge contact.
    """
    jac = [None] if jac is None else jac
    q = np.concatenate([x0, rot])
    r = _force_residual(seg, q, P_N)
    nr = float(np.linalg.norm(r))
    fresh = False
    for _ in range(max_iter):
        if nr < tol_N:
            return q
        if jac[0] is None:
            jac[0], fresh = _fd_jacobian(seg, q, P_N, r), True
        dx = -np.linalg.solve(jac[0], r)
        alpha, accepted = 1.0, False
        for _ in range(8):
            q_try = q.copy()
            q_try[:3] += alpha * dx
            r_try = _force_residual(seg, q_try, P_N)
            n_try = float(np.linalg.norm(r_try))
            if n_try < (1.0 - 1e-4 * alpha) * nr:
                accepted = True
                break
            alpha *= 0.5
        if accepted:
            if alpha < 1.0 or n_try > 0.25 * nr:
                jac[0] = None                   # slow descent: refresh at the next step
            q, r, nr, fresh = q_try, r_try, n_try, False
        elif fresh:
            break                               # a fresh Jacobian cannot descend either
        else:
            jac[0] = None
    if nr > MAX_FORCE_RESIDUAL_N:
        raise SolverError(f"vertebra_data: translations not found at rotations {np.degrees(rot)} deg, "
                          f"compression {P_N} N (force residual {r} N)")
    return q            # at a jump of the facet force (coal's witness switches) |r| stays > tol


def _load_at(seg, q: np.ndarray) -> np.ndarray:
    """The static load on C5 that holds it at q: -Segment.wrench (F [N], M about K5 [Nm], K6 axes)."""
    R, p = seg.pose_from_q(q)
    return -seg.wrench(R, p)


def pose_from_displacement(d, params=None) -> tuple[np.ndarray, np.ndarray]:
    """(R_K6_K5, p_K6_K5 [m]) from a pose sample d = (x, y, z [m], phix, phiy, phiz [rad]).

    The inverse of :meth:`Segment.displacement` (the convention of the
    vertebra channels): p = r_K6_K5 + (x, y, z), R = Rx(phix) Ry(phiy) Rz(phiz) R0
    with the neutral pose r_K6_K5, R0 of the parameter set (default the thesis's).
    """
    from spinehil.core.spatial import bryant_matrix
    from vertebra_model.parameters import load_params
    params = load_params() if params is None else params
    d = np.asarray(d, dtype=float)
    return bryant_matrix(d[3:]) @ params.R_K6_K5, params.r_K6_K5 + d[:3]


def rotational_stiffness(seg, q_eq: np.ndarray, theta_deg: float = 4.0, P_N: float = 75.0) -> np.ndarray:
    """Secant rotational stiffness [Nm/rad] per K6 axis (x, y, z) at +-theta_deg from q_eq.

    Mean |M| of the load about each axis at a rotation of +theta and -theta
    (translations free under compression P_N), divided by theta.
    """
    th = math.radians(theta_deg)
    k = np.zeros(3)
    for a in range(3):
        m = 0.0
        for sgn in (1.0, -1.0):
            rot = q_eq[3:].copy()
            rot[a] += sgn * th
            q = _solve_translations(seg, rot, P_N, q_eq[:3].copy())
            m += abs(_load_at(seg, q)[3 + a])
        k[a] = m / 2.0 / th
    return k


def vertebra_data(effects=(), duration_s: float = 60.0, seed: int = 0, noise: bool = True, *,
                  amplitude_deg: float = 4.0, preload_N: tuple[float, float] = (25.0, 125.0),
                  noise_sd: Mapping[str, float] | None = None, segment=None) -> tuple[dict, dict]:
    """Simulated C5-C6 specimen test at 100 Hz: -Segment.wrench plus the injected ``effects``.

    The test (a spine tester with rotations under displacement control and
    free translations under force control): the three Bryant angles of the
    disc joint follow theta(t) = q_eq[3:] + a multisine per axis (lateral
    bending phix 0.11 + 0.43 Hz, flexion/extension phiy 0.10 + 0.50 Hz, axial
    rotation phiz 0.13 + 0.37 Hz, 3/4 and 1/4 of ``amplitude_deg`` each, so
    |theta - theta_eq| <= amplitude_deg, faded in over 2 s; phases seeded),
    where q_eq is the unloaded equilibrium (:func:`solve_equilibrium`, zero
    load). The three disc translations are solved at every sample so the
    machine's force is F = (0, 0, -P(t)): no shear, an axial compression
    P(t) [N] swinging sinusoidally across ``preload_N`` with a 23 s period
    (so a preload dependence is identifiable). Prescribing the translations
    too would jam the facets (hundreds of N of shear at 4 deg).

    Channels (SI), all about K5 in K6 axes:

    - ``t`` [s] from 0;
    - pose ``x, y, z`` [m]: origin of K5 in K6 minus its thesis neutral
      position r_K6_K5 = (-2.8, 0, 17.4) mm; ``phix, phiy, phiz`` [rad]: the
      Bryant angles (R = Rx Ry Rz) of R_K6_K5 R0^T, R0 = the neutral
      orientation Ry(-5.2 deg) (:meth:`Segment.displacement`; the angles equal
      the disc joint's q[3:]). The unloaded equilibrium is not the neutral
      pose (truth ``q_eq``).
    - load ``Fx, Fy, Fz`` [N], ``Mx, My, Mz`` [Nm]: the wrench the machine
      applies to C5, force in K6 axes, moment about the K5 origin in K6 axes,
      = -Segment().wrench(R_K6_K5, p_K6_K5, twist=None) (static tissue
      balance; compression is Fz < 0; +My flexion) plus effects.

    effects (names of :data:`VERTEBRA_EFFECTS`; theta = Bryant angles minus
    those of q_eq per axis, omega = d theta/dt, k = :func:`rotational_stiffness`
    per axis at 4 deg; each adds the tissue moment dM, so the load gains -dM):

    - ``stiffening`` (``fraction`` 0.25 at ``theta_ref_deg`` 4): dM = -k3 theta^3,
      k3 = fraction k / theta_ref^2.
    - ``creep`` (``fraction`` 0.3, ``tau_s`` 2): a Maxwell element (spring
      fraction k, dashpot fraction k tau_s) in parallel per axis.
    - ``preload_dependence`` (``fraction`` 0.2 at ``F_ref_N`` 100):
      dM = -c max(0, -Fz) theta, c = fraction k / F_ref (Fz the model's load).
    - ``viscous`` (``fraction`` 0.15 at ``f_ref_Hz`` 0.5): dM = -b omega,
      b = fraction k / (2 pi f_ref).
    - ``coulomb`` (``M_c_Nm`` 0.08, ``omega0_rad_s`` 0.01): dM = -M_c tanh(omega/omega0).
    - ``sensor_gain`` (``gain`` 1.05, ``offset_N`` 0.3, ``offset_Nm`` 0.02):
      the load cell reads gain W + offset on every component.

    noise (Gaussian, 1 sigma, seeded): load cell 0.2 N / 0.005 Nm, pose
    0.0002 mm / 0.0002 deg (:data:`VERTEBRA_NOISE`; ``noise_sd`` overrides
    entries, SI: {"force": N, "moment": Nm, "length": m, "angle": rad}). Note
    the segment's stiffness (~1e6 N/m in translation): the model's wrench at
    the noisy pose scatters ~5 N / ~0.08 Nm (1 sigma) around the record.
    ``segment``: a :class:`Segment` to use (default a new cylinder-facet one).

    Returns ``(channels, truth)``; truth (NOT for the tool under test): the
    effects with resolved coefficients (per axis x, y, z), ``k_rot`` [Nm/rad],
    ``q_eq``, the disc joint coordinates ``q`` (n x 6), the compression ``P``
    [N], the model's noiseless load ``W_model`` (n x 6) and the effects' added
    load ``W_effects`` (n x 6, before the sensor).
    """
    from vertebra_model.model import Segment
    from vertebra_model.statics import solve_equilibrium

    if not duration_s > 0.0:
        raise InputError(f"duration_s={duration_s}: expected > 0")
    fx = parse_effects(effects, VERTEBRA_EFFECTS)
    sd_all = _noise_levels(VERTEBRA_NOISE, noise_sd)
    seg = segment if segment is not None else Segment()
    rng = np.random.default_rng(seed)
    dt = 1.0 / VERTEBRA_RATE_HZ
    n = int(round(duration_s * VERTEBRA_RATE_HZ))
    t = np.arange(n) * dt

    q_eq = solve_equilibrium(seg, seg.load([0.0, 0.0, 0.0], [0.0, 0.0, 0.0])).q
    A = math.radians(amplitude_deg)
    freqs = ((0.11, 0.43), (0.10, 0.50), (0.13, 0.37))
    T_fade = 2.0
    w = np.where(t < T_fade, 0.5 * (1.0 - np.cos(math.pi * t / T_fade)), 1.0)
    dw = np.where(t < T_fade, 0.5 * math.pi / T_fade * np.sin(math.pi * t / T_fade), 0.0)
    theta = np.zeros((n, 3))
    omega = np.zeros((n, 3))
    for a in range(3):
        x, dx = multisine(t, freqs[a], (0.75 * A, 0.25 * A), rng.uniform(0.0, 2.0 * math.pi, 2))
        theta[:, a] = w * x
        omega[:, a] = dw * x + w * dx
    P_mid, P_amp = 0.5 * (preload_N[0] + preload_N[1]), 0.5 * (preload_N[1] - preload_N[0])
    P = P_mid + P_amp * np.sin(2.0 * math.pi * t / 23.0 + rng.uniform(0.0, 2.0 * math.pi))

    q = np.zeros((n, 6))
    W_model = np.zeros((n, 6))
    pose = np.zeros((n, 6))
    x_prev = q_eq[:3].copy()
    jac: list = [None]
    for i in range(n):
        q[i] = _solve_translations(seg, q_eq[3:] + theta[i], float(P[i]), x_prev, jac)
        x_prev = q[i, :3].copy()
        W_model[i] = _load_at(seg, q[i])
        pose[i] = seg.displacement(q[i])

    # ---------------------------------------------------------- effects on the tissues
    k_rot = rotational_stiffness(seg, q_eq, 4.0, P_mid)
    truth_fx: dict[str, dict] = {}
    dM = np.zeros((n, 3))                  # extra tissue moment on C5 [Nm], K6 axes
    for name, par in fx.items():
        res = dict(par)
        if name == "stiffening":
            k3 = par["fraction"] * k_rot / math.radians(par["theta_ref_deg"]) ** 2
            dM -= k3 * theta ** 3
            res["k3 [Nm/rad^3]"] = k3.tolist()
        elif name == "creep":
            km, tau = par["fraction"] * k_rot, par["tau_s"]
            a_ = math.exp(-dt / tau)
            e = np.zeros(3)                # Maxwell spring deflection [rad]
            m = np.zeros((n, 3))
            for i in range(1, n):
                e = a_ * e + tau * (1.0 - a_) * (theta[i] - theta[i - 1]) / dt
                m[i] = e
            dM -= km * m
            res["k_maxwell [Nm/rad]"] = km.tolist()
            res["b_maxwell [Nms/rad]"] = (km * tau).tolist()
        elif name == "preload_dependence":
            c = par["fraction"] * k_rot / par["F_ref_N"]
            dM -= c * np.maximum(0.0, -W_model[:, 2:3]) * theta
            res["c [Nm/(rad N)]"] = c.tolist()
        elif name == "viscous":
            b = par["fraction"] * k_rot / (2.0 * math.pi * par["f_ref_Hz"])
            dM -= b * omega
            res["b [Nms/rad]"] = b.tolist()
        elif name == "coulomb":
            dM -= par["M_c_Nm"] * np.tanh(omega / par["omega0_rad_s"])
        truth_fx[name] = res
    W_effects = np.zeros((n, 6))
    W_effects[:, 3:] = -dM                 # the machine balances the extra tissue moment
    W = W_model + W_effects
    if "sensor_gain" in fx:
        sg = fx["sensor_gain"]
        W = sg["gain"] * W + np.array([sg["offset_N"]] * 3 + [sg["offset_Nm"]] * 3)

    sd_w = np.array([sd_all["force"]] * 3 + [sd_all["moment"]] * 3)
    sd_p = np.array([sd_all["length"]] * 3 + [sd_all["angle"]] * 3)
    if noise:
        W = W + rng.normal(0.0, 1.0, (n, 6)) * sd_w
        pose = pose + rng.normal(0.0, 1.0, (n, 6)) * sd_p
    channels = {"t": t}
    for j, c in enumerate(("x", "y", "z", "phix", "phiy", "phiz")):
        channels[c] = pose[:, j].copy()
    for j, c in enumerate(("Fx", "Fy", "Fz", "Mx", "My", "Mz")):
        channels[c] = W[:, j].copy()
    truth = {"kind": "vertebra", "effects": truth_fx, "k_rot [Nm/rad]": k_rot.tolist(), "q_eq": q_eq,
             "q": q, "P": P, "theta": theta, "omega": omega, "W_model": W_model, "W_effects": W_effects,
             "rate_Hz": VERTEBRA_RATE_HZ, "seed": seed, "noise": noise}
    return channels, truth


# ====================================================================== files

# dimension -> (unit written, factor from SI, format)
PLATFORM_EFFECTS = {
    "viscous": {"b_N_s_per_m": 400.0, "b_Nm_s_per_rad": 4.0},      # joint friction felt at the TCP
    "sensor_gain": {"gain": 1.03, "offset_N": 1.5, "offset_Nm": 0.05},
}
PLATFORM_NOISE = {"s": 2e-7, "Q": 0.3, "force": 0.2, "moment": 0.01}   # m, N, N, Nm


def platform_data(effects=(), duration_s: float = 60.0, seed: int = 0, noise: bool = True) -> tuple[dict, dict]:
    """The platform with a six-axis load cell at the TCP, 100 Hz: a pose multisine (+-3 mm,
    +-2 deg, 0.05-0.9 Hz), leg forces a multisine about the weight-holding forces (+-120 N).

    Channels (SI): ``t``, ``s1..s6`` (strokes from IK), ``Q1..Q6`` (load cells), ``Fx..Mz``
    (the TCP wrench: J^-T Q minus the platform's weight, TCP, K0 axes, thesis 3.3), plus the
    injected effects of :data:`PLATFORM_EFFECTS` (``viscous``: the joints' friction, -b times
    the TCP twist; ``sensor_gain``: the load cell's gain and offset) and noise
    (:data:`PLATFORM_NOISE`). Returns (channels, truth)."""
    from platform_ctrl import kinetostatics as ks
    from platform_ctrl.geometry import load_platform
    fx = parse_effects(effects, PLATFORM_EFFECTS)
    g = load_platform()
    dt = 0.01
    n = int(round(duration_s / dt))
    t = np.arange(n) * dt
    rng = np.random.default_rng(seed)
    pose = np.zeros((n, 6))
    vel = np.zeros((n, 6))
    for j in range(6):
        amp = 3e-3 if j < 3 else math.radians(2.0)
        f = rng.uniform(0.05, 0.9, 3)
        pose[:, j], vel[:, j] = multisine(t, f, np.full(3, amp / 3), rng.uniform(0, 2 * math.pi, 3))
    S = np.empty((n, 6))
    Q = np.empty((n, 6))
    W = np.empty((n, 6))
    for k in range(n):
        R, p = ks.pose_matrix(np.r_[g.p_EE0 + pose[k, :3], pose[k, 3:]])
        S[k] = ks.inverse_kinematics(g, R, p) - g.rho_mid
        w_weight = g.weight_wrench(R, p)
        Q0 = ks.leg_forces(g, R, p, w_weight)
        Q[k] = Q0 + 120.0 * np.sin(2 * math.pi * (0.07 + 0.05 * np.arange(6)) * t[k] + np.arange(6))
        W[k] = ks.wrench_of_leg_forces(g, R, p, Q[k]) - w_weight
    # the twist in K0: translational rate and (small angles) the Bryant rates
    W_read = W.copy()
    if "viscous" in fx:
        b = fx["viscous"]
        W_read -= np.r_[[b["b_N_s_per_m"]] * 3, [b["b_Nm_s_per_rad"]] * 3] * vel
    if "sensor_gain" in fx:
        c = fx["sensor_gain"]
        W_read = c["gain"] * W_read + np.r_[[c["offset_N"]] * 3, [c["offset_Nm"]] * 3]
    nz = (lambda sd, shape: rng.normal(0.0, sd, shape)) if noise else (lambda sd, shape: np.zeros(shape))
    ch = {"t": t}
    for i in range(6):
        ch[f"s{i + 1}"] = S[:, i] + nz(PLATFORM_NOISE["s"], n)
        ch[f"Q{i + 1}"] = Q[:, i] + nz(PLATFORM_NOISE["Q"], n)
    for j, name in enumerate(("Fx", "Fy", "Fz", "Mx", "My", "Mz")):
        ch[name] = W_read[:, j] + nz(PLATFORM_NOISE["force" if j < 3 else "moment"], n)
    return ch, {"kind": "platform", "effects": fx, "pose": pose, "W_model": W}
