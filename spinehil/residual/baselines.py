"""The current models run on measured inputs: what each predicts, per output channel.

- ``actuator`` (thesis 4.3, the identified :class:`~platform_ctrl.actuator_model.ActuatorModel`
  of each actuator present): the pressure p_i from the measured valve voltage
  u_i and stroke s_i (eq. 4.21 integrated open loop from the first measured
  pressure), and the force Q_i = g(s_i, p_i) (eq. 4.28) from the measured
  stroke and pressure. The force is predicted from the *measured* pressure so
  that an effect on the gas side (valve, delay, supply) and one on the force
  side (sensor, hysteresis, drift) show in different channels.
- ``vertebra`` (thesis chapter 2, :class:`~vertebra_model.model.Segment`): the
  load on C5 from the measured pose, statics: W = -wrench of the tissues at
  the pose (about the K5 origin, K6 axes). Pose channels: displacement of C5
  from the thesis neutral pose, ``x y z`` [m] of the K5 origin in K6 axes and
  ``phix phiy phiz`` Bryant angles [rad] (``Segment.displacement``).
- ``platform`` (thesis 3.3): the TCP wrench from the six leg forces at the pose
  from forward kinematics of the strokes, Q = J^T w inverted: w = J^-T Q minus
  the platform's weight (TCP, K0 axes), against the measured TCP wrench.

Each :class:`Baseline` gives, per output channel, the prediction and the
context an effect needs (its own-axis displacement x and velocity v, the
prediction, the time), the signals the generic detectors scan, and for the
actuator's pressure a re-simulation with a transformed valve input.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from platform_ctrl import IDENTIFIED_DIR
from spinehil.core.errors import InputError
from spinehil.residual.data import POSE, WRENCH, Dataset



def smooth_derivative(x: np.ndarray, dt: float) -> np.ndarray:
    """d/dt of a sampled signal [unit/s]: Savitzky-Golay (quadratic, ~20 ms, at least 7 samples)."""
    from scipy.signal import savgol_filter
    w = max(7, int(round(0.02 / dt)) | 1)
    return savgol_filter(x, w, 2, deriv=1, delta=dt)


def smooth(x: np.ndarray, dt: float, window_s: float = 0.02) -> np.ndarray:
    """Savitzky-Golay smoothing (quadratic, ``window_s``, at least 7 samples), no lag."""
    from scipy.signal import savgol_filter
    return savgol_filter(x, max(7, int(round(window_s / dt)) | 1), 2)


# The stroke enters the pressure's prediction (eq. 4.21) through ds/dt: a 20 ms window left
# its 10 um noise as ~0.25 x the pressure sensor's noise, coloured by the valve's pole
# (a null record at RMS 1.07 x noise, Ljung-Box p 1e-83); 50 ms: 1.01 x; 100 ms biased the
# 0.4 s stroke transitions (1.08 x). Measured on the benchmark's null step record.
STROKE_WINDOW_S = 0.05


def smooth_loo(x: np.ndarray, dt: float) -> np.ndarray:
    """Leave-one-out smoothing [unit of x]: at each sample the quadratic least-squares fit to its
    neighbours (~20 ms, at least 7 samples) WITHOUT the sample itself, evaluated there.

    Why: the features of an effect are built from measured inputs whose noise also
    enters the residual (through the model's stiffness); a feature that shares the
    current sample's noise "explains" it (errors in variables: a pure-noise prediction
    regressed on itself looks like a sensor gain of -1). Without the centre sample the
    feature is uncorrelated with that noise.
    """
    w = max(7, int(round(0.02 / dt)) | 1)
    h = w // 2
    k = np.array([j for j in range(-h, h + 1) if j != 0], float)
    A = np.stack([np.ones_like(k), k, k * k], axis=1)
    c = np.linalg.pinv(A)[0]                       # value of the fit at offset 0
    coef = np.zeros(w)
    coef[[j + h for j in range(-h, h + 1) if j != 0]] = c
    xp = np.pad(np.asarray(x, float), h, mode="reflect", reflect_type="odd")
    return np.convolve(xp, coef[::-1], mode="valid")


@dataclass
class Output:
    """One output channel: measured y, predicted yhat (SI), unit for people, and context."""

    name: str
    y: np.ndarray
    yhat: np.ndarray
    unit: str                       # the report's unit (N, Nm, bar)
    scale: float                    # SI -> report unit factor
    x: np.ndarray                   # own-axis displacement from the reference [m or rad]
    v: np.ndarray                   # its rate [m/s or rad/s]
    group: str                      # pressure | force | moment
    resim: Callable | None = None   # transform of the valve input -> new yhat (pressure only)
    actuator: int | None = None
    yfeat: np.ndarray | None = None # the prediction from leave-one-out smoothed inputs (features)


@dataclass
class Baseline:
    kind: str
    t: np.ndarray
    dt: float
    outputs: dict[str, Output]
    signals: dict[str, np.ndarray] = field(default_factory=dict)   # for the generic detectors
    load: np.ndarray | None = None          # axial compression on the specimen [N] (vertebra)
    # the model is nonlinear at the inputs' noise scale (contacts): input noise biases it,
    # so channels whose prediction noise dominates are not searched (analysis.EIV_RATIO)
    eiv_sensitive: bool = False
    model_files: list[str] = field(default_factory=list)
    # what the element-level hypotheses need (the model objects, the smoothed inputs):
    # spinehil.residual.space builds the model's sensitivities from it
    info: dict = field(default_factory=dict)


def build(kind: str, data: Dataset, models: str | Path | None = None, facets: str = "cylinder") -> Baseline:
    """The ``kind`` model on ``data`` (``models``: a folder of actuator_N.toml or one file)."""
    if kind == "actuator":
        return _actuator(data, models)
    if kind not in ("vertebra", "platform"):
        raise InputError(f"--model {kind!r}: expected actuator, platform or vertebra")
    base = _vertebra(data, facets) if kind == "vertebra" else _platform(data)
    if models:                                  # an augmented model written by spinehil residual
        from spinehil.residual.augmented import apply_output, check_kind, load_augmentation
        check_kind(models, kind)
        aug = load_augmentation(models) or {}
        for ch, a in aug.items():
            if ch not in base.outputs:
                raise InputError(f"{models}: augments channel {ch!r}, which the {kind} model has not")
            o = base.outputs[ch]
            new = apply_output(a["output"], o.yhat, {"t": base.t, "dt": base.dt, "x": o.x, "v": o.v,
                                                     "load": base.load, "resim": None, "yfeat": o.yfeat})
            o.yfeat = o.yfeat + (new - o.yhat)
            o.yhat = new
        base.model_files.append(str(models))
    return base


# ------------------------------------------------------------------ actuator

def actuator_model_file(models: str | Path | None, i: int) -> Path:
    base = Path(models) if models else IDENTIFIED_DIR
    f = base if base.is_file() else base / f"actuator_{i}.toml"
    if not f.exists():
        raise InputError(f"no actuator model for actuator {i}: {f} does not exist "
                         f"(spinehil identify writes it)")
    return f


def load_actuator_model(models, i: int):
    """The identified model of actuator i, and the augmentation saved with it (if any)."""
    from platform_ctrl.actuator_model import ActuatorModel
    from spinehil.residual.augmented import load_augmentation
    f = actuator_model_file(models, i)
    return ActuatorModel.load(f), load_augmentation(f), f


def _actuator(data: Dataset, models) -> Baseline:
    from spinehil.residual.augmented import apply_input, apply_output
    t, dt = data.t, data.dt
    outs: dict[str, Output] = {}
    sig: dict[str, np.ndarray] = {"t": t}
    files = []
    info: dict = {}
    for i in data.actuators:
        m, aug, f = load_actuator_model(models, i)
        files.append(str(f))
        u, s, p, Q = data[f"u{i}"], data[f"s{i}"], data[f"p{i}"], data[f"Q{i}"]
        sdot = smooth_derivative(s, dt)   # (a symmetric derivative: no weight on the sample itself)
        s_smooth = smooth(s, dt, STROKE_WINDOW_S)   # the stroke's noise would enter eq. 4.21 through ds/dt
        s_loo = smooth_loo(s, dt)
        base_transforms = aug.get(f"p{i}", {}).get("input", []) if aug else []

        # row k of u holds the command applied during the interval ending at t_k (recorder
        # export, identification records); eq. 4.21 steps from t_k with the next row's
        u_next = np.r_[u[1:], u[-1]]

        def resim(transforms, m=m, u=u_next, s=s_smooth, p0=p[0], base=tuple(base_transforms)):
            # ("model", ((name, factor), ...)) entries scale identified parameters (space.ACTUATOR_PARAMS)
            mod = [dict(tr[1]) for tr in transforms if tr[0] == "model"]
            rest = [tr for tr in transforms if tr[0] != "model"]
            mm = m
            if mod:
                from spinehil.residual.space import modified_actuator
                mm = modified_actuator(m, mod)
            uu, gain = apply_input(list(base) + rest, u, dt, data.ch)
            return mm.predict_pressure(uu, s, p0, dt, f1_gain=gain)

        phat = resim([])
        Qhat = m.force_series(s, p)
        Qfeat = m.force_series(s_loo, smooth_loo(p, dt))
        if aug:
            phat = apply_output(aug.get(f"p{i}", {}).get("output", []), phat, _ctx(t, s_loo, sdot, phat, phat))
            Q_model = Qhat
            Qhat = apply_output(aug.get(f"Q{i}", {}).get("output", []), Qhat, _ctx(t, s_loo, sdot, Qhat, Qfeat))
            Qfeat = Qfeat + (Qhat - Q_model)
        # features see the leave-one-out smoothed stroke and pressure (smooth_loo)
        outs[f"p{i}"] = Output(f"p{i}", p, phat, "bar", 1e-5, s_loo, sdot, "pressure", resim, i, phat)
        outs[f"Q{i}"] = Output(f"Q{i}", Q, Qhat, "N", 1.0, s_loo, sdot, "force", None, i, Qfeat)
        info[i] = {"model": m, "s_loo": s_loo, "p_loo": smooth_loo(p, dt)}
        sig.update({f"u{i}": u, f"s{i}": s, f"ds{i}/dt": sdot, f"p{i}": p,
                    f"dp{i}/dt": smooth_derivative(p, dt)})
    if "psup" in data.ch:
        sig["psup"] = data["psup"]
    return Baseline("actuator", t, dt, outs, sig, model_files=files, info={"actuators": info})


def _ctx(t, x, v, yhat, yfeat) -> dict:
    return {"t": t, "dt": float(t[1] - t[0]), "x": x, "v": v, "yhat": yhat, "yfeat": yfeat, "resim": None}


# ------------------------------------------------------------------ vertebra

def _vertebra(data: Dataset, facets: str) -> Baseline:
    from vertebra_model.model import Segment
    from spinehil.core.spatial import bryant_matrix
    from vertebra_model.statics import solve_equilibrium
    seg = Segment(facets=facets)
    # The prediction sees the raw pose, so that its noise stays white in the residual (the
    # noise level is estimated as if it were; a smoothed pose gives coloured noise, which the
    # search then "explains"); docs/residual.md, "Errors in variables".
    d = np.stack([data[c] for c in POSE], axis=1)
    r0 = seg.params.r_K6_K5
    def wrench(dk):
        R = bryant_matrix(dk[3:]) @ seg.R0
        return -seg.wrench(np.ascontiguousarray(R), dk[:3] + r0)

    W = np.array([wrench(dk) for dk in d])
    d_loo = np.stack([smooth_loo(c, data.dt) for c in d.T], axis=1)
    W_feat = np.array([wrench(dk) for dk in d_loo])
    eq = solve_equilibrium(seg, seg.load(np.zeros(3), np.zeros(3)))
    d0 = seg.displacement(eq.q)                           # the unloaded pose: the reference
    outs = {}
    sig = {"t": data.t}
    for j, (w, pc) in enumerate(zip(WRENCH, POSE)):
        x = d_loo[:, j] - d0[j]                   # features: leave-one-out smoothed (smooth_loo)
        v = smooth_derivative(d[:, j], data.dt)
        grp = "force" if j < 3 else "moment"
        outs[w] = Output(w, data[w], W[:, j], "N" if j < 3 else "Nm", 1.0, x, v, grp, yfeat=W_feat[:, j])
        sig[pc] = d[:, j]
        sig[f"d{pc}/dt"] = v
    sig["Fz"] = data["Fz"]
    return Baseline("vertebra", data.t, data.dt, outs, sig, load=np.maximum(0.0, -data["Fz"]),
                    model_files=[f"vertebra_model (facets {facets})"], eiv_sensitive=True,
                    info={"segment": seg, "d_loo": d_loo, "W_feat": W_feat})


# ------------------------------------------------------------------ platform

def _platform(data: Dataset) -> Baseline:
    from platform_ctrl import kinetostatics as ks
    from platform_ctrl.geometry import load_platform
    g = load_platform()
    s = np.stack([data[f"s{i}"] for i in range(1, 7)], axis=1)
    Q = np.stack([data[f"Q{i}"] for i in range(1, 7)], axis=1)
    W = np.empty((len(s), 6))
    pose = np.empty((len(s), 6))
    R, p = np.eye(3), g.p_EE0.copy()
    M = np.empty((len(s), 6, 6))               # wrench per unit leg force: column i of J^-T
    Rs, ps = np.empty((len(s), 3, 3)), np.empty((len(s), 3))
    eye = np.eye(6)
    for k in range(len(s)):
        R, p, _ = ks.forward_kinematics(g, g.rho_mid + s[k], R, p)
        for i in range(6):
            M[k, :, i] = ks.wrench_of_leg_forces(g, R, p, eye[i])
        W[k] = M[k] @ Q[k] - g.weight_wrench(R, p)
        pose[k] = ks.pose_vector(R, p)
        Rs[k], ps[k] = R, p
    pose[:, :3] -= g.p_EE0
    outs, sig = {}, {"t": data.t}
    for j, (w, pc) in enumerate(zip(WRENCH, POSE)):
        v = smooth_derivative(pose[:, j], data.dt)
        outs[w] = Output(w, data[w], W[:, j], "N" if j < 3 else "Nm", 1.0, smooth_loo(pose[:, j], data.dt), v,
                         "force" if j < 3 else "moment", yfeat=smooth_loo(W[:, j], data.dt))
        sig[pc] = pose[:, j]
        sig[f"d{pc}/dt"] = v
    for i in range(6):
        sig[f"Q{i + 1}"] = Q[:, i]
    Q_loo = np.stack([smooth_loo(Q[:, i], data.dt) for i in range(6)], axis=1)
    s_loo = np.stack([smooth_loo(s[:, i], data.dt) for i in range(6)], axis=1)
    return Baseline("platform", data.t, data.dt, outs, sig, model_files=["platform_ctrl geometry (FK, J^T)"],
                    info={"geometry": g, "M": M, "R": Rs, "p": ps, "Q_loo": Q_loo, "s_loo": s_loo})
