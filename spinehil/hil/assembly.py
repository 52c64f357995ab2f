"""A HIL run assembled once: which nodes a mode needs, how each is built, and their streams.

:func:`build` returns the run's :class:`Part` s, each a node with the streams it declares
(:mod:`spinehil.hil.nodes`: ``inputs``, ``outputs``, ``wake``) and the name of its process
and liveliness token. The runners only wire what it returns: :class:`spinehil.hil.lockstep.Lockstep`
routes every part's outputs to the inputs of the others in one process, and
:mod:`spinehil.hil.realtime` runs one part per process (``build(..., only=ROLE)``) with a
Zenoh subscriber per input and a publisher per output. A new stream therefore touches only
:mod:`spinehil.hil.messages` and the nodes that consume or produce it. (As Drake's diagram
builder with declared ports, without the ports' types.)

Choices made here and nowhere else: the nodes of each mode (:func:`roles`), what sits in
the specimen slot (:mod:`spinehil.hil.specimens`), the tissues the model renders (the
whole segment in virtual mode, the segment without its disc in implant mode), an
articulating implant's coupling, and each process's name (:func:`process_name`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable

from spinehil.core.errors import InputError
from spinehil.hil.messages import MODES, NO_RUN, Codec, supervisor_watch_s
from spinehil.hil.nodes import DEADLINE_S, HEARTBEAT_BACKSTOP_S, ControllerNode, ModelNode, ReplayRigNode, RigNode, SupervisorNode
from spinehil.hil.specimens import (ImplantSpecimen, free_slot, implant_of, share_axes_of, specimen_of,
                                    tissue_params)

ROLES = ("supervisor", "rig", "controller", "model")   # also the order a lockstep tick runs them in


@dataclass
class Part:
    """One node of a run and its declared streams.

    ``role``: supervisor, rig, controller or model; ``name``: its process and liveliness
    token (``spinehil/<rig>/alive/<name>``); ``inputs``: stream -> handler
    ``(payload, now [s]) -> [(stream, payload)]``; ``outputs``: the streams it publishes;
    ``wake``: the inputs it answers at once (in real time they wake its loop, the others
    wait for its next tick); ``period`` [s]: its ``tick``'s, None when it has none;
    ``make``: builds another node as this one (a throwaway that warms a process up).
    """

    role: str
    name: str
    node: object
    inputs: dict[str, Callable]
    outputs: tuple[str, ...]
    wake: tuple[str, ...]
    period: float | None
    make: Callable[[], object] | None = None


def part(role: str, node, name: str | None = None, make: Callable[[], object] | None = None) -> Part:
    """The :class:`Part` of ``node`` from the streams its class declares (``inputs``, one
    ``on_<stream>`` handler each; ``outputs``; ``wake``) and its ``period``."""
    if role not in ROLES:
        raise InputError(f"part {role!r}: expected one of {', '.join(ROLES)}")
    inputs = {st: getattr(node, f"on_{st}") for st in node.inputs}
    return Part(role, name or role, node, inputs, tuple(node.outputs), tuple(getattr(node, "wake", ())),
                getattr(node, "period", None) if hasattr(node, "tick") else None, make)


def roles(mode: str) -> tuple[str, ...]:
    """The nodes a run in ``mode`` has: a model only in virtual and implant mode."""
    if mode not in MODES:
        raise InputError(f"mode {mode!r}: expected one of {', '.join(MODES)}")
    return ROLES if mode in ("virtual", "implant") else ROLES[:3]


def process_name(role: str) -> str:
    """The process and liveliness token name of a role: the role itself (docs/interfaces.md,
    ``--expect rig,controller,model,recorder``). A process taking over a running one's stream
    declares the same name: the role stays alive while either runs."""
    return role


def build(mode: str | None, protocol=None, *, facets: str = "cylinder", controller: str = "improved",
          effects=None, seed: int = 0, key: bytes = b"", specimen=None, implant=None, models=None,
          replay=None, deadline_s: float = DEADLINE_S, takeover: bool = False, geometry=None,
          only: str | Iterable[str] | None = None, run_id: bytes = NO_RUN, params=None,
          calibration=None, rig_truth=None, rig_sensor_error=None, T_0K5=None) -> list[Part]:
    """The parts of a run of ``protocol`` on the simulated rig, in :data:`ROLES` order.

    ``mode``: virtual (nothing in the specimen slot; the model renders the whole segment),
    implant (``implant`` between TCP and rack: an object with ``wrench(R_K6_K5, p_K6_K5,
    twist)`` or a name of :data:`~spinehil.hil.specimens.IMPLANTS`, default the protocol's;
    the model renders the tissues without disc) or wrench (``specimen``, default the
    protocol's, else the chapter-5 shaft; no model); None: the protocol's.
    ``facets``: the model's facet law; ``controller``: improved or thesis; ``effects``: the
    simulated plant's (:class:`platform_ctrl.plant.Effects`, default all); ``seed``: its
    spread and noise; ``key``: the run key (b"": no authentication); ``run_id``: the run's id
    (:func:`spinehil.hil.messages.new_run_id`; every process of a run has the same); ``models``: the
    identified actuator models (default :func:`platform_ctrl.actuator_model.load_identified`);
    ``replay``: a channel CSV the rig replays instead of simulating; ``deadline_s`` [s]: the
    controller's deadline of the 1 kHz sensor and wrench streams (the supervisor's status
    deadline is twice that, 50 ms at least); ``takeover``: the model takes over a running
    model's stream; ``geometry``: the platform (default its parameter file); ``only``: a
    role or roles to build (a real-time process builds its own). ``params``: the model's
    vertebra parameter set (a name or TOML path, default the shipped one; ``spinehil residual
    --report`` writes an augmented one); ``calibration``: the sensor calibration the
    controller applies to its measurements (:class:`platform_ctrl.calibration.Calibration`,
    default none); ``rig_truth``: the simulated rig's truth-plant parameters
    (:func:`platform_ctrl.plant.load_truth`, default the shipped file); ``rig_sensor_error``: a
    calibration whose forward map the simulated rig's sensors read through (an error the
    controller's models do not know; ``spinehil bench close-loop``). ``T_0K5``: K5 in K0 (R, p
    [m]) at the neutral TCP for the implant's rig slot and the model node (default
    :func:`~spinehil.hil.nodes.reference_K5`, the default set's unloaded pose; a population
    specimen is mounted at its own, ``spinehil.population``).
    """
    from platform_ctrl.geometry import load_platform
    from platform_ctrl.plant import Effects

    mode = mode or getattr(protocol, "mode", None)
    if mode is None:
        raise InputError("build: give the mode (or a protocol that has one)")
    want = roles(mode)
    if only is not None:
        picked = (only,) if isinstance(only, str) else tuple(only)
        bad = [r for r in picked if r not in want]
        if bad:
            raise InputError(f"a {mode}-mode run has no {', '.join(bad)} node (it has {', '.join(want)})")
        want = tuple(r for r in want if r in picked)
    codec = Codec(key, run_id)
    g = load_platform() if geometry is None else geometry
    if params is None and mode == "implant":
        params = tissue_params(protocol)
    if T_0K5 is None and params is not None:
        from spinehil.hil.nodes import reference_K5
        T_0K5 = reference_K5(g, params)          # the slot and the model at these tissues' unloaded pose
    effects = Effects() if effects is None else effects
    if mode == "implant" and ("rig" in want or "model" in want):
        implant = implant_of(protocol, implant, params) if implant is None or isinstance(implant, str) else implant
    makers = {"supervisor": lambda: _supervisor(protocol, codec, mode, deadline_s),
              "rig": lambda: _rig(g, codec, mode, protocol, specimen, implant, effects, seed, replay, deadline_s,
                                  rig_truth, rig_sensor_error, T_0K5),
              "controller": lambda: _controller(g, codec, protocol, controller, effects, models, deadline_s,
                                                calibration),
              "model": lambda: _model(g, codec, mode, facets, implant, takeover, params, T_0K5)}
    parts = []
    for role in want:
        make = makers[role]()
        parts.append(part(role, make(), process_name(role), make))
    return parts


# ------------------------------------------------------------------ one factory per role
# Each returns a function that builds the node; called twice it builds two nodes that share
# what is expensive or stateful to build (the specimen, the tissues, the actuator models).

def _supervisor(protocol, codec: Codec, mode: str, deadline_s: float):
    if protocol is None:
        raise InputError("build: the supervisor needs a protocol")
    # the heartbeat watch is the backstop: each stall is caught first by its consumer's deadline
    # (the rig's valves, the controller's sensors, wrench and state), so it waits HEARTBEAT_BACKSTOP_S
    return lambda: SupervisorNode(protocol, codec, mode, status_deadline=supervisor_watch_s(deadline_s),
                                  heartbeat_deadline=max(HEARTBEAT_BACKSTOP_S, 2 * deadline_s))


def _rig(g, codec: Codec, mode: str, protocol, specimen, implant, effects, seed: int, replay, deadline_s: float,
         truth=None, sensor_error=None, T_0K5=None):
    if replay is not None:
        return lambda: ReplayRigNode(replay, codec)
    from platform_ctrl.plant import PlatformRig
    if mode == "virtual":
        spec = free_slot()
    elif mode == "implant":
        spec = ImplantSpecimen(implant, g, T_0K5=T_0K5)
    else:
        spec = specimen if specimen is not None else specimen_of(protocol)
    # with no specimen to hold it (virtual, implant) the legs start carrying the platform
    def plant():
        rig = PlatformRig(g, spec, truth=truth, effects=effects, seed=seed, carry_weight=mode != "wrench")
        if sensor_error is None:
            return rig
        from platform_ctrl.calibration import MiscalibratedRig
        return MiscalibratedRig(rig, sensor_error)
    return lambda: RigNode(plant(), codec, valve_deadline=deadline_s)


def _controller(g, codec: Codec, protocol, controller: str, effects, models, deadline_s: float, calibration=None):
    if models is None:
        from platform_ctrl.actuator_model import load_identified
        models = load_identified()
    limits = getattr(protocol, "limits", None)
    deadlines = {"sensors": deadline_s, "wrench": deadline_s, "state": deadline_s}
    return lambda: ControllerNode(g, models, codec, controller, limits=limits, deadlines=deadlines,
                                  expect_noise=effects.sensors, calibration=calibration, protocol=protocol)


def _model(g, codec: Codec, mode: str, facets: str, implant, takeover: bool, params=None, T_0K5=None):
    from vertebra_model.model import Segment
    from vertebra_model.parameters import resolve_params
    sp = resolve_params(params)                  # a name, a TOML or SegmentParams
    tissues = Segment(sp, facets=facets) if mode == "virtual" else Segment(sp, facets=facets, disc=False)
    share_axes, share_centre = share_axes_of(implant) if mode == "implant" else ("all", None)

    def make():
        node = ModelNode(tissues, g, codec, mode, facets, T_0K5=T_0K5, share_axes=share_axes,
                         share_centre=share_centre)
        node.takeover = takeover
        return node
    return make
