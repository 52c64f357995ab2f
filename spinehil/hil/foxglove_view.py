"""A run in standard encodings for Foxglove and other MCAP tools (docs/recording.md, Foxglove).

The recording keeps the authenticated payloads exactly as published (``spinehil-v1``, which no
generic tool decodes). This module turns the verified messages into channels that any MCAP
reader and Foxglove decode without knowing our layout:

* ``/tf``: ``foxglove.FrameTransforms`` (protobuf): K0 -> KP -> TCP -> K6, and K0 -> K5;
* ``/scene``: ``foxglove.SceneUpdate`` (protobuf): the platform and its legs coloured by force,
  C5 and C6, the disc or the implant, the facet cylinders and the ligaments coloured by load;
* ``/plot/...``: JSON messages with a ``jsonschema`` schema, named fields in SI units (target
  and measured wrench, leg forces, pressures, strokes, valve commands, pose, loop timing, the
  supervisor's state, the model's target, the ligament and facet forces);
* ``/events``: ``foxglove.Log`` (protobuf), one per event message.

One builder (:class:`Views`) for two sinks: :func:`export` writes a companion MCAP file after a
run (``run_foxglove.mcap``), :func:`live` serves the same channels over the Foxglove WebSocket
protocol (foxglove-sdk's server) during a run, from a process that reads the recording as the
recorder flushes it (or subscribes over Zenoh) and verifies every message it shows with the run
key, as the recorder's reader does.

Frames (docs/hil.md, Modes and frames): K0 the platform base (world), KP the platform, the TCP
h_EE above KP, K6 the TCP frame (C6 is mounted on the platform), K5 fixed in K0 at the segment's
unloaded equilibrium relative to the neutral TCP (:func:`spinehil.hil.nodes.reference_K5`).

Element forces are not on the wire (the model publishes the wrench only): they are computed
here from the measured pose with the vertebra model (:meth:`vertebra_model.model.Segment.evaluate`
at zero velocity: elastic forces) at :data:`VIEW_HZ` in a file and at the live rate.

Command line::

    python -m spinehil.hil.foxglove_view export RUN.mcap OUT.mcap [--key-file PATH | --allow-unauthenticated]
    python -m spinehil.hil.foxglove_view live --recording RUN_FOLDER --key-file PATH --run-id HEX [--port 8765]
    python -m spinehil.hil.foxglove_view live --key-file PATH --run-id HEX --connect EP [--port 8765]  # over Zenoh
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

from spinehil.core.errors import InputError, SpinehilError
from spinehil.core.files import write_atomic
from spinehil.hil.messages import EVENT_CODES, FLAG_SAFE, MODES, STATES, Codec, Inbox, Message, keys, parse_run_id

VIEW_HZ = 50.0           # [Hz] run time: /tf, /scene, /plot/elements, /plot/state in a file (the 3D view)
PLOT_HZ = 100.0          # [Hz] run time: /plot/legs, /plot/pose, /plot/model in a file (wrench, timing: 1 kHz)
LIVE_HZ = 20.0           # [Hz] wall time: every channel of the live view
LIVE_PORT = 8765         # Foxglove's default WebSocket port
LIVE_HOST = "127.0.0.1"
LIVE_NICE = 15           # the live view yields the CPU to every process of the run
# Colour scales of the scene (display only): a ligament or facet at this force is full red,
# a leg at its load cell's range (platform_ctrl/params/hexaspine_2010.toml, load_cell_max).
LIGAMENT_FULL_SCALE_N = 50.0
FACET_FULL_SCALE_N = 50.0
DISC_FULL_SCALE_N = 100.0
PLATE_THICKNESS_M = 0.005   # display thickness of the base and platform plates

_WRENCH = {"Fx": "N", "Fy": "N", "Fz": "N", "Mx": "Nm", "My": "Nm", "Mz": "Nm"}
_TWIST = {"vx": "m/s", "vy": "m/s", "vz": "m/s", "wx": "rad/s", "wy": "rad/s", "wz": "rad/s"}
_POSE = {"x": "m", "y": "m", "z": "m", "phix": "rad", "phiy": "rad", "phiz": "rad"}


def _legs(prefix: str, unit: str) -> dict:
    return {f"{prefix}{i}": unit for i in range(1, 7)}


# the JSON channels: topic -> (schema name, fields: name -> unit, or a nested table); every
# message also has t_sample [s] (the run time of its data)
PLOTS: dict[str, tuple[str, dict]] = {
    "/plot/wrench": ("spinehil.plot.Wrench", {"target": _WRENCH, "measured": _WRENCH, "error": _WRENCH}),
    "/plot/legs": ("spinehil.plot.Legs", {"Q": _legs("Q", "N"), "Q_target": _legs("Q", "N"),
                                          "p": _legs("p", "Pa"), "s": _legs("s", "m"),
                                          "u": _legs("u", "V"), "saturated": "1"}),
    "/plot/pose": ("spinehil.plot.Pose", {"pose": _POSE, "twist": _TWIST}),
    "/plot/timing": ("spinehil.plot.Timing", {"loop_dt": "s", "latency": "s", "target_age": "s",
                                              "fault": "1"}),
    "/plot/model": ("spinehil.plot.ModelTarget", {"wrench": _WRENCH, "pose_seq": "1"}),
    "/plot/state": ("spinehil.plot.State", {"state": "1", "state_name": "string", "mode": "1",
                                            "mode_name": "string", "t_protocol": "s", "load": _WRENCH,
                                            "safe": "1"}),
    "/plot/elements": ("spinehil.plot.Elements", {"ligaments": "N by name", "facets": "N by side",
                                                  "disc": _WRENCH}),
}
TF_TOPIC, SCENE_TOPIC, EVENTS_TOPIC = "/tf", "/scene", "/events"


def _json_schema(name: str, fields: dict) -> dict:
    def prop(unit):
        if isinstance(unit, dict):
            return {"type": "object", "properties": {k: prop(u) for k, u in unit.items()}}
        if unit == "string":
            return {"type": "string"}
        if unit.endswith((" by name", " by side")):
            return {"type": "object", "additionalProperties": {"type": "number"},
                    "description": f"[{unit.split()[0]}] {unit}"}
        return {"type": "number", "description": f"[{unit}]"}
    return {"title": name, "type": "object",
            "properties": {"t_sample": {"type": "number", "description": "[s] run time of the data"},
                           **{k: prop(u) for k, u in fields.items()}}}


def _named(names, values) -> dict:
    return dict(zip(names, np.asarray(values, float).tolist()))


def quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    """The unit quaternion (x, y, z, w) of a rotation matrix (Shepperd's method: the largest of
    w, x, y, z first, so that no division is by a small number)."""
    m = np.asarray(R, float)
    t = m[0, 0] + m[1, 1] + m[2, 2]
    d = (t, m[0, 0], m[1, 1], m[2, 2])
    k = int(np.argmax(d))
    if k == 0:
        r = math.sqrt(1.0 + t) * 2
        q = ((m[2, 1] - m[1, 2]) / r, (m[0, 2] - m[2, 0]) / r, (m[1, 0] - m[0, 1]) / r, r / 4)
    elif k == 1:
        r = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = (r / 4, (m[0, 1] + m[1, 0]) / r, (m[0, 2] + m[2, 0]) / r, (m[2, 1] - m[1, 2]) / r)
    elif k == 2:
        r = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = ((m[0, 1] + m[1, 0]) / r, r / 4, (m[1, 2] + m[2, 1]) / r, (m[0, 2] - m[2, 0]) / r)
    else:
        r = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = ((m[0, 2] + m[2, 0]) / r, (m[1, 2] + m[2, 1]) / r, r / 4, (m[1, 0] - m[0, 1]) / r)
    n = math.sqrt(sum(c * c for c in q))
    return tuple(float(c / n) for c in q)


def _quat(R: np.ndarray):
    """A rotation matrix as a foxglove Quaternion."""
    from foxglove.messages import Quaternion
    x, y, z, w = quaternion(R)
    return Quaternion(x=x, y=y, z=z, w=w)


def _pose(p, R=None):
    from foxglove.messages import Pose, Quaternion, Vector3
    return Pose(position=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                orientation=_quat(R) if R is not None else Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))


def _heat(f: float, alpha: float = 1.0):
    """Grey (0) -> yellow (0.5) -> red (1) for a load fraction f (clipped to 0..1)."""
    from foxglove.messages import Color
    f = min(max(float(f), 0.0), 1.0)
    if f < 0.5:
        g = 2 * f
        return Color(r=0.6 + 0.4 * g, g=0.6 + 0.2 * g, b=0.6 * (1 - g), a=alpha)
    g = 2 * (f - 0.5)
    return Color(r=1.0, g=0.8 * (1 - g), b=0.0, a=alpha)


def _rgba(r, g, b, a=1.0):
    from foxglove.messages import Color
    return Color(r=r, g=g, b=b, a=a)


def _stamp(t_ns: int):
    from foxglove.messages import Timestamp
    return Timestamp(sec=int(t_ns // 1_000_000_000), nsec=int(t_ns % 1_000_000_000))


def _align_z(d: np.ndarray) -> np.ndarray:
    """A rotation whose z axis is along d (a cylinder's axis from one point to another)."""
    z = d / max(np.linalg.norm(d), 1e-12)
    a = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


class Scene:
    """The geometry of a run and its per-frame messages: frame transforms, the 3D scene and the
    element forces, from the measured TCP pose (pose message: x, y, z [m] in K0, Bryant angles
    [rad]) and the newest leg forces Q [N].

    ``mode``: virtual, implant or wrench (:data:`spinehil.hil.messages.MODES`; the segment is
    drawn in virtual and implant modes); ``facets``: the model's facet law (the recording's
    ``model`` metadata); ``implant``: its name in implant mode (drawn in the disc's place);
    ``params``: the model's vertebra parameter set (name or TOML; default the default set)."""

    def __init__(self, mode: str = "virtual", facets: str = "cylinder", implant: str | None = None,
                 geometry=None, params: str | None = None):
        from platform_ctrl.geometry import load_platform
        if mode not in MODES:
            raise InputError(f"mode {mode!r}: expected one of {', '.join(MODES)}")
        self.mode, self.implant = mode, implant
        self.g = load_platform() if geometry is None else geometry
        self.seg = None
        if mode in ("virtual", "implant"):
            from spinehil.hil.nodes import reference_K5
            from vertebra_model.facets import FACET_MODELS
            from vertebra_model.model import Segment
            from vertebra_model.parameters import load_params
            # a recording's "model" metadata that names no facet law (older runs): the default law
            self.seg = Segment(load_params(params) if params else None,
                               facets=facets if facets in FACET_MODELS else "cylinder", disc=(mode == "virtual"))
            self.R_0K5, self.p_0K5 = reference_K5(self.g)
            p = self.seg.params
            lig = {g.name: g for g in p.ligaments}
            # the vertebral bodies: cylinders between the ALL and PLL insertions (anterior and
            # posterior edge), as tall as the body centre (K5, K6) is from the disc centre
            self.body_radius = 0.5 * abs(lig["ALL"].p_K6[0] - lig["PLL"].p_K6[0])
            self.body_height = abs(float(p.o_K5[2]))
            # posterior arch: lines from the body's posterior edge to each facet and to the
            # spinous process (the ISL insertion), in the vertebra's frame
            edge = np.array([-self.body_radius, 0.0, 0.0])
            self.arch = {frame: [(edge, b[name].centre) for b in p.facets.values()] + [(edge, isl)]
                         for frame, name, isl in (("K6", "C6", lig["ISL"].p_K6), ("K5", "C5", lig["ISL"].p_K5))}

    # ------------------------------------------------------------ kinematics
    def frames(self, pose: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """(R, p) of each frame in K0 [m]: KP, TCP, K6 (= TCP) and K5."""
        from platform_ctrl import kinetostatics as ks
        R, p = ks.pose_matrix(np.asarray(pose, float))
        out = {"TCP": (R, p), "KP": (R, p - R @ np.array([0.0, 0.0, self.g.h_EE])), "K6": (R, p)}
        if self.seg is not None:
            out["K5"] = (self.R_0K5, self.p_0K5)
        return out

    def relative(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(R_K6_K5, p_K6_K5 [m]): K5 seen from K6 at this TCP pose."""
        R, p = self.frames(pose)["TCP"]
        return R.T @ self.R_0K5, R.T @ (self.p_0K5 - p)

    def elements(self, pose: np.ndarray) -> dict | None:
        """Element forces at the measured pose (elastic, zero velocity): ligaments [N] by name,
        facets [N] by side, the disc's generalized force (N along the K6 axes, Nm about the
        Bryant axes); None without a segment (wrench mode) or where the model cannot evaluate."""
        if self.seg is None:
            return None
        try:
            ev = self.seg.evaluate(self.seg.q_from_pose(*self.relative(pose)))
        except (SpinehilError, ValueError, RuntimeError):
            return None
        return {"ligaments": _named(self.seg.lig_names, ev.ligament_force),
                "facets": _named([pr.side for pr in self.seg.facet_pairs], ev.facet_force),
                "disc": _named(_WRENCH, ev.tau_disc)}

    # ------------------------------------------------------------ messages
    def transforms(self, pose: np.ndarray, t_ns: int):
        from foxglove.messages import FrameTransform, FrameTransforms, Vector3
        fr = self.frames(pose)
        stamp = _stamp(t_ns)

        def tf(parent, child, R, p):
            return FrameTransform(timestamp=stamp, parent_frame_id=parent, child_frame_id=child,
                                  translation=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                                  rotation=_quat(R))
        I3 = np.eye(3)
        out = [tf("K0", "KP", *fr["KP"]), tf("KP", "TCP", I3, [0.0, 0.0, self.g.h_EE]),
               tf("TCP", "K6", I3, [0.0, 0.0, 0.0])]
        if "K5" in fr:
            out.append(tf("K0", "K5", *fr["K5"]))
        return FrameTransforms(transforms=out)

    def scene(self, pose: np.ndarray, Q: np.ndarray | None, elements: dict | None, t_ns: int):
        from foxglove.messages import (CylinderPrimitive, KeyValuePair, LinePrimitive, LinePrimitiveLineType, Point3,
                                       SceneEntity, SceneUpdate, SpherePrimitive, Vector3)
        stamp = _stamp(t_ns)
        g = self.g
        fr = self.frames(pose)

        def ent(eid, frame, meta=None, **prims):
            return SceneEntity(timestamp=stamp, frame_id=frame, id=eid, frame_locked=True,
                               metadata=[KeyValuePair(key=k, value=v) for k, v in (meta or {}).items()], **prims)

        def pt(v):
            return Point3(x=float(v[0]), y=float(v[1]), z=float(v[2]))

        def cyl(p, R, d, h, color):
            return CylinderPrimitive(pose=_pose(p, R), size=Vector3(x=d, y=d, z=h), bottom_scale=1.0,
                                     top_scale=1.0, color=color)

        def line(a, b, color, thickness):
            return LinePrimitive(type=LinePrimitiveLineType.LineStrip, pose=_pose([0, 0, 0]), thickness=thickness,
                                 scale_invariant=True, points=[pt(a), pt(b)], color=color)
        plate = _rgba(0.55, 0.6, 0.7, 0.5)
        ents = [ent("base", "K0", cylinders=[cyl([0, 0, -PLATE_THICKNESS_M / 2], None, 2 * g.r_A, PLATE_THICKNESS_M,
                                                 plate)],
                    spheres=[SpherePrimitive(pose=_pose(a), size=Vector3(x=0.02, y=0.02, z=0.02),
                                             color=_rgba(0.3, 0.3, 0.35)) for a in g.a]),
                ent("platform", "KP", cylinders=[cyl([0, 0, -PLATE_THICKNESS_M / 2], None, 2 * g.r_B,
                                                     PLATE_THICKNESS_M, plate)])]
        R_P, p_P = fr["KP"]
        for i in range(6):
            B = R_P @ g.b[i] + p_P
            q = None if Q is None else float(Q[i])
            ents.append(ent(f"leg{i + 1}", "K0", {"Q [N]": "" if q is None else f"{q:.1f}"},
                            lines=[line(g.a[i], B, _heat(0.0 if q is None else abs(q) / g.load_cell_max), 6.0)]))
        if self.seg is not None:
            ents += self._segment(pose, elements, ent, cyl, line)
        return SceneUpdate(entities=ents)

    def _segment(self, pose, elements, ent, cyl, line) -> list:
        p = self.seg.params
        R65, p65 = self.relative(pose)
        bone = _rgba(0.93, 0.89, 0.78, 0.9)
        out = []
        for frame, name in (("K6", "C6"), ("K5", "C5")):
            arch = [line(a, b, bone, 4.0) for a, b in self.arch[frame]]
            out.append(ent(name, frame, cylinders=[cyl([0, 0, 0], None, 2 * self.body_radius, self.body_height, bone)],
                           lines=arch))
        # the disc (virtual) or the implant, between the endplates, along K6 -> K5
        d = p65
        h = max(float(np.linalg.norm(d)) - self.body_height, 1e-4)
        mid, Rd = 0.5 * d, _align_z(d)
        if self.mode == "virtual":
            disc = elements["disc"] if elements else None
            f = 0.0 if disc is None else math.hypot(disc["Fx"], disc["Fy"], disc["Fz"]) / DISC_FULL_SCALE_N
            meta = {} if disc is None else {k: f"{v:.2f}" for k, v in disc.items()}
            out.append(ent("disc", "K6", meta, cylinders=[cyl(mid, Rd, 2 * self.body_radius, h, _heat(f, 0.8))]))
        else:
            out.append(ent("implant", "K6", {"implant": self.implant or "implant"},
                           cylinders=[cyl(mid, Rd, 1.6 * self.body_radius, h, _rgba(0.3, 0.5, 0.9, 0.9))]))
        forces = elements or {"ligaments": {}, "facets": {}}
        for lg in p.ligaments:
            F = forces["ligaments"].get(lg.name, 0.0)
            a, b = lg.p_K6, R65 @ lg.p_K5 + p65
            out.append(ent(f"ligament_{lg.name}", "K6", {"F [N]": f"{F:.2f}"},
                           lines=[line(a, b, _heat(F / LIGAMENT_FULL_SCALE_N) if F > 0 else _rgba(0.5, 0.5, 0.5, 0.6),
                                       2.0 + 4.0 * min(F / LIGAMENT_FULL_SCALE_N, 1.0))]))
        for side, bodies in p.facets.items():
            F = forces["facets"].get(side, 0.0)
            for frame, name in (("K6", "C6"), ("K5", "C5")):
                fb = bodies[name]
                out.append(ent(f"facet_{side}_{name}", frame, {"F [N]": f"{F:.2f}"},
                               cylinders=[cyl(fb.centre, fb.rotation, 2 * fb.radius, 2 * fb.half_height,
                                              _heat(F / FACET_FULL_SCALE_N, 0.9))]))
        return out


class Views:
    """Decoded messages of a run -> the standard channels (:data:`PLOTS`, /tf, /scene, /events).

    :meth:`on` takes one verified message with its log time [ns] and returns the channel
    messages it makes: (topic, message) with message a foxglove protobuf message or a
    JSON-able dict. ``view_hz`` [Hz of run time]: /tf, /scene, /plot/elements and /plot/state
    (the supervisor's 500 Hz state, which changes slowly) at most this often; ``plot_hz``:
    /plot/legs, /plot/pose and /plot/model (None: every message); /plot/wrench and /plot/timing
    follow every status message (1 kHz: what a run is judged by; a loop-time spike is one sample)."""

    def __init__(self, scene: Scene, view_hz: float | None = VIEW_HZ, plot_hz: float | None = PLOT_HZ):
        self.scene = scene
        self.periods = {"view": 1.0 / view_hz if view_hz else 0.0, "plot": 1.0 / plot_hz if plot_hz else 0.0}
        self.last_period: dict[str, int] = {}
        self.Q = self.Q_target = self.u = None
        self.views = 0

    def due(self, what: str, t: float, rate: str = "view") -> bool:
        """Whether channel ``what`` at run time ``t`` [s] starts a new period of ``rate``
        (``view``: view_hz, ``plot``: plot_hz)."""
        period = self.periods[rate]
        if not period:
            return True
        n = math.floor(t / period + 1e-6)            # the period's index (t a multiple of 1 ms, say)
        if n <= self.last_period.get(what, -1 << 62):
            return False
        self.last_period[what] = n
        return True

    def on(self, m: Message, log_ns: int) -> list:
        out = []
        t = {"t_sample": m.t_sample}
        k = m.kind
        if k == "status":
            tg, me = m["target"], m["measured"]
            self.Q_target = m["Q_target"].copy()
            out += [("/plot/wrench", {**t, "target": _named(_WRENCH, tg), "measured": _named(_WRENCH, me),
                                      "error": _named(_WRENCH, me - tg)}),
                    ("/plot/timing", {**t, **{f: float(m[f][0]) for f in ("loop_dt", "latency", "target_age",
                                                                          "fault")}})]
        elif k == "sensors":
            self.Q = m["Q"].copy()
            if not self.due("/plot/legs", m.t_sample, "plot"):
                return out
            body = {**t, "Q": _named(_legs("Q", ""), m["Q"]), "p": _named(_legs("p", ""), m["p"]),
                    "s": _named(_legs("s", ""), m["s"]), "saturated": float(np.sum(m["saturated"] > 0.5))}
            if self.Q_target is not None:
                body["Q_target"] = _named(_legs("Q", ""), self.Q_target)
            if self.u is not None:
                body["u"] = _named(_legs("u", ""), self.u)
            out.append(("/plot/legs", body))
        elif k == "valves":
            self.u = m["u"].copy()
        elif k == "pose":
            if self.due("/plot/pose", m.t_sample, "plot"):
                out.append(("/plot/pose", {**t, "pose": _named(_POSE, m["pose"]), "twist": _named(_TWIST, m["twist"])}))
            if self.due("/scene", m.t_sample):
                out += self.view(m["pose"], m.t_sample, log_ns)
        elif k == "wrench" and self.due("/plot/model", m.t_sample, "plot"):
            out.append(("/plot/model", {**t, "wrench": _named(_WRENCH, m["wrench"]), "pose_seq": float(m["pose_seq"][0])}))
        elif k == "state" and self.due("/plot/state", m.t_sample):     # 500 Hz, slow: at view_hz
            s, md = int(m["state"][0]), int(m["mode"][0])
            out.append(("/plot/state", {**t, "state": float(s), "state_name": STATES[s] if 0 <= s < len(STATES) else "?",
                                        "mode": float(md), "mode_name": MODES[md] if 0 <= md < len(MODES) else "?",
                                        "t_protocol": float(m["t_protocol"][0]), "load": _named(_WRENCH, m["load"]),
                                        "safe": float(bool(m.flags & FLAG_SAFE))}))
        elif k == "event":
            from foxglove.messages import Log, LogLevel
            code = int(m["code"][0])
            level = LogLevel.Info if code in (7, 8) else LogLevel.Error
            out.append((EVENTS_TOPIC, Log(timestamp=_stamp(log_ns), level=level, name=m.source,
                                          message=f"event {code} {EVENT_CODES.get(code, 'unknown')} at "
                                                  f"t = {float(m['t_event'][0]):.3f} s")))
        return out

    def view(self, pose: np.ndarray, t_sample: float, t_ns: int) -> list:
        """/tf, /scene and /plot/elements at one pose."""
        self.views += 1
        el = self.scene.elements(pose)
        out = [(TF_TOPIC, self.scene.transforms(pose, t_ns)),
               (SCENE_TOPIC, self.scene.scene(pose, self.Q, el, t_ns))]
        if el is not None:
            out.append(("/plot/elements", {"t_sample": t_sample, **el}))
        return out


def _schema_of(topic: str, msg) -> tuple[str, str, bytes, str]:
    """(schema name, schema encoding, schema data, message encoding) of a channel message."""
    if isinstance(msg, dict):
        name, fields = PLOTS[topic]
        return name, "jsonschema", json.dumps(_json_schema(name, fields)).encode(), "json"
    s = type(msg).get_schema()
    return s.name, s.encoding, bytes(s.data), "protobuf"


def _live_schemas() -> dict[str, tuple[str, str, bytes, str]]:
    """topic -> :func:`_schema_of` of every channel the live view can serve: :data:`PLOTS` and
    the three protobuf channels (their message types known before any message)."""
    from foxglove.messages import FrameTransforms, Log, SceneUpdate
    out = {t: _schema_of(t, {}) for t in PLOTS}
    for topic, cls in ((TF_TOPIC, FrameTransforms), (SCENE_TOPIC, SceneUpdate), (EVENTS_TOPIC, Log)):
        sch = cls.get_schema()
        out[topic] = (sch.name, sch.encoding, bytes(sch.data), "protobuf")
    return out


def _data_of(msg) -> bytes:
    return json.dumps(msg, allow_nan=False).encode() if isinstance(msg, dict) else bytes(msg.encode())


def _scene_of(rec, mode: str | None, facets: str | None, implant: str | None, params: str | None) -> Scene:
    run = rec.run
    mode = mode or run.get("mode") or "virtual"
    return Scene(mode if mode in MODES else "virtual", facets or run.get("model") or "cylinder",
                 implant or run.get("implant"), params=params or run.get("params"))


def export(recording_path: str | Path, out_path: str | Path, key: bytes = b"", *,
           allow_unauthenticated: bool = False, run_id: bytes | None = None, mode: str | None = None,
           facets: str | None = None, implant: str | None = None, params: str | None = None,
           view_hz: float = VIEW_HZ, plot_hz: float | None = PLOT_HZ) -> dict:
    """Write the standard channels of a recording into a new MCAP file ``out_path`` (atomically):
    :data:`PLOTS` (JSON), /tf, /scene and /events (protobuf, Foxglove's schemas), the
    recording's metadata, a ``spinehil.authentication`` record and a ``spinehil.foxglove``
    record (channels, counts, rates). ``log_time`` and ``publish_time`` are the source
    message's. The messages are read and verified by :func:`spinehil.hil.recorder.read_recording`
    (with the run ``key``; without it an InputError unless ``allow_unauthenticated``). ``mode``,
    ``facets``, ``implant`` and ``params`` (the vertebra parameter set) default to the
    recording's metadata. Returns a summary with the
    messages per topic and the seconds it took. ``view_hz``, ``plot_hz``: the rates of
    :class:`Views` (run time)."""
    from mcap.writer import CompressionType, Writer

    from spinehil.hil.recorder import UNKNOWN_RUN, _check_one_run, _unauthenticated_note, read_recording
    t0 = time.perf_counter()
    rec = read_recording(recording_path, key, run_id)
    rec.refuse_unauthenticated(allow_unauthenticated, "Foxglove export")
    _check_one_run(rec)
    views = Views(_scene_of(rec, mode, facets, implant, params), view_hz, plot_hz)
    merged = sorted(((lt, i, m) for topic, msgs in rec.messages.items()
                     for i, (m, lt) in enumerate(zip(msgs, rec.log_time_ns[topic]))), key=lambda e: (e[0], e[1]))
    counts: dict[str, int] = {}

    def w(tmp: str) -> None:
        with open(tmp, "wb") as f:
            wr = Writer(f, compression=CompressionType.ZSTD)
            wr.start(profile="", library="spinehil foxglove export")
            for name, data in rec.metadata.items():
                wr.add_metadata(name, data)
            wr.add_metadata("spinehil.authentication", {
                "authenticated": "true" if rec.authenticated else "false", "run_id": rec.run_id or UNKNOWN_RUN,
                "note": "verified with the run key" if rec.authenticated else _unauthenticated_note(recording_path)})
            chans: dict[str, int] = {}
            for lt, _, m in merged:
                for topic, msg in views.on(m, lt):
                    if topic not in chans:
                        name, enc, data, menc = _schema_of(topic, msg)
                        chans[topic] = wr.register_channel(topic, menc, wr.register_schema(name, enc, data))
                    wr.add_message(chans[topic], log_time=lt, data=_data_of(msg), publish_time=m.t_send_ns,
                                   sequence=counts.get(topic, 0))
                    counts[topic] = counts.get(topic, 0) + 1
            wr.add_metadata("spinehil.foxglove", {"source": str(recording_path), "view_hz": str(view_hz),
                                                  "plot_hz": str(plot_hz),
                                                  "mode": views.scene.mode,
                                                  "channels": json.dumps(counts, sort_keys=True)})
            wr.finish()
    write_atomic(out_path, w)
    return {"out": str(out_path), "source_messages": rec.n_messages, "channels": counts,
            "authenticated": rec.authenticated, "seconds": time.perf_counter() - t0,
            "mode": views.scene.mode}


COMPANION = "run_foxglove.mcap"      # the run folder's standard-encoded copy


def export_run(summary: dict, key: bytes, params: str | None = None) -> dict:
    """The launcher's post-run step: :func:`export` of the run's recording into
    ``<run folder>/run_foxglove.mcap`` with the run's mode, facets and implant (a run summary of
    :func:`spinehil.hil.launcher.run_hil`). Returns ``foxglove`` (the path) and ``foxglove_s``
    (seconds), or ``foxglove_error``: the run's outcome does not depend on it."""
    if not summary.get("recording"):
        return {}
    try:
        res = export(summary["recording"], Path(summary["out"]) / COMPANION, key, mode=summary.get("mode"),
                     facets=summary.get("facets"), implant=summary.get("implant"), params=params)
    except Exception as exc:           # noqa: BLE001 (the run stands without its Foxglove copy)
        return {"foxglove_error": f"{type(exc).__name__}: {exc}"}
    return {"foxglove": res["out"], "foxglove_s": round(res["seconds"], 2)}


# ------------------------------------------------------------------ live

LIVE_STREAMS = ("sensors", "valves", "pose", "wrench", "state", "status", "event")


class RecordingTail:
    """The messages a recorder has flushed into a recording it is still writing, read
    incrementally (each complete record once; a half-written last record waits for the next
    poll). ``path``: the recording, or a run folder: then the newest ``*.mcap`` there modified
    since this object was made (the run's own recording, which the recorder creates at its start;
    the companion file excluded). :meth:`poll` returns the new (topic, payload) in file order."""

    def __init__(self, path: str | Path):
        self.where, self.file = Path(path), None
        self.pos, self.t0 = 0, time.time() - 2.0
        self.topics: dict[int, str] = {}
        self.complete = False

    def _find(self) -> Path | None:
        if self.where.suffix == ".mcap":
            return self.where if self.where.exists() else None
        found = [p for p in self.where.glob("*.mcap") if p.name != COMPANION and p.stat().st_mtime >= self.t0]
        return max(found, key=lambda p: p.stat().st_mtime) if found else None

    def poll(self) -> list[tuple[str, bytes]]:
        from mcap.data_stream import ReadDataStream
        from mcap.opcode import Opcode
        from mcap.records import Channel, Chunk, Message as McapMessage
        from mcap.stream_reader import breakup_chunk

        from spinehil.hil.recorder import MCAP_MAGIC, _RECORD_HEAD
        if self.file is None:
            self.file = self._find()
            if self.file is None:
                return []
        out: list[tuple[str, bytes]] = []
        with open(self.file, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if self.pos == 0:
                if size < len(MCAP_MAGIC) or f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                    return []
                self.pos = len(MCAP_MAGIC)
            f.seek(self.pos)
            while not self.complete and self.pos + _RECORD_HEAD.size <= size:
                op, length = _RECORD_HEAD.unpack(f.read(_RECORD_HEAD.size))
                if self.pos + _RECORD_HEAD.size + length > size:
                    break                          # still being written
                body = f.read(length)
                self.pos += _RECORD_HEAD.size + length
                if op == Opcode.FOOTER:
                    self.complete = True
                elif op in (Opcode.CHUNK, Opcode.CHANNEL, Opcode.MESSAGE):
                    stream = ReadDataStream(io.BytesIO(body))
                    recs = (breakup_chunk(Chunk.read(stream)) if op == Opcode.CHUNK else
                            [Channel.read(stream)] if op == Opcode.CHANNEL else [McapMessage.read(stream, length)])
                    for r in recs:
                        if isinstance(r, Channel):
                            self.topics[r.id] = r.topic
                        elif isinstance(r, McapMessage) and r.channel_id in self.topics:
                            out.append((self.topics[r.channel_id], r.data))
        return out


def _zenoh_source(sess, rig: str):
    """(poll, close) over Zenoh: the run's streams (not the heartbeats) into small rings, which
    drop their oldest samples when this process is slow (no Python in the network thread)."""
    import zenoh
    k = keys(rig)
    subs = {s: sess.declare_subscriber(k[s], zenoh.handlers.RingChannel(256 if s == "event" else 16))
            for s in LIVE_STREAMS}

    def poll() -> list[tuple[str, bytes]]:
        out = []
        for s, sub in subs.items():
            while (r := sub.try_recv()) is not None:
                out.append((k[s], bytes(r.payload)))
        return out

    def close() -> None:
        for sub in subs.values():
            sub.undeclare()
    return poll, close


def live(rig: str, key: bytes, run_id: bytes, connect: list[str] | None = None, listen: list[str] | None = None,
         zenoh_mode: str = "peer", host: str = LIVE_HOST, port: int = LIVE_PORT, rate_hz: float = LIVE_HZ,
         mode: str = "virtual", facets: str = "cylinder", implant: str | None = None,
         params: str | None = None, stop=None, recording: str | Path | None = None) -> dict:
    """Serve the standard channels of a running run over the Foxglove WebSocket protocol
    (foxglove-sdk's server on ``host:port``) until ``stop()`` is true.

    Source: with ``recording`` (a file or the run folder), the recording as the recorder flushes
    it (:class:`RecordingTail`: no link to the run's processes at all; what `spinehil run --live`
    uses); else a Zenoh session (``connect``, ``listen``, ``zenoh_mode``) subscribed to the run's
    streams (for a view on another host). ``rate_hz`` times a second (wall time) it takes the
    newest message of each stream that passes the run key's checks
    (:class:`spinehil.hil.messages.Inbox`: tag, run id, source, sequence; every event) and
    publishes what :class:`Views` makes of them. It publishes nothing to the run, so the run's
    outcome cannot depend on it. Returns its counts."""
    import contextlib

    import foxglove
    if not rate_hz > 0:
        raise InputError(f"live rate {rate_hz} Hz: must be > 0")
    views = Views(Scene(mode, facets, implant, params=params), None, None)
    inbox = Inbox(Codec(key, run_id))
    stream_of = {keys(rig)[s]: s for s in LIVE_STREAMS}
    ctx = foxglove.Context()
    # every channel before the server: a channel added while a client connects and subscribes
    # was, now and then, unknown to the server at the client's subscribe ("attempted to
    # subscribe to unknown channel"), and the client got none of its messages
    chans: dict[str, object] = {
        topic: foxglove.Channel(topic, schema=foxglove.Schema(name=name, encoding=enc, data=sdata),
                                message_encoding=menc, context=ctx)
        for topic, (name, enc, sdata, menc) in _live_schemas().items()}
    server = foxglove.start_server(name=f"spinehil {rig}", host=host, port=port, context=ctx)
    served: set[str] = set()
    counts = {"published": 0, "accepted": 0, "received": 0}
    with contextlib.ExitStack() as stack:
        stack.callback(server.stop)
        if recording is not None:
            poll = RecordingTail(recording).poll
        else:
            from spinehil.hil.transport import session
            poll, close = _zenoh_source(stack.enter_context(session(listen, connect, zenoh_mode, key)), rig)
            stack.callback(close)
        print(json.dumps({"live": f"ws://{host}:{server.port}", "rig": rig, "rate_hz": rate_hz,
                          "source": str(recording) if recording is not None else "zenoh"}), flush=True)
        t_start, cpu0 = time.monotonic(), _cpu_s()          # serving from here (the imports and model built)
        while not (stop and stop()):
            t_next = time.monotonic() + 1.0 / rate_hz
            now_ns = time.time_ns()
            waiting: dict[str, list[bytes]] = {}
            for topic, data in poll():
                if topic in stream_of:
                    waiting.setdefault(stream_of[topic], []).append(data)
                    counts["received"] += 1
            for s, payloads in waiting.items():
                # events: each one; other streams: the newest that passes the checks
                for data in (payloads if s == "event" else reversed(payloads)):
                    m = inbox.take(data, s)
                    if m is None:
                        continue
                    counts["accepted"] += 1
                    for topic, msg in views.on(m, now_ns):
                        chans[topic].log(_data_of(msg), log_time=now_ns)
                        served.add(topic)
                        counts["published"] += 1
                    if s != "event":
                        break
            time.sleep(max(0.0, t_next - time.monotonic()))
    return {**counts, "rejected": inbox.rejected, "reasons": inbox.reasons, "channels": sorted(served),
            "serving_cpu_s": round(_cpu_s() - cpu0, 2), "serving_wall_s": round(time.monotonic() - t_start, 2)}


def _cpu_s() -> float:
    """This process's CPU time so far [s] (user + system)."""
    import resource
    use = resource.getrusage(resource.RUSAGE_SELF)
    return use.ru_utime + use.ru_stime


# ------------------------------------------------------------------ command line

def build_parser() -> argparse.ArgumentParser:
    from spinehil.hil.transport import DEFAULT_PORT
    ap = argparse.ArgumentParser(prog="python -m spinehil.hil.foxglove_view", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("export", help="standard channels of a recording into a companion MCAP file")
    e.add_argument("recording")
    e.add_argument("output")
    e.add_argument("--key-file", help="run key file (its bytes) to authenticate the messages")
    e.add_argument("--run-id", help="the run's id (16 hex digits) where the recording's metadata lack it")
    e.add_argument("--allow-unauthenticated", action="store_true",
                   help="without --key-file: export the unauthenticated messages anyway (marked so)")
    e.add_argument("--implant", help="implant mode: the implant's name (default: the recording's metadata)")
    e.add_argument("--params", help="the model's vertebra parameter set (name or TOML; default: the metadata's)")
    e.add_argument("--view-hz", type=float, default=VIEW_HZ, help="rate of /tf, /scene, /plot/elements, /plot/state [Hz]")
    e.add_argument("--plot-hz", type=float, default=PLOT_HZ, help="rate of /plot/legs, /plot/pose, /plot/model [Hz]; "
                                                                 "0: every message")
    lv = sub.add_parser("live", help="serve a running run's standard channels over the Foxglove WebSocket protocol")
    lv.add_argument("--rig", default="sim")
    lv.add_argument("--recording", help="read the run from its recording as the recorder writes it (the file, or "
                                        "the run folder: its newest .mcap); without it, subscribe over Zenoh")
    lv.add_argument("--key-file", required=True, help="the run key file")
    lv.add_argument("--run-id", required=True, help="the run's id (16 hex digits)")
    lv.add_argument("--connect", action="extend", nargs="+",
                    help=f"Zenoh endpoints to connect to (repeatable; default tcp/127.0.0.1:{DEFAULT_PORT})")
    lv.add_argument("--listen", action="extend", nargs="+", help="Zenoh endpoints to listen on (repeatable)")
    lv.add_argument("--zenoh-mode", choices=["peer", "client"], default="peer")
    lv.add_argument("--host", default=LIVE_HOST, help="address the WebSocket server binds to")
    lv.add_argument("--port", type=int, default=LIVE_PORT, help="WebSocket port (0: a free one)")
    lv.add_argument("--rate", type=float, default=LIVE_HZ, help="messages per channel and second [Hz]")
    lv.add_argument("--mode", choices=list(MODES), default="virtual")
    lv.add_argument("--model", dest="facets", choices=["cylinder", "hyperellipsoid"], default="cylinder")
    lv.add_argument("--implant")
    lv.add_argument("--params", help="the model's vertebra parameter set (name or TOML)")
    return ap


def main(argv: list[str] | None = None) -> int:
    from spinehil.hil.transport import DEFAULT_PORT, read_key
    args = build_parser().parse_args(argv)
    try:
        key = read_key(args.key_file)
        run_id = parse_run_id(args.run_id) if args.run_id else None
        if args.cmd == "export":
            print(json.dumps(export(args.recording, args.output, key, allow_unauthenticated=args.allow_unauthenticated,
                                    run_id=run_id, implant=args.implant, params=args.params,
                                    view_hz=args.view_hz, plot_hz=args.plot_hz or None), indent=2))
        else:
            stop = {"now": False}

            def _stop(signum, frame) -> None:
                stop["now"] = True
            signal.signal(signal.SIGTERM, _stop)
            signal.signal(signal.SIGINT, _stop)
            print(json.dumps(live(args.rig, key, run_id, args.connect or [f"tcp/127.0.0.1:{DEFAULT_PORT}"],
                                  args.listen or [], args.zenoh_mode, args.host, args.port, args.rate, args.mode,
                                  args.facets, args.implant, args.params, stop=lambda: stop["now"],
                                  recording=args.recording)), flush=True)
    except SpinehilError as exc:
        print(f"spinehil.hil.foxglove_view: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
