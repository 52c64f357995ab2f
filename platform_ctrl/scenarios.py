"""The thesis's force-control experiments on the simulated rig, and their metrics.

Scenarios (where the thesis is silent the choice and its reasons are in docs/actuator_notes.md,
"Scenarios"):

| name | rig | target |
|---|---|---|
| actuator_sine80_plus200 | test bed, s = -20 mm | 200 + 150 sin(2 pi t / 80 s) N, 80 s (Fig. 4.31) |
| actuator_sine80_minus200 | test bed, s = 0 | -200 + 150 sin(2 pi t / 80 s) N, 80 s (Fig. 4.32) |
| actuator_triangle | test bed, s = 0 | triangle +-200 N, period 20 s, 60 s (Fig. 4.34) |
| actuator_steps200 | test bed, s = 0 | 0 -> +200 -> 0 -> -200 -> 0 N, 8 s each (Fig. 4.35) |
| actuator_sine1hz | test bed, s = 0 | 100 sin(2 pi t) N, 10 s (the thesis could not) |
| platform_steps_dT{0.5,2,6} | platform on the shaft | F_x, then F_x and F_y, then all three = -40 N, 40 s each (Fig. 5.6, Table 5.1) |
| platform_torque_dT2 | platform on the shaft | M_x, then M_x, M_y, then all three = 2 Nm (Fig. 5.8) |

The thesis controller gets the platform targets as PT1 outputs with the
run's dT (5.3) and uses that dT in eq. 4.39 with K_P = 0.004, K_I = 0.03; on
the test bed it uses the Table 4.4 schedule at 100 Hz. The improved
controller runs at 1 kHz on the ideal targets, previewed by its lead time.
Every metric is taken on the sampled (measured) forces against the ideal
target, as the thesis's figures; the true forces are reported beside them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from platform_ctrl import kinetostatics as ks
from platform_ctrl import muscle as mu
from platform_ctrl.actuator_model import ActuatorModel
from platform_ctrl.control import Guard, ImprovedController, Limits, PlatformForceControl, ThesisController
from platform_ctrl.plant import Effects, PlatformRig, TestBed
from spinehil.core.errors import InputError
from spinehil.core.progress import bar

LEAD_IN_S = 3.0          # settle on the first target before t = 0 (not scored)
SAMPLE_S = 1e-3


@dataclass
class Scenario:
    name: str
    rig: str                                   # "actuator" or "platform"
    duration: float                            # [s]
    target: Callable[[float], np.ndarray]      # ideal target at t: (1,) leg force [N] or (6,) wrench
    steps: list[float] = field(default_factory=list)   # step instants [s]
    stroke: float = 0.0                        # test-bed stroke [m]
    dT: float | None = None                    # thesis dT on the platform [s]
    thesis_figures: dict = field(default_factory=dict)  # the thesis's numbers, for the report


def _sine(offset, amp, period):
    return lambda t: np.array([offset + amp * math.sin(2 * math.pi * t / period)])


def _triangle(amp, period):
    def f(t):
        x = (t / period) % 1.0
        return np.array([amp * (4 * x - 1 if x < 0.5 else 3 - 4 * x)])
    return f


def _piecewise(times, values, width):
    def f(t):
        v = values[0]
        for tk, vk in zip(times, values[1:]):
            if t >= tk:
                v = vk
        return np.array(v, dtype=float).reshape(width)
    return f


def scenarios(short: bool = False) -> dict[str, Scenario]:
    """All scenarios; ``short`` scales the holds and periods down for the test suite."""
    k = 0.1 if short else 1.0
    out = {}
    out["actuator_sine80_plus200"] = Scenario(
        "actuator_sine80_plus200", "actuator", 80 * k, _sine(200.0, 150.0, 80 * k), stroke=-0.02,
        thesis_figures={"max_error_N": 3.0})
    out["actuator_sine80_minus200"] = Scenario(
        "actuator_sine80_minus200", "actuator", 80 * k, _sine(-200.0, 150.0, 80 * k), stroke=0.0,
        thesis_figures={"max_error_N": 3.0})
    out["actuator_triangle"] = Scenario(
        "actuator_triangle", "actuator", 60 * k, _triangle(200.0, 20 * k), stroke=0.0,
        thesis_figures={"max_error_N": 5.0})
    hold = 8.0 * (0.5 if short else 1.0)
    st = [0.0, hold, 2 * hold, 3 * hold]
    out["actuator_steps200"] = Scenario(
        "actuator_steps200", "actuator", 4 * hold, _piecewise(st, [0.0, 200.0, 0.0, -200.0, 0.0], 1),
        steps=st, thesis_figures={"max_error_N": 100.0, "note": "transient errors of 50 % of the step"})
    out["actuator_sine1hz"] = Scenario(
        "actuator_sine1hz", "actuator", 10.0 * (0.3 if short else 1.0), _sine(0.0, 100.0, 1.0),
        thesis_figures={"note": "not attempted in the thesis"})
    hold = 40.0 * (0.1 if short else 1.0)
    st = [0.0, hold, 2 * hold]
    F = -40.0
    wrench_steps = [[0] * 6, [F, 0, 0, 0, 0, 0], [F, F, 0, 0, 0, 0], [F, F, F, 0, 0, 0]]
    table_5_1 = {0.5: (5.6, 22.0, 0.69), 2.0: (4.4, 27.0, 0.77), 6.0: (0.0, 30.0, 0.49)}
    for dT, (os_, ts, sse) in table_5_1.items():
        name = f"platform_steps_dT{dT:g}"
        out[name] = Scenario(name, "platform", 3 * hold, _piecewise(st, wrench_steps, 6), steps=st, dT=dT,
                             thesis_figures={"overshoot_N": os_, "settling_s": ts, "steady_state_error_N": sse})
    M = 2.0
    torque_steps = [[0] * 6, [0, 0, 0, M, 0, 0], [0, 0, 0, M, M, 0], [0, 0, 0, M, M, M]]
    out["platform_torque_dT2"] = Scenario(
        "platform_torque_dT2", "platform", 3 * hold, _piecewise(st, torque_steps, 6), steps=st, dT=2.0,
        thesis_figures={"overshoot_N": 2.5, "settling_s": 20.0})
    return out


# ------------------------------------------------------------------ running one scenario

@dataclass
class Run:
    """Time histories of one scenario run (SI); rows are samples, columns actuators."""

    scenario: str
    controller: str
    t: np.ndarray
    target_ideal: np.ndarray       # leg-force targets of the ideal input [N]
    target_cmd: np.ndarray         # what the controller was given [N]
    Q: np.ndarray                  # measured
    Q_true: np.ndarray
    p: np.ndarray
    u: np.ndarray
    events: list


def _make_controller(name: str, models: list[ActuatorModel], scn: Scenario):
    if name == "thesis":
        if scn.rig == "platform":
            return ThesisController(models, dt=0.01, gains=(0.004, 0.03), dT=scn.dT)
        return ThesisController(models, dt=0.01)
    if name == "improved":
        return ImprovedController(models, dt=0.001)
    raise InputError(f"controller {name!r}: expected thesis or improved")


def run_scenario(scn: Scenario, controller: str, models: list[ActuatorModel], effects: Effects = Effects(),
                 seed: int = 0, progress: bool = False, truth: dict | None = None, sensor_error=None,
                 calibration=None, lead_s: float | None = None, on_sample=None) -> Run:
    """Simulate one scenario with one controller on the truth plant (1 ms samples).

    ``truth``: the truth plant's parameters (default its file); ``sensor_error``: a
    :class:`~platform_ctrl.calibration.Calibration` the rig's sensors read through;
    ``calibration``: the one the controller corrects its samples with; ``lead_s`` [s]: the
    improved controller's target preview (:class:`~platform_ctrl.control.ImprovedGains`
    ``lead``; e.g. a valve-input delay the residual analysis found); ``on_sample(t, u,
    meas)``: called with each sample as the rig measured it."""
    n = 1 if scn.rig == "actuator" else 6
    if len(models) != n:
        raise InputError(f"{scn.name}: needs {n} actuator model(s), got {len(models)}")
    if scn.rig == "actuator":
        rig = TestBed(1, s_set=scn.stroke, truth=truth, effects=effects, seed=seed)
        g = None
    else:
        rig = PlatformRig(truth=truth, effects=effects, seed=seed)
        g = rig.g
    plant = rig
    if sensor_error is not None:
        from platform_ctrl.calibration import MiscalibratedRig
        rig = MiscalibratedRig(plant, sensor_error.first(n))
    cal = calibration.first(n) if calibration is not None else None
    correct = cal.corrector() if cal is not None else (lambda m: m)
    valve = cal.valve_command if cal is not None else (lambda u: u)
    if lead_s is None and cal is not None and cal.lead_s > 0:
        lead_s = cal.lead_s
    ctrl = _make_controller(controller, models, scn)
    if lead_s is not None and isinstance(ctrl, ImprovedController):
        from dataclasses import replace
        ctrl.g = replace(ctrl.g, lead=float(lead_s))
    # the test bed clamps the muscle at its set stroke (thesis 4.4: -20 mm for Fig. 4.34): its guard
    # bounds the stroke 1.5 mm about that, the platform's guard 1 mm inside the legs' end stops
    limits = Limits(stroke=abs(scn.stroke) + 0.0015) if scn.rig == "actuator" else Limits()
    guard = Guard(models, limits, expect_noise=effects.sensors)
    pfc = PlatformForceControl(g, ctrl, guard) if g is not None else None
    n_ctrl = max(1, int(round(ctrl.dt / SAMPLE_S)))
    lead = getattr(getattr(ctrl, "g", None), "lead", 0.0)
    N0 = int(round(LEAD_IN_S / SAMPLE_S))
    N = N0 + int(round(scn.duration / SAMPLE_S))
    rec = {k: np.zeros((N, n)) for k in ("ideal", "cmd", "Q", "Qt", "p", "u")}
    t_arr = (np.arange(N) - N0 + 1) * SAMPLE_S
    R, pos = np.eye(3), (g.p_EE0 if g is not None else None)
    # start each muscle at the truth pressure of the first target (a rig brought up to it)
    first = scn.target(-LEAD_IN_S if scn.steps else 0.0)
    Q0 = first if g is None else ks.leg_forces(g, R, pos, first)
    for i in range(n):
        mp_i = _truth_muscle(rig, i)
        rig.X[i, 4] = mu.pressure_for_force(mp_i, float(rig.truth()["s"][i]), float(Q0[i])) + 101325.0
    meas = correct(rig.measure())
    u = np.array([5.0] * n)
    pb = bar(total=N, desc=f"{scn.name} [{controller}]", unit="ms", show=progress)
    pt1 = np.array(Q0, float)
    report_every = max(1, N // 200)
    for kk in range(N):
        t = (kk - N0) * SAMPLE_S
        # step scenarios hold their initial value before t = 0; the others their t = 0 value
        x_ideal = scn.target(t if scn.steps else max(t, 0.0))
        x_lead = scn.target(t + lead if scn.steps else max(t + lead, 0.0))
        if pfc is not None:
            pfc.pose(t, meas)
            F_ideal, F_lead = pfc.leg_targets(x_ideal), pfc.leg_targets(x_lead)
        else:
            F_ideal, F_lead = x_ideal, x_lead
        if controller == "thesis" and scn.dT is not None:
            pt1 += SAMPLE_S / scn.dT * (F_ideal - pt1)       # PT1 targets (5.3)
            F_cmd = pt1.copy()
        else:
            F_cmd = F_ideal
        if kk % n_ctrl == 0:
            if controller == "improved":
                u_new = valve(ctrl.step(t, meas, F_cmd, F_lead))
            else:
                u_new = valve(ctrl.step(t, meas, F_cmd))
            u, _ = guard.filter(t, meas, F_cmd, u_new)
        raw = rig.step(u)
        if on_sample is not None:
            on_sample(t + SAMPLE_S, u, raw)
        meas = correct(raw)
        rec["ideal"][kk], rec["cmd"][kk] = F_ideal, F_cmd
        rec["Q"][kk], rec["Qt"][kk], rec["p"][kk], rec["u"][kk] = meas.Q, rig.Q, meas.p, u
        if kk % report_every == 0:
            pb.update(report_every)
    pb.close()
    return Run(scn.name, controller, t_arr, rec["ideal"], rec["cmd"], rec["Q"], rec["Qt"], rec["p"], rec["u"],
               list(guard.events))


def _truth_muscle(rig, i: int) -> mu.MuscleParams:
    """The i-th actuator's truth characteristic (with its spread) as MuscleParams."""
    P = rig.P[i]
    S = np.array([-0.02, 0.0, 0.02])
    A = P[0] + S * (P[1] + S * P[2])
    p0 = P[3] + S * (P[4] + S * P[5])
    return mu.MuscleParams(tuple(A), tuple(p0), P[6], P[7], P[8], P[9])


# ------------------------------------------------------------------ metrics

def flow_limited_rise(scn: Scenario, run: Run, effects: Effects, seed: int) -> list[np.ndarray]:
    """Per step, per actuator: the plant's fastest 10-90 % rise [s] with the valve wide open
    (10 V to raise the pressure, 0 V to lower it) from the previous steady target."""
    out = []
    n = run.Q.shape[1]
    for ts in scn.steps:
        i0 = int(np.searchsorted(run.t, ts))
        before = run.target_ideal[max(i0 - 2, 0)]
        after = run.target_ideal[min(i0 + 5, len(run.t) - 1)]
        tb = TestBed(n, s_set=0.0 if scn.rig == "platform" else scn.stroke, effects=effects, seed=seed)
        s_now = tb.truth()["s"]
        for i in range(n):
            tb.X[i, 4] = mu.pressure_for_force(_truth_muscle(tb, i), float(s_now[i]), float(before[i])) + 101325.0
        dQ = after - before
        u = np.where(dQ < 0, 10.0, 0.0)            # pulling harder needs pressure
        rise = np.full(n, np.nan)
        t10 = np.full(n, np.nan)
        for k in range(5000):
            tb.step(u)
            Q = tb.Q
            frac = np.where(np.abs(dQ) > 1e-9, (Q - before) / np.where(dQ == 0, 1, dQ), 1.0)
            t10 = np.where(np.isnan(t10) & (frac >= 0.1), (k + 1) * SAMPLE_S, t10)
            rise = np.where(np.isnan(rise) & (frac >= 0.9), (k + 1) * SAMPLE_S - t10, rise)
            if not np.any(np.isnan(rise)):
                break
        rise[np.abs(dQ) < 1e-6] = np.nan
        out.append(rise)
    return out


RECORD_AVERAGE = 11      # samples: centred ~10 ms means, like the thesis's filtered 100 Hz record


def recorded(Q: np.ndarray) -> np.ndarray:
    """The measured force as a filtered 100 Hz record holds it (the thesis filtered its
    signals, 4.3.1): a centred 11-sample (10 ms) moving mean of the 1 kHz samples (offline,
    so without delay; it attenuates a 1 Hz sine by 0.02 %)."""
    k = RECORD_AVERAGE
    c = np.cumsum(np.vstack([np.zeros((1, Q.shape[1])), Q]), axis=0)
    out = Q.copy()
    h = k // 2
    out[h:len(Q) - k + h + 1] = (c[k:] - c[:-k]) / k
    return out


def _step_metrics(run: Run, scn: Scenario, band: float):
    """Per step and actuator: overshoot [N], settling [s], steady-state error [N], rise [s],
    on the recorded (10 ms mean) measured force against the ideal step."""
    t, Q, ideal = run.t, recorded(run.Q), run.target_ideal
    ends = scn.steps[1:] + [scn.duration]
    res = []
    for ts, te in zip(scn.steps, ends):
        sl = (t >= ts) & (t < te)
        i0 = int(np.searchsorted(t, ts))
        before = ideal[max(i0 - 2, 0)]
        after = ideal[min(i0 + 5, len(t) - 1)]
        dQ = after - before
        sgn = np.sign(dQ)
        e = Q[sl] - after
        over = np.maximum(0.0, np.max(e * sgn, axis=0)) * (np.abs(dQ) > 1e-6)
        tt = t[sl] - ts
        outside = np.abs(e) > band
        settle = np.array([tt[np.nonzero(outside[:, j])[0][-1]] + SAMPLE_S if outside[:, j].any() else 0.0
                           for j in range(Q.shape[1])])
        tail = tt >= 0.75 * (te - ts)
        sse = np.abs(np.mean(e[tail], axis=0))
        frac = (Q[sl] - before) / np.where(np.abs(dQ) > 1e-9, dQ, 1.0)
        rise = np.full(Q.shape[1], np.nan)
        for j in range(Q.shape[1]):
            if abs(dQ[j]) < 1e-6:
                continue
            a10 = np.nonzero(frac[:, j] >= 0.1)[0]
            a90 = np.nonzero(frac[:, j] >= 0.9)[0]
            if len(a10) and len(a90):
                rise[j] = tt[a90[0]] - tt[a10[0]]
        res.append({"step_s": ts, "delta_N": dQ.tolist(), "overshoot_N": over, "settling_s": settle,
                    "steady_state_error_N": sse, "rise_s": rise})
    return res


def metrics(scn: Scenario, run: Run, effects: Effects, seed: int) -> dict:
    """The metrics M of one run (see module docstring); None where a metric does not apply."""
    ev = run.t >= 0.0
    err_raw = run.Q[ev] - run.target_ideal[ev]
    err = recorded(run.Q)[ev] - run.target_ideal[ev]
    err_true = run.Q_true[ev] - run.target_ideal[ev]
    m = {"rms_error_N": float(np.sqrt(np.mean(err ** 2))), "max_error_N": float(np.abs(err).max()),
         "max_error_raw_N": float(np.abs(err_raw).max()),
         "true_rms_error_N": float(np.sqrt(np.mean(err_true ** 2))),
         "true_max_error_N": float(np.abs(err_true).max()),
         "overshoot_N": None, "settling_s": None, "steady_state_error_N": None, "flow_limited_rise_s": None,
         "safe_state_events": [f"t = {t:.3f} s: {why}" for t, why in run.events]}
    if scn.steps:
        band = 1.0 if scn.rig == "platform" else 0.02 * 200.0
        st = _step_metrics(run, scn, band)
        fl = flow_limited_rise(scn, run, effects, seed)
        ov = np.array([s["overshoot_N"] for s in st])
        se = np.array([s["settling_s"] for s in st])
        ss = np.array([s["steady_state_error_N"] for s in st])
        ri = np.array([s["rise_s"] for s in st])
        fl = np.array(fl)
        big = np.array([np.abs(st_["delta_N"]) for st_ in st]) > 1.0      # legs that really step
        fl = np.where(big, fl, np.nan)
        ri = np.where(big, ri, np.nan)
        with np.errstate(invalid="ignore", divide="ignore"):
            ratio = ri / fl
        fl_step = [float(np.nanmax(r)) if np.isfinite(r).any() else None for r in fl]
        m.update({
            "overshoot_N": float(ov[:, 0].max()), "overshoot_worst_N": float(ov.max()),
            "settling_s": float(se[:, 0].max()), "settling_worst_s": float(se.max()),
            "settling_band_N": band,
            "steady_state_error_N": float(ss.max()),
            "flow_limited_rise_s": max((x for x in fl_step if x is not None), default=None),
            "flow_limited_rise_per_step_s": fl_step,
            "rise_s": [[None if not np.isfinite(x) else float(x) for x in r] for r in ri],
        })
        if np.isfinite(ratio).any():
            m["rise_ratio_to_flow_limit_max"] = float(np.nanmax(ratio))
            m["rise_ratio_to_flow_limit_median"] = float(np.nanmedian(ratio))
        if scn.rig == "actuator":
            big = np.array([np.abs(s["delta_N"][0]) for s in st])
            pct = np.where(big > 1.0, ov[:, 0] / np.maximum(big, 1e-9), 0.0)
            m["overshoot_percent"] = float(np.max(pct) * 100.0)
    return m


def plot_runs(scn: Scenario, thesis: Run, improved: Run, folder) -> str:
    """Target against measured force for both controllers, as the thesis's Figures
    4.31-4.35 and 5.7-5.10; returns the PNG path."""
    from pathlib import Path

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = thesis.Q.shape[1]
    fig, axes = plt.subplots(2, 2, figsize=(12, 7), sharex="col", squeeze=False)
    for row, run in enumerate((thesis, improved)):
        ax, ax_e = axes[row]
        ev = run.t >= 0
        for j in range(n):
            c = f"C{j}"
            ax.plot(run.t[ev], run.target_ideal[ev, j], "--", color=c, lw=0.8)
            ax.plot(run.t[ev], run.Q[ev, j], "-", color=c, lw=0.8, label=f"Q{j + 1}")
            ax_e.plot(run.t[ev], run.Q[ev, j] - run.target_ideal[ev, j], color=c, lw=0.6)
        ax.set_ylabel(f"{run.controller}: force [N]")
        ax_e.set_ylabel("measured - target [N]")
        lim = 10.0 if scn.rig == "platform" else 20.0
        ax_e.set_ylim(-lim, lim)
        ax.grid(alpha=0.3)
        ax_e.grid(alpha=0.3)
        if n > 1:
            ax.legend(fontsize=7, ncol=3)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle(f"{scn.name}: target (dashed) and measured (solid) actuator force")
    fig.tight_layout()
    path = Path(folder) / f"{scn.name}.png"
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)
