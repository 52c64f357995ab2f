"""What sits in the simulated rig's specimen slot, by mode (docs/hil.md, Modes and frames).

- virtual: nothing (:func:`free_slot`): the model node renders the whole segment;
- implant: a model implant of :mod:`vertebra_model.implants` (:func:`implant_of`, named by
  :func:`implant_name`) between TCP and rack, as :class:`ImplantSpecimen`; the model node
  renders the tissues without the disc, an articulating implant's centre from
  :func:`share_axes_of`;
- wrench: the protocol's specimen (:func:`specimen_of`: its spring, else the chapter-5 shaft).

Units SI: m, rad, N, Nm; stiffness N/m, Nm/rad; damping Ns/m, Nms/rad.
"""

from __future__ import annotations

import numpy as np

from spinehil.core.errors import InputError
from spinehil.core.spatial import so3_log
from spinehil.hil.nodes import reference_K5, wrench_on_tcp

# [kg x3, kg m^2 x3] the mass and inertia the jig's structural damping (a fraction of
# critical, no source) is sized against for the spring and implant specimens: a design value
# of the simulated rig, not the platform's data (platform_ctrl/params/hexaspine_2010.toml:
# 5 kg, 0.021, 0.021, 0.042 kg m^2). The implant tests were measured with it; the file's
# values move the ball and socket's by up to 0.49 deg (docs/hil.md, "The coupling's design
# inertia"). The chapter-5 shaft and C5C6Specimen use the file's values.
JIG_DESIGN_INERTIA = np.array([5.0] * 3 + [0.03] * 3)


def specimen_of(protocol):
    """The simulated rig's specimen a wrench-mode protocol declares (default: the shaft)."""
    from platform_ctrl.plant import LinearSpecimen, rigid_shaft
    sp = getattr(protocol, "specimen", None)
    if sp is not None and sp.type == "spring" and sp.stiffness is not None:
        K = np.diag(np.asarray(sp.stiffness, float)) if np.ndim(sp.stiffness) == 1 else np.asarray(sp.stiffness)
        # 5 % damping against the jig's design mass and inertia
        D = np.diag(2 * 0.05 * np.sqrt(np.diag(K) * JIG_DESIGN_INERTIA))
        return LinearSpecimen(K, D, "spring")
    return rigid_shaft()


IMPLANTS = ("elastomeric", "ball_socket")


def implant_name(protocol=None, name: str | None = None) -> str:
    """Which model implant an implant-mode run mounts on the simulated rig: ``name``, else
    the protocol's ``[specimen] type`` (elastomeric or ball_socket), else the elastomeric disc."""
    if name is None:
        sp = getattr(protocol, "specimen", None)
        name = sp.type if sp is not None and sp.type in IMPLANTS else "elastomeric"
    if name not in IMPLANTS:
        raise InputError(f"implant {name!r}: expected one of {', '.join(IMPLANTS)}")
    return name


def tissue_params(protocol):
    """The vertebra parameter set an implant protocol names for the tissues the model renders
    around the implant (``[specimen] params``), else None (the default set)."""
    return getattr(getattr(protocol, "specimen", None), "params", None)


def implant_at(name: str, intact) -> object:
    """The model implant ``name`` (its own default parameters) inserted at the unloaded pose of
    the intact segment ``intact`` (a :class:`vertebra_model.model.Segment` with its disc), centred
    on that segment's disc centre (the ball's centre of rotation the usual distance below it):
    where rig and model place K5 for those tissues (:func:`~spinehil.hil.nodes.reference_K5`),
    so the implant is unloaded in the slot at the neutral TCP (docs/implants.md, "Reference pose")."""
    from vertebra_model.implants import (
        BALL_COR_BELOW_DISC_CENTRE_M,
        BallSocketImplant,
        ElastomericDisc,
        intact_reference_pose,
    )
    R, p = intact_reference_pose(intact)
    D = p + R @ intact.params.o_K5
    if implant_name(name=name) == "elastomeric":
        return ElastomericDisc(reference=(R, p), centre=D)
    return BallSocketImplant(reference=(R, p), centre=D - np.array([0.0, 0.0, BALL_COR_BELOW_DISC_CENTRE_M]))


def implant_of(protocol=None, name: str | None = None, params=None):
    """The model implant for :func:`implant_name`, inserted among the tissues of the vertebra
    parameter set ``params`` (a name, TOML path or SegmentParams), else the protocol's
    (:func:`tissue_params`), else the default set (:func:`implant_at`). An implant referred
    to another set's pose starts loaded: the thesis set's unloaded pose lies 0.30 mm and
    0.12 deg from the default set's, a 200 N start on the ball."""
    from vertebra_model.implants import BallSocketImplant, ElastomericDisc
    from vertebra_model.model import Segment
    from vertebra_model.parameters import resolve_params
    name = implant_name(protocol, name)
    sp = resolve_params(tissue_params(protocol) if params is None else params)
    if sp is None:                               # the default set: the implants' own defaults
        return ElastomericDisc() if name == "elastomeric" else BallSocketImplant()
    return implant_at(name, Segment(sp))


def share_axes_of(implant) -> tuple[str, np.ndarray | None]:
    """The model node's ``share_axes`` and ``share_centre`` for an implant (an object or its
    name): ``forces`` through the ball's centre [m, K6] for an articulating (ball-and-socket)
    implant, which transmits no moment beyond its friction; else ``all``."""
    if isinstance(implant, str):
        implant = implant_of(name=implant) if implant in IMPLANTS else None
    if getattr(implant, "name", "") == "ball_socket":
        return "forces", np.asarray(implant.centre, float).copy()
    return "all", None


def free_slot():
    """Nothing between TCP and rack (virtual specimen): a zero specimen."""
    from platform_ctrl.plant import LinearSpecimen
    return LinearSpecimen(np.zeros((6, 6)), np.zeros((6, 6)), "none")


class ImplantSpecimen:
    """A physical implant between TCP (C6 side) and rack (C5 side) for the simulated rig:
    the implant model's wrench on C5 at the measured TCP pose, carried across the
    substeps by its finite-difference tangent (as :class:`~platform_ctrl.plant.C5C6Specimen`).

    Damping D [Ns/m, Nms/rad, at the TCP, K0 axes]: the implant's own viscous
    term (finite differences in the twist at the implanted pose), at least
    5 % of critical against JIG_DESIGN_INERTIA on each axis (the jig's structural
    damping): without its damping a stiff implant
    rings in the force loop (docs/hil.md, "Rig bug found and fixed").
    """

    name = "implant"

    def __init__(self, implant, geometry, zeta_min: float = 0.05, T_0K5=None):
        self.implant = implant
        # K5 in K0 at the neutral TCP (R, p [m]): where the rig holds C5 (default: the default set's)
        self.R_0K5, self.p_0K5 = reference_K5(geometry) if T_0K5 is None else T_0K5
        self.p_ref = geometry.p_EE0.copy()
        self.R_ref = np.eye(3)
        self.K = np.zeros((6, 6))
        D = np.zeros((6, 6))
        state = getattr(implant, "state", None)
        state = None if state is None else np.copy(state)
        zero = np.zeros(6)
        h, hv = 1e-6, 1e-4
        for j in range(6):
            d = np.zeros(6)
            d[j] = h
            self.K[:, j] = -(self._w(d) - self._w(-d)) / (2 * h)
            d[j] = hv
            D[:, j] = -(self._w(zero, d) - self._w(zero, -d)) / (2 * hv)
        if state is not None:
            implant.reset(state)                  # the probes must not move a friction anchor
        floor = 2 * zeta_min * np.sqrt(np.abs(np.diag(self.K)) * JIG_DESIGN_INERTIA)
        D = 0.5 * (D + D.T)
        self.D = D + np.diag(np.maximum(floor - np.diag(D), 0.0))

    def _w(self, x: np.ndarray, tcp_twist: np.ndarray | None = None) -> np.ndarray:
        """The implant's wrench on the platform (C6 side) at TCP displacement x [m, rad]
        and TCP twist [m/s, rad/s, K0] (None: static), at the TCP, K0 axes."""
        return wrench_on_tcp(self.implant.wrench, x, tcp_twist, self.p_ref, self.R_0K5, self.p_0K5)

    def update(self, R, p, twist):
        """The reference wrench w_ref [N, Nm at the TCP, K0 axes] of the rig's linear specimen
        (:class:`~platform_ctrl.plant.LinearSpecimen`) at the TCP pose (R, p [m] in K0): the
        implant's static wrench there plus K x, so that w_ref - K x is that wrench and K carries
        it across the substeps; the twist acts through ``D``."""
        x = np.concatenate([p - self.p_ref, so3_log(np.ascontiguousarray(R @ self.R_ref.T))])
        return self._w(x) + self.K @ x
