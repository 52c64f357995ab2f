"""The main job's report (``spinehil demo``): range of motion from a HIL recording beside the
model's statics and Moroney et al. 1988, moment-rotation plots, the live progress display.

The demo runs ``protocols/demo.toml`` in virtual mode over Zenoh (the C5-C6 model as its own
process answering the measured pose; :func:`spinehil.hil.launcher.run_hil`). From its recording
this module takes, as a lab would, the motion of C5 on C6 from the measured TCP pose (the
controller's forward kinematics of the strokes; C5 sits on the rack, C6 on the platform, so C5
relative to C6 turns by ``R_tcp(t)^T R_tcp(ref)``), as a rotation vector in K6 axes from the
preloaded pose (the end of the preload, the program's last instant before a moment moves), and
the applied load from the supervisor's state messages (the protocol load on C5, thesis Table 2.1
signs), matched in time by the senders' wall clocks (``t_send_ns``, one host).

- :func:`holds`: the program's moment holds (the end of each is a range of motion);
- :func:`range_of_motion`: the rotation at the end of each hold (mean over its last
  :data:`WINDOW_S`), the model's static equilibrium at the same load (the default parameter set,
  the same preload, the same measure) and the Moroney mean and SD of that direction;
- :func:`format_table`, :func:`plot_moment_rotation`.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spinehil.core.errors import InputError

AXES = ("Fx", "Fy", "Fz", "Mx", "My", "Mz")
# the motion a moment axis drives (thesis Table 2.1)
MOTION_OF = {3: "lateral bending", 4: "flexion/extension", 5: "axial rotation"}
WINDOW_S = 0.1          # [s] the rotation at a hold's end: the mean over the hold's last 100 ms
CURVE_STEPS = 12        # continuation steps of the statics' moment-rotation curve (as the Moroney file)
PLOT_EVERY = 10         # the plots draw every 10th pose (the poses come at up to 1 kHz)
DEG = 180.0 / np.pi


@dataclass(frozen=True)
class Hold:
    """One moment hold of a protocol: ``name`` (the segment's), ``axis`` (3..5: Mx, My, Mz),
    ``t_end`` [s, protocol time], ``load`` (6,) [N, Nm] the whole target during it."""
    name: str
    axis: int
    t_end: float
    load: tuple

    @property
    def moment(self) -> float:
        return float(self.load[self.axis])


def holds(protocol) -> tuple[float, list[Hold]]:
    """(t_ref [s], holds): the instant the preloaded reference is taken (the start of the first
    phase that moves a moment axis) and every phase whose target is constant and nonzero on a
    principal moment axis, in program order. InputError when the program holds no moment."""
    out, t_ref = [], None
    for ph in protocol.phases:
        mid = 0.5 * (ph.t_start + ph.t_end)
        moments = [AXES.index(a) for a in protocol.principal_axes(mid) if a.startswith("M")]
        if moments and t_ref is None:
            t_ref = ph.t_start
        if not moments:
            continue
        w = protocol.targets(np.linspace(ph.t_start, ph.t_end - 1e-9, 21))
        if np.ptp(w, axis=0).max() > 1e-9:
            continue                                   # a ramp or a cycle, not a hold
        j = max(moments, key=lambda k: abs(w[0, k]))
        if abs(w[0, j]) > 1e-9:
            name = ph.name.removesuffix(" hold")
            out.append(Hold(name, j, float(ph.t_end), tuple(float(x) for x in w[0])))
    if not out:
        raise InputError(f"protocol {protocol.name}: no phase holds a moment; no range of motion to report")
    return float(t_ref), out


@dataclass
class Series:
    """A recording's samples on the pose messages' clock: ``t_protocol`` [s] (NaN before the
    run starts or after it stopped), ``load`` (n, 6) [N, Nm] on C5, ``angles`` (n, 3) [rad] the
    TCP's orientation in K0 (the measured pose's Bryant angles)."""
    t_protocol: np.ndarray
    load: np.ndarray
    angles: np.ndarray

    def R(self, i: int) -> np.ndarray:
        from spinehil.core.spatial import bryant_matrix
        return bryant_matrix(np.ascontiguousarray(self.angles[i]))


def series(rec) -> Series:
    """The pose and state streams of a recording (:class:`spinehil.hil.recorder.Recording`)
    matched in time: state interpolated to each pose's send time (both senders on one host)."""
    from spinehil.hil.messages import STATES
    states = [m for m in rec.stream("state") if STATES[int(m["state"][0])] in ("running", "hold", "done")]
    poses = rec.stream("pose")
    if not states or not poses:
        raise InputError(f"{rec.path}: the recording has {len(states)} state messages of a running protocol "
                         f"and {len(poses)} poses; nothing to report")
    ts = np.array([m.t_send_ns for m in states], dtype=float)
    order = np.argsort(ts, kind="stable")
    ts = ts[order]
    tp = np.array([float(m["t_protocol"][0]) for m in states])[order]
    ld = np.array([m["load"] for m in states])[order]
    tpose = np.array([m.t_send_ns for m in poses], dtype=float)
    inside = (tpose >= ts[0]) & (tpose <= ts[-1])
    t_protocol = np.where(inside, np.interp(tpose, ts, tp), np.nan)
    load = np.column_stack([np.interp(tpose, ts, ld[:, j]) for j in range(6)])
    return Series(t_protocol, load, np.array([m["pose"][3:] for m in poses]))


def _rotvec(R: np.ndarray) -> np.ndarray:
    from spinehil.core.spatial import so3_log
    return so3_log(np.ascontiguousarray(R))


def _mean_R(Rs: np.ndarray) -> np.ndarray:
    """The orientation nearest the mean of a few close orientations (the mean rotation vector
    about the first)."""
    from spinehil.core.spatial import so3_exp
    w = np.mean([_rotvec(R @ Rs[0].T) for R in Rs], axis=0)
    return so3_exp(np.ascontiguousarray(w)) @ Rs[0]


def rotations(s: Series, t_ref: float, window: float = WINDOW_S, keep: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """(rotation vectors (n, 3) [rad] of C5 on C6 from its pose at t_ref, K6 axes, at the samples
    ``keep`` (a mask; None: all), NaN at the others; the reference R_tcp). The reference is the
    mean over [t_ref - window, t_ref]."""
    sel = (s.t_protocol >= t_ref - window) & (s.t_protocol <= t_ref)
    if not sel.any():
        raise InputError(f"the recording has no pose in the {window:g} s before t = {t_ref:g} s (the preloaded "
                         "reference); the run ended before it")
    R_ref = _mean_R(np.array([s.R(i) for i in np.flatnonzero(sel)]))
    rot = np.full((len(s.t_protocol), 3), np.nan)
    # C5 is fixed, C6 moves with the TCP: C5 on C6 turns by R_tcp^T R_tcp_ref (in C6's axes)
    for i in np.flatnonzero(np.ones(len(rot), bool) if keep is None else keep):
        rot[i] = _rotvec(s.R(i).T @ R_ref)
    return rot, R_ref


def model_statics(hold_list: list[Hold], preload: np.ndarray, facets: str = "cylinder",
                  params: str | None = None, steps: int = CURVE_STEPS) -> dict:
    """The C5-C6 model's static equilibria (parameter set ``params``, a name or TOML; None: the
    default set, as the model process), ``facets``) under each hold's
    load by continuation from the preloaded equilibrium: for each hold the rotation vector [rad]
    of C5 on C6 from the preloaded pose (K6 axes, the measure of :func:`rotations`) at each of
    ``steps`` load steps, and the parameter set's name."""
    from vertebra_model.model import Segment
    from vertebra_model.parameters import load_params
    from vertebra_model.statics import load_curve, solve_equilibrium
    seg = Segment(load_params(params) if params else None, facets=facets)
    unloaded = solve_equilibrium(seg, seg.load(np.zeros(3), np.zeros(3)))
    pre = solve_equilibrium(seg, seg.load(preload[:3], preload[3:]), unloaded.q)
    R_pre = seg.pose_from_q(pre.q)[0]
    base = seg.load(preload[:3], preload[3:])
    curves = []
    for h in hold_list:
        d = np.asarray(h.load) - preload
        eqs = load_curve(seg, base, seg.load(d[:3], d[3:]), steps, q0=pre.q)
        rot = np.array([_rotvec(seg.pose_from_q(e.q)[0] @ R_pre.T) for e in eqs])
        curves.append({"moment_Nm": (preload[h.axis] + d[h.axis] * np.arange(steps + 1) / steps).tolist(),
                       "rotation_rad": rot.tolist()})
    return {"parameters": seg.params.name, "facets": facets, "curves": curves}


def moroney(axis: int, sign: float) -> dict | None:
    """The Moroney 1988 moment case of this moment axis and sign (the load-case file's, same
    axis and sign; else the same axis, the other side: the reference gives one side of lateral
    bending and axial rotation) with its mean and SD [rad]; None if the file has none."""
    from vertebra_model.validation import load_cases, load_reference
    ref = load_reference()
    cases = [c for c in load_cases().cases if not np.any(c.force) and c.name in ref and "mean" in ref[c.name]]
    for same_side in (True, False):
        for c in cases:
            j = int(np.argmax(np.abs(c.moment)))
            if j == axis - 3 and (np.sign(c.moment[j]) == sign) == same_side:
                return {"case": c.name, "mean_rad": ref[c.name]["mean"], "sd_rad": ref[c.name]["sd"],
                        "other_side": not same_side}
    return None


def range_of_motion(recording, protocol, key: bytes = b"", facets: str = "cylinder", params: str | None = None,
                    window: float = WINDOW_S) -> dict:
    """The demo's table from a recording (path or :class:`~spinehil.hil.recorder.Recording`):
    one row per hold of ``protocol`` (:func:`holds`) with the HIL's rotation [deg] about the
    moment's axis, signed along the moment (None when the run ended before the hold's end), the
    model's statics at the same load and preload, the Moroney mean and SD; plus the samples the
    plots need."""
    from spinehil.hil.recorder import Recording, read_recording
    rec = recording if isinstance(recording, Recording) else read_recording(recording, key)
    t_ref, hl = holds(protocol)
    s = series(rec)
    tp = s.t_protocol
    keep = np.isfinite(tp) & (np.arange(len(tp)) % PLOT_EVERY == 0)       # the plots' samples
    for t in [t_ref] + [h.t_end for h in hl]:                             # the windows, whole
        keep |= (tp >= t - window) & (tp <= t)
    rot, _ = rotations(s, t_ref, window, keep)
    pre_sel = (s.t_protocol >= t_ref - window) & (s.t_protocol <= t_ref)
    preload = s.load[pre_sel].mean(axis=0)
    stat = model_statics(hl, preload, facets, params)
    rows = []
    for h, curve in zip(hl, stat["curves"]):
        sign = float(np.sign(h.moment))
        sel = (s.t_protocol >= h.t_end - window) & (s.t_protocol <= h.t_end)
        reached = bool(sel.any()) and np.nanmax(s.t_protocol) >= h.t_end - 1e-3
        hil = float(sign * rot[sel, h.axis - 3].mean() * DEG) if reached else None
        model = float(sign * curve["rotation_rad"][-1][h.axis - 3] * DEG)
        ref = moroney(h.axis, sign)
        rows.append({
            "direction": h.name, "axis": AXES[h.axis], "moment_Nm": h.moment, "t_end_s": h.t_end,
            "applied_moment_Nm": float(s.load[sel, h.axis].mean()) if reached else None,
            "hil_deg": hil, "model_deg": model,
            "hil_minus_model_deg": None if hil is None else hil - model,
            "moroney_case": ref and ref["case"], "moroney_other_side": ref and ref["other_side"],
            "moroney_mean_deg": ref and ref["mean_rad"] * DEG, "moroney_sd_deg": ref and ref["sd_rad"] * DEG,
            "coupled_hil_deg": (rot[sel].mean(axis=0) * DEG).tolist() if reached else None,
            "coupled_model_deg": (np.asarray(curve["rotation_rad"][-1]) * DEG).tolist(),
        })
    return {"protocol": protocol.name, "parameters": stat["parameters"], "facets": facets,
            "preload_N_Nm": preload.tolist(), "t_ref_s": t_ref, "window_s": window, "rows": rows,
            "_samples": {"t_protocol": s.t_protocol, "load": s.load, "rotation_rad": rot},
            "_curves": stat["curves"]}


def format_table(res: dict) -> str:
    """The range-of-motion table, one line per hold."""
    pre = res["preload_N_Nm"]
    lines = [(f"range of motion of C5 on C6 [deg] at the end of each hold, from the preloaded pose "
              f"(preload Fz {pre[2]:+.0f} N):"),
             f"  {'direction':24s} {'load':>12s} {'HIL':>7s} {'model':>7s} {'HIL-model':>9s}   Moroney 1988 mean +- SD"]
    for r in res["rows"]:
        hil = f"{r['hil_deg']:7.2f}" if r["hil_deg"] is not None else f"{'-':>7s}"
        diff = f"{r['hil_minus_model_deg']:+9.2f}" if r["hil_minus_model_deg"] is not None else f"{'-':>9s}"
        if r["moroney_mean_deg"] is not None:
            ref = (f"{r['moroney_mean_deg']:.2f} +- {r['moroney_sd_deg']:.2f} ({r['moroney_case']}"
                   + (", other side" if r["moroney_other_side"] else "") + ")")
        else:
            ref = "-"
        lines.append(f"  {r['direction'][:24]:24s} {r['axis']} {r['moment_Nm']:+5.2f} Nm {hil} {r['model_deg']:7.2f} "
                     f"{diff}   {ref}")
    lines.append(f"  HIL: measured TCP pose (forward kinematics of the strokes), mean of each hold's last "
                 f"{1e3 * res['window_s']:.0f} ms; model: static equilibrium at the same load, parameter set "
                 f"{res['parameters']}, {res['facets']} facets; - : the run ended before the hold's end")
    return "\n".join(lines)


def plot_moment_rotation(res: dict, out: str | Path, protocol) -> list[str]:
    """One moment-rotation plot per moment axis the holds load (``OUT/moment_rotation_M?.png``):
    the recorded applied moment against the rotation about that axis over the segments that move
    it, the model's static curves (dashed) and the Moroney mean +- SD at the holds' moments.
    Returns the files written."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from spinehil.core.files import write_atomic
    smp = res["_samples"]
    tp = smp["t_protocol"]
    ph_end = np.array([ph.t_end for ph in protocol.phases])
    ph_axes = [protocol.principal_axes(0.5 * (ph.t_start + ph.t_end)) for ph in protocol.phases]
    idx = np.clip(np.searchsorted(ph_end, np.nan_to_num(tp, nan=-1.0), side="right"), 0, len(ph_end) - 1)
    files = []
    for axis in sorted({AXES.index(r["axis"]) for r in res["rows"]}):
        moves = np.array([AXES[axis] in a for a in ph_axes])
        moving = moves[idx] & np.isfinite(tp) & np.isfinite(smp["rotation_rad"][:, 0])
        moving[np.arange(len(moving)) % PLOT_EVERY != 0] = False     # a line of ~100 points a second
        fig, ax = plt.subplots(figsize=(6.5, 5))
        ax.plot(smp["rotation_rad"][moving, axis - 3] * DEG, smp["load"][moving, axis], color="C0", lw=0.8,
                label="HIL (recorded)")
        first = True
        for r, c in zip(res["rows"], res["_curves"]):
            if AXES.index(r["axis"]) != axis:
                continue
            ax.plot(np.asarray(c["rotation_rad"])[:, axis - 3] * DEG, c["moment_Nm"], "--", color="C1",
                    label=f"model statics ({res['parameters']})" if first else None)
            if r["moroney_mean_deg"] is not None:
                s = np.sign(r["moment_Nm"])
                ax.errorbar([s * r["moroney_mean_deg"]], [r["moment_Nm"]], xerr=[r["moroney_sd_deg"]], fmt="s",
                            color="C2", capsize=4, label="Moroney 1988 mean +- SD" if first else None)
            first = False
        ax.axhline(0, color="k", lw=0.5)
        ax.axvline(0, color="k", lw=0.5)
        ax.set_xlabel(f"rotation of C5 on C6 about {'xyz'[axis - 3]} (K6) from the preloaded pose [deg]")
        ax.set_ylabel(f"{AXES[axis]} on C5 [Nm]")
        ax.set_title(f"{res['protocol']}: {MOTION_OF[axis]}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = Path(out) / f"moment_rotation_{AXES[axis]}.png"
        write_atomic(path, lambda tmp, fig=fig: fig.savefig(tmp, dpi=110, format="png"))
        plt.close(fig)
        files.append(str(path))
    return files


def public(res: dict) -> dict:
    """The result without the private sample arrays (for JSON)."""
    return {k: v for k, v in res.items() if not k.startswith("_")}


def report(protocol, facets: str = "cylinder", params: str | None = None):
    """The launcher's ``report`` hook (:func:`spinehil.hil.launcher.run_hil`) of the demo:
    ``report(rec, out)`` -> ``{"demo": the table (:func:`public`), "demo_plots": files}``, or
    ``{"demo_error": why}`` when the recording holds no range of motion (a run that ended
    before the preload's end)."""
    def _report(rec, out) -> dict:
        try:
            res = range_of_motion(rec, protocol, facets=facets, params=params)
        except InputError as exc:
            return {"demo_error": str(exc)}
        return {"demo": public(res), "demo_plots": plot_moment_rotation(res, out, protocol)}
    return _report


class Progress:
    """The live display of a run for :func:`spinehil.hil.launcher.run_hil` (``progress=``):
    a tqdm bar of protocol time with the state and phase on a terminal, else a plain line at
    every phase change and every ``every`` s of wall time; nothing with ``--quiet``
    (:mod:`spinehil.core.progress`)."""

    def __init__(self, duration: float, every: float = 10.0):
        from spinehil.core import progress
        self.duration, self.every = duration, every
        self.tty, self.quiet = progress.on_terminal(), progress.quiet()
        self.bar = None
        self.last = (None, None)
        self.t_print = -np.inf

    def __call__(self, state: str, t: float, phase: str | None, status) -> None:
        import time
        if self.quiet:
            return
        if state in ("idle", "armed"):
            phase = "starting the processes"
        force = "" if status is None else (f"|F - target| {np.abs(status['measured'][:3] - status['target'][:3]).max():4.1f} N, "
                                           f"loop {status['loop_dt'][0] * 1e3:4.2f} ms")
        if self.tty:
            if self.bar is None:
                from tqdm import tqdm
                self.bar = tqdm(total=round(self.duration, 1), file=sys.stderr, dynamic_ncols=True,
                                bar_format="{desc} {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} s "
                                           "[{elapsed}{postfix}]")
            self.bar.set_description_str(f"{state:8s} {(phase or '')[:28]:28s}", refresh=False)
            self.bar.set_postfix_str(force, refresh=False)
            self.bar.update(round(t, 1) - self.bar.n)
            return
        now = time.monotonic()
        if (state, phase) != self.last or now - self.t_print >= self.every:
            self.last, self.t_print = (state, phase), now
            print(f"  {state:8s} t = {t:5.1f} / {self.duration:.1f} s  {phase or ''}"
                  + (f"  ({force})" if force else ""), file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
