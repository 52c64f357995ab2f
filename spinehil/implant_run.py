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


def _time_keys(tbl: dict) -> list[str]:
    """The keys of a segment table that are durations (duration, ramp, hold, return)."""
    from spinehil.core.units import split_key
    return [k for k in tbl if split_key(k)[0] in ("duration", "ramp", "hold", "return")]


def retimed(protocol_name: str, freq_hz: float | None = None, cycles: int | None = None):
    """The protocol ``protocol_name`` with its load cycles at ``freq_hz`` [Hz] and ``cycles``
    of each (None: as the file has them); its loads, preload and unload unchanged.

    A ``cycle`` segment runs at ``freq_hz``; a ``repeat`` (the pure-moment protocols'
    ramp-and-hold cycles) has every duration of its body scaled so that one repetition
    lasts 1 / ``freq_hz``, and ``cycles`` repetitions. The result is checked as a file
    is (rates, limits, capability): a frequency beyond what the rig renders is refused."""
    import tomllib

    from spinehil.core.units import split_key, to_si
    from spinehil.hil import protocol as pr
    proto = pr.load_protocol(protocol_name)            # the file as it is, checked
    if freq_hz is None and cycles is None:
        return proto
    if freq_hz is not None and not (np.isfinite(freq_hz) and freq_hz > 0):
        raise InputError(f"frequency {freq_hz!r} Hz: expected a positive number")
    if cycles is not None and (int(cycles) != cycles or cycles < 1):
        raise InputError(f"cycles {cycles!r}: expected a whole number >= 1")
    path = pr.resolve_path(protocol_name)
    tree = tomllib.loads(path.read_text())
    moved = 0
    for seg in tree.get("segment", []):
        if seg.get("type") == "cycle":
            if freq_hz is not None:
                for k in [k for k in seg if split_key(k)[0] in ("frequency", "period")]:
                    del seg[k]
                seg["frequency [Hz]"] = float(freq_hz)
            if cycles is not None:
                seg["cycles"] = int(cycles)
            moved += 1
        elif seg.get("type") == "repeat":
            if freq_hz is not None:
                period = sum(to_si(float(b[k]), split_key(k)[1] or "s", "time", f"{path}: {k!r}")
                             for b in seg["body"] for k in _time_keys(b))
                for b in seg["body"]:
                    for k in _time_keys(b):
                        b[k] = b[k] / (period * freq_hz)
            if cycles is not None:
                seg["count"] = int(cycles)
            moved += 1
    if not moved:
        raise InputError(f"protocol {proto.name}: no cycle or repeat segment to retime")
    label = (f"{path} retimed ({'the file' if freq_hz is None else f'{freq_hz:g} Hz'}"
             f"{'' if cycles is None else f', {cycles} cycles'})")
    return pr._build(tree, label, proto.capability, path)


def frequency_key(proto, freq_hz: float | None) -> str:
    """The label of a run's frequency in ``max_error_deg``: ``freq_hz`` [Hz], else the
    frequency of the protocol file's load cycles (a ``cycle`` segment's, a ``repeat``'s one
    repetition a period; one for all of them), else 'protocol'."""
    if freq_hz is not None:
        return f"{freq_hz:g}"
    import tomllib

    from spinehil.core.units import split_key, to_si
    if proto.path is None:
        return "protocol"
    found = set()
    for seg in tomllib.loads(proto.path.read_text()).get("segment", []):
        if seg.get("type") == "cycle":
            for k, v in seg.items():
                name, unit = split_key(k)
                if name == "frequency":
                    found.add(round(to_si(float(v), unit or "Hz", "frequency", k), 9))
                elif name == "period":
                    found.add(round(1.0 / to_si(float(v), unit or "s", "time", k), 9))
        elif seg.get("type") == "repeat":
            period = sum(to_si(float(b[k]), split_key(k)[1] or "s", "time", k)
                         for b in seg.get("body", []) for k in _time_keys(b))
            if period > 0:
                found.add(round(1.0 / period, 9))
    return f"{found.pop():g}" if len(found) == 1 else "protocol"


def axis_name(j: int, moment: float) -> str:
    """The motion a principal moment on axis j (AXES index) of sign ``moment`` drives."""
    if AXES[j] == "My":
        return "flexion" if moment > 0 else "extension"
    return {"Mx": "lateral_bending", "Mz": "axial_rotation"}.get(AXES[j], AXES[j])


def max_errors(rows: list[dict], key: str) -> dict:
    """{axis: {key: largest |HIL - statics| [deg]}} over the extremes ``rows``."""
    out: dict = {}
    for r in rows:
        a = axis_name(AXES.index(r["axis"]), r["moment_Nm"])
        out.setdefault(a, {key: 0.0})
        out[a][key] = max(out[a][key], float(r["error_deg"]))
    return out


def merge_errors(runs: list[dict]) -> dict:
    """The ``max_error_deg`` of several runs (one per frequency) in one table."""
    out: dict = {}
    for res in runs:
        for a, by_f in res["max_error_deg"].items():
            out.setdefault(a, {}).update(by_f)
    return out


class ExtremeTap:
    """What the rig measures at the protocol's moment extremes of a lockstep run: call it
    after every tick (``Lockstep.run``'s ``on_tick``); :attr:`samples` maps each extreme's
    sample index to the model's load, C5's motion on C6 (from the measured TCP pose) and
    the load cells' wrench averaged over LOAD_WINDOW_S (implant mode: what the implant
    holds)."""

    def __init__(self, proto, ls):
        self.inst = _instants(proto)
        if not self.inst:
            raise InputError(f"protocol {proto.name}: no phase moves a moment axis; nothing to compare")
        self.R_0K5, self.p_0K5 = ls.model.R_0K5, ls.model.p_0K5
        self.R_ref, self.p_ref = _c5_in_c6(np.concatenate([ls.ctrl.g.p_EE0, np.zeros(3)]),
                                           self.R_0K5, self.p_0K5)
        self.todo = [int(round(t / ls.dt)) for t, _, _ in self.inst]
        self.n_avg = max(1, int(round(LOAD_WINDOW_S / ls.dt)))
        self.window = {k - i: k for k in self.todo for i in range(self.n_avg)}
        self.sums: dict[int, np.ndarray] = {}
        self.samples: dict[int, dict] = {}
        self.t_end = self.inst[-1][0] + 2 * ls.dt

    def __call__(self, l) -> None:
        from platform_ctrl import kinetostatics as ks
        if l.k not in self.window:
            return
        c = l.ctrl
        R, p = ks.pose_matrix(c.pose)
        F_tcp = ks.wrench_of_leg_forces(c.g, R, p, c.meas.Q) - c.weight_wrench()
        R65, p65 = _c5_in_c6(c.pose, self.R_0K5, self.p_0K5)
        F6, M6 = R.T @ F_tcp[:3], R.T @ F_tcp[3:]
        w5 = np.concatenate([F6, M6 - np.cross(p65, F6)])          # on C5, about K5
        k = self.window[l.k]
        self.sums[k] = self.sums.get(k, 0.0) + w5 / self.n_avg
        if l.k in self.todo:                                       # the window's last sample
            self.samples[l.k] = {"load": l.model.load.copy(),
                                 "motion": _motion(R65, p65, self.R_ref, self.p_ref),
                                 "implant_wrench": self.sums[l.k], "fault": c.guard.reason}

    def implant_rows(self, name: str, params=None) -> list[dict]:
        """Implant mode: C5's rotation and the implant's load at each extreme against the
        implanted segment's statics (tissues without disc + the implant ``name``, the error's
        reference) and the intact segment's, at the same load; ``params``: the vertebra
        parameter set (name, path or SegmentParams; default the shipped one)."""
        from spinehil.hil.specimens import implant_of
        from vertebra_model.implants import implanted_equilibrium, intact_equilibrium, sliding_stiffness
        from vertebra_model.model import Segment
        from vertebra_model.parameters import resolve_params
        sp = resolve_params(params)
        tissues, intact = Segment(sp, disc=False), Segment(sp)
        pred_implant = implant_of(name=name, params=sp)
        q_s = None
        st = getattr(pred_implant, "initial_state", None)
        unl = implanted_equilibrium(tissues, pred_implant, (np.zeros(3), np.zeros(3)), state=st)
        q_i, st, prev = unl.q, unl.implant_state, unl.load
        rows = []
        for (t, phase, j), k in zip(self.inst, self.todo):
            s = self.samples[k]
            F, M = s["load"][:3], s["load"][3:]
            e_i = implanted_equilibrium(tissues, pred_implant, (F, M), q_i, st, from_load=prev)
            q_i, st, prev = e_i.q, e_i.implant_state, e_i.load
            e_s = intact_equilibrium(intact, (F, M), q_s)
            q_s = e_s.q
            m_i = _motion(e_i.R, e_i.p, self.R_ref, self.p_ref)
            m_s = _motion(e_s.R, e_s.p, self.R_ref, self.p_ref)
            w_hil, w_imp, w_disc = s["implant_wrench"], e_i.shares[e_i.carrier], e_s.shares["disc"]
            applied_M, comp = float(s["load"][j]), -float(F[2])

            def share(w):
                return {"compression_N": float(w[2]),
                        "compression_share": float(w[2]) / comp if comp > 0 else None,
                        "moment_Nm": float(-w[j]),
                        "moment_share": float(-w[j]) / applied_M if abs(applied_M) > 1e-9 else None}
            lam, modes = sliding_stiffness(tissues, pred_implant, e_i)
            rows.append({
                "t_s": t, "phase": phase, "axis": AXES[j], "moment_Nm": applied_M, "compression_N": comp,
                "rotation_deg": {"hil": float(s["motion"][j]), "implanted_model": float(m_i[j]),
                                 "intact_model": float(m_s[j])},
                "error_deg": abs(float(s["motion"][j]) - float(m_i[j])),
                "off_axis_error_deg": max(abs(float(s["motion"][a]) - float(m_i[a])) for a in (3, 4, 5) if a != j),
                "sliding_stiffness_Nm_per_rad": float(lam[0]), "sliding_soft_mode": modes[:, 0].tolist(),
                "motion_hil": s["motion"].tolist(), "motion_implanted_model": m_i.tolist(),
                "motion_intact_model": m_s.tolist(),
                "implant_hil": share(w_hil), "implant_model": share(w_imp), "intact_disc": share(w_disc),
            })
        return rows

    def virtual_rows(self, params=None) -> list[dict]:
        """Virtual mode: C5's rotation at each extreme against the intact segment's statics
        at the same load (what the model renders); ``params``: as :meth:`implant_rows`."""
        from vertebra_model.implants import intact_equilibrium
        from vertebra_model.model import Segment
        from vertebra_model.parameters import resolve_params
        sp = resolve_params(params)
        seg, q, rows = Segment(sp), None, []
        for (t, phase, j), k in zip(self.inst, self.todo):
            s = self.samples[k]
            e = intact_equilibrium(seg, (s["load"][:3], s["load"][3:]), q)
            q = e.q
            m = _motion(e.R, e.p, self.R_ref, self.p_ref)
            rows.append({"t_s": t, "phase": phase, "axis": AXES[j], "moment_Nm": float(s["load"][j]),
                         "compression_N": -float(s["load"][2]),
                         "rotation_deg": {"hil": float(s["motion"][j]), "model": float(m[j])},
                         "error_deg": abs(float(s["motion"][j]) - float(m[j])),
                         "motion_hil": s["motion"].tolist(), "motion_model": m.tolist()})
        return rows


def run_to_end(ls, seconds: float, on_tick, what: str) -> None:
    """Arm and start a lockstep run, run it ``seconds`` [s] with ``on_tick`` after every tick;
    InputError naming ``what`` run when it ended in the safe state."""
    ls.sup.arm()
    ls.sup.start(0.0)
    ls.run(seconds, on_tick)
    if ls.ctrl.guard.reason is not None:
        raise InputError(f"the {what} run ended in the safe state: {ls.ctrl.guard.reason}")


def virtual_test(protocol_name: str, effects: str = "all", seed: int = 0, freq_hz: float | None = None,
                 cycles: int | None = None, hil_options: dict | None = None) -> dict:
    """A virtual-mode protocol (the model renders the whole segment, nothing in the slot) in
    lockstep: C5's rotation at the moment extremes against the segment's statics at the same
    load; ``freq_hz``, ``cycles``: :func:`retimed`; ``hil_options``: as :func:`implant_test`."""
    from platform_ctrl.plant import Effects
    from spinehil.hil.assembly import build
    from spinehil.hil.lockstep import Lockstep
    proto = retimed(protocol_name, freq_hz, cycles)
    if proto.mode != "virtual":
        raise InputError(f"protocol {proto.name}: a {proto.mode}-mode protocol, not a virtual one")
    hil_options = dict(hil_options or {})
    ls = Lockstep(build("virtual", proto, effects=Effects.parse(effects), seed=seed, **hil_options))
    tap = ExtremeTap(proto, ls)
    run_to_end(ls, tap.t_end, tap, "virtual")
    rows = tap.virtual_rows(hil_options.get("params"))
    key = frequency_key(proto, freq_hz)
    return {"protocol": proto.name, "mode": "virtual", "effects": effects, "frequency": key,
            "instants": rows, "max_error_deg": max_errors(rows, key)}


def implant_test(protocol_name: str = "implant_siskey", implant: str | None = None, effects: str = "all",
                 seed: int = 0, progress: bool = False, freq_hz: float | None = None,
                 cycles: int | None = None, hil_options: dict | None = None, watch=None) -> dict:
    """Run ``protocol_name`` in implant mode (lockstep, simulated rig) and compare the
    implant's motion and load share at the extremes with the static predictions;
    ``freq_hz``, ``cycles``: the protocol's cycles retimed (:func:`retimed`).
    ``hil_options``: more of the run's assembly (:func:`spinehil.hil.assembly.build`: ``models``,
    ``calibration``, ``params`` (also the predictions' tissues), ``rig_truth``,
    ``rig_sensor_error``); ``watch(lockstep)``: called after every tick."""
    from platform_ctrl.plant import Effects
    from spinehil.core.progress import bar
    from spinehil.hil.assembly import build
    from spinehil.hil.lockstep import Lockstep
    from spinehil.hil.specimens import implant_name, implant_of, tissue_params

    proto = retimed(protocol_name, freq_hz, cycles)
    if proto.mode != "implant":
        raise InputError(f"protocol {proto.name}: a {proto.mode}-mode protocol, not an implant one")
    name = implant_name(proto, implant)
    hil_options = dict(hil_options or {})
    if hil_options.get("params") is None:
        hil_options["params"] = tissue_params(proto)    # the tissues the protocol names (predictions too)
    rig_implant = implant_of(name=name, params=hil_options["params"])    # implanted at their unloaded pose
    ls = Lockstep(build("implant", proto, implant=rig_implant, effects=Effects.parse(effects), seed=seed,
                        **hil_options))
    tap = ExtremeTap(proto, ls)
    pb = bar(total=int(round(tap.t_end / ls.dt)), desc=f"implant test {proto.name} (simulated ms)", unit="ms",
             show=progress)

    def on_tick(l):
        tap(l)
        if watch is not None:
            watch(l)
        if l.k % 100 == 0:
            pb.update(100)

    try:
        run_to_end(ls, tap.t_end, on_tick, "implant")
    finally:
        pb.close()

    rows = tap.implant_rows(name, hil_options.get("params"))
    key = frequency_key(proto, freq_hz)
    return {"protocol": proto.name, "implant": name, "effects": effects, "frequency": key, "instants": rows,
            "rotation_error_deg_max": float(max(r["error_deg"] for r in rows)),
            "off_axis_error_deg_max": float(max(r["off_axis_error_deg"] for r in rows)),
            "max_error_deg": max_errors(rows, key),
            "notes": "motion: C5 on C6 from the intact unloaded pose, K6 axes (mm, deg); implant load "
                     "from the load cells (legs' TCP wrench minus weight, averaged over the "
                     f"{1e3 * LOAD_WINDOW_S:.0f} ms up to the instant) on C5 about K5; shares: "
                     "the carrier's compression / applied compression and its moment about K5 on "
                     "the principal axis / applied moment; models: static equilibria at the same load; "
                     "max_error_deg: the largest |HIL - implanted model| rotation per motion and "
                     "frequency [Hz] of the load cycles; off_axis_error_deg: the same about the two other "
                     "axes (the coupled motions); sliding_stiffness_Nm_per_rad: the implanted statics' "
                     "softest rotational stiffness with the articulation sliding, negative where that "
                     "equilibrium is a saddle (vertebra_model.implants.sliding_stiffness), "
                     "sliding_soft_mode its direction (rotation about K6 x, y, z)"}


def implant_tests(protocol_name: str = "implant_siskey", implant: str | None = None, effects: str = "all",
                  seed: int = 0, freqs=(None,), cycles: int | None = None, progress: bool = False,
                  hil_options: dict | None = None) -> dict:
    """:func:`implant_test` at each frequency of ``freqs`` [Hz] (None: the protocol's own), one
    lockstep run each: {"runs": [each run's result], "max_error_deg": {motion: {frequency: deg}}}."""
    runs = [implant_test(protocol_name, implant, effects, seed, progress, freq_hz=f, cycles=cycles,
                         hil_options=hil_options) for f in freqs]
    return {"protocol": runs[0]["protocol"], "implant": runs[0]["implant"], "effects": effects,
            "runs": runs, "max_error_deg": merge_errors(runs)}


def format_implant_test(res: dict) -> str:
    lines = [f"implant test: protocol {res['protocol']}, implant {res['implant']} (lockstep, simulated rig, "
             f"effects {res['effects']})",
             "rotation of C5 on C6 [deg] at each extreme: HIL (measured) | implanted model | intact model;"
             " load carried by the implant (HIL, implanted model) and by the intact disc:",
             f"{'t [s]':>6} {'phase':18} {'load':>12} {'HIL':>7} {'impl.':>7} {'intact':>7}   "
             f"{'Fz share HIL/impl./disc':>24}   {'M share HIL/impl./disc':>23}   {'off-axis':>8} {'K_slide':>8}"]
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
            f"{pc(r['intact_disc']['moment_share'])} %   {r['off_axis_error_deg']:8.2f} "
            f"{r['sliding_stiffness_Nm_per_rad']:+8.2f}")
    lines.append(f"largest |HIL - implanted model| rotation: {res['rotation_error_deg_max']:.3f} deg; per motion "
                 f"at {res['frequency']} Hz: " + ", ".join(f"{a} {v[res['frequency']]:.3f}"
                                                          for a, v in res["max_error_deg"].items()))
    lines.append(f"largest |HIL - implanted model| about the other two axes (coupled motion): "
                 f"{res['off_axis_error_deg_max']:.3f} deg. K_slide [Nm/rad]: the implanted statics' softest "
                 "rotational stiffness with the implant's friction off (an articulation sliding); below 0 "
                 "that equilibrium is a saddle, and a rig (or a specimen) leaves it along its mode")
    return "\n".join(lines)
