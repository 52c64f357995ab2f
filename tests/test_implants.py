"""Implant models and implanted load sharing (vertebra_model.implants)."""

import math

import numpy as np
import pytest

from spinehil.core.errors import InputError
from spinehil.core.spatial import so3_exp, transport
from tests.conftest import fd_stiffness
from vertebra_model.implants import (BALL_FRICTION_COEFFICIENT, BallSocketImplant, ElastomericDisc,
                                     _kinematics, cup_contact_tensor, implanted_equilibrium,
                                     intact_equilibrium, intact_reference_pose, load_sharing_report,
                                     sliding_stiffness)
from vertebra_model.model import Segment

RNG = np.random.default_rng(7)
PRELOAD = np.array([0.0, 0.0, -49.0])


def random_q(scale=1.0):
    return np.concatenate([RNG.uniform(-2e-4, 2e-4, 3), RNG.uniform(-0.05, 0.05, 3)]) * scale


@pytest.fixture(scope="module")
def no_disc(params):
    return Segment(params, disc=False)


@pytest.fixture(scope="module")
def disc_only(params):
    return Segment(params, elements=("disc",))


@pytest.fixture(scope="module")
def ref():
    return intact_reference_pose()


def pose_about(ref, centre, d, theta):
    """Pose of K5 with the C5 point at ``centre`` (at the reference) moved by d and turned by theta."""
    R_ref, p_ref = ref
    R = so3_exp(theta) @ R_ref
    c_K5 = R_ref.T @ (centre - p_ref)
    return R, centre + d - R @ c_K5


# ------------------------------------------------------------------ Segment(disc=False)

def test_segment_without_disc_plus_disc_only_is_intact(segment, no_disc, disc_only):
    assert no_disc.elements == ("ligaments", "facets")
    for _ in range(5):
        q = random_q()
        R, p = segment.pose_from_q(q)
        twist = np.concatenate([RNG.normal(0, 1e-3, 3), RNG.normal(0, 0.1, 3)])
        for tw in (None, twist):
            w = segment.wrench(R, p, tw, precise=True)
            parts = no_disc.wrench(R, p, tw, precise=True) + disc_only.wrench(R, p, tw, precise=True)
            assert parts == pytest.approx(w, rel=1e-9, abs=1e-9)
        e, e0, e1 = segment.evaluate(q, tangent=True), no_disc.evaluate(q, tangent=True), \
            disc_only.evaluate(q, tangent=True)
        assert e0.tau + e1.tau == pytest.approx(e.tau, rel=1e-9, abs=1e-9)
        assert e0.stiffness + e1.stiffness == pytest.approx(e.stiffness, rel=1e-9, abs=1e-6)
        assert np.all(e0.tau_disc == 0.0)


def test_segment_without_disc_tangent_matches_finite_differences(no_disc):
    q = random_q()
    K = no_disc.evaluate(q, tangent=True).stiffness
    K_fd = fd_stiffness(no_disc, q)
    assert np.abs(K - K_fd).max() <= 1e-5 * np.abs(K_fd).max()


def test_disc_keyword_is_checked(params):
    with pytest.raises(InputError, match="disc="):
        Segment(params, disc="no")
    assert Segment(params, elements=("ligaments",), disc=False).elements == ("ligaments",)


# ------------------------------------------------------------------ conventions

@pytest.mark.parametrize("make", [ElastomericDisc, BallSocketImplant])
def test_wrench_about_K5_does_the_virtual_work_of_the_generalized_force(no_disc, make):
    """The moment is about the K5 origin: J_K5^T w equals the work of w moved to the K6 origin."""
    imp = make()
    q = no_disc.q_from_pose(*imp.reference) + random_q(0.5)
    R, p, J_K5 = _kinematics(no_disc, q)
    w, _ = imp.static_wrench(R, p)
    J = no_disc.evaluate(q).J                                  # twist at the world origin
    assert J_K5.T @ w == pytest.approx(J.T @ transport(w, p, np.zeros(3)), rel=1e-10, abs=1e-12)


# ------------------------------------------------------------------ elastomeric disc

def test_elastomeric_zero_at_reference_and_damping_dissipates(ref):
    disc = ElastomericDisc()
    assert disc.wrench(*ref) == pytest.approx(np.zeros(6), abs=1e-12)
    twist = np.array([1e-3, -2e-3, 5e-4, 0.1, -0.05, 0.02])
    w = disc.wrench(*ref, twist)
    assert w @ twist < 0.0


@pytest.mark.parametrize("full", [False, True])
def test_elastomeric_finite_difference_stiffness_is_the_matrix(ref, full):
    if full:
        A = RNG.normal(size=(6, 6))
        K = A @ A.T * 1e3 + np.diag([6e5, 5e4, 5e4, 17, 17, 17])
        disc = ElastomericDisc(stiffness=K)
    else:
        disc = ElastomericDisc()
        K = disc.stiffness
    c0 = disc.centre

    def w_centre(x):
        R, p = pose_about(ref, c0, x[:3], x[3:])
        return transport(disc.wrench(R, p), p, disc.centre_now(R, p))

    K_fd = np.zeros((6, 6))
    for j, h in enumerate([1e-7] * 3 + [1e-6] * 3):
        dx = np.zeros(6)
        dx[j] = h
        K_fd[:, j] = -(w_centre(dx) - w_centre(-dx)) / (2 * h)
    assert K_fd == pytest.approx(K, rel=1e-6, abs=1e-6 * np.abs(K).max())
    if not full:
        assert np.diag(K) == pytest.approx([50e3, 50e3, 600e3] + [0.3 * 180 / math.pi] * 3)


def test_elastomeric_forces_are_minus_gradient_of_its_energy(no_disc):
    disc = ElastomericDisc()
    for _ in range(3):
        q = no_disc.q_from_pose(*disc.reference) + random_q(2.0)   # up to ~6 deg
        R, p, J_K5 = _kinematics(no_disc, q)
        tau = J_K5.T @ disc.wrench(R, p)
        grad = np.zeros(6)
        for j in range(6):
            dq = np.zeros(6)
            dq[j] = 1e-7
            grad[j] = (disc.elastic_energy(*no_disc.pose_from_q(q + dq))
                       - disc.elastic_energy(*no_disc.pose_from_q(q - dq))) / 2e-7
        assert tau == pytest.approx(-grad, rel=1e-6, abs=1e-8 * np.abs(tau).max())


# ------------------------------------------------------------------ ball and socket

def test_cup_tensor_limits():
    a = np.array([0.0, 0.0, 1.0])
    assert cup_contact_tensor(a, a) == pytest.approx(2 * math.pi / 3 * np.eye(3))
    assert cup_contact_tensor(a, -a) == pytest.approx(np.zeros((3, 3)))
    u = np.array([1.0, 0.0, 0.0])
    T = cup_contact_tensor(a, u)
    assert T @ u == pytest.approx([math.pi / 3, 0.0, 2.0 / 3.0])   # sideways push: half stiffness, lifts
    # continuous near the axis
    eps = np.array([1e-7, 0.0, 1.0]) / np.linalg.norm([1e-7, 0.0, 1.0])
    assert cup_contact_tensor(a, eps) == pytest.approx(2 * math.pi / 3 * np.eye(3), abs=1e-6)


def test_ball_socket_resists_translation_stiffly_and_not_pull_off(ref):
    imp = BallSocketImplant()
    c = imp.centre
    axis = imp.axis
    k = imp.contact_stiffness
    assert k == 1e7
    for d, expect in ((-1e-6 * axis, 1e-6 * k * axis), (+1e-6 * axis, np.zeros(3))):
        R, p = pose_about(ref, c, d, np.zeros(3))
        w, _ = imp.static_wrench(R, p, np.eye(3))
        assert w[:3] == pytest.approx(expect, abs=1e-9)
    # sideways: half the axial stiffness, and the cup rides up (+axis component)
    side = np.cross(axis, [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    R, p = pose_about(ref, c, 1e-6 * side, np.zeros(3))
    w, _ = imp.static_wrench(R, p, np.eye(3))
    assert w[:3] @ side == pytest.approx(-0.5e-6 * k, rel=1e-9)
    assert w[:3] @ axis == pytest.approx(1e-6 * k / math.pi, rel=1e-9)
    # the force passes through the socket centre: no moment about it (zero rotation: no friction)
    assert transport(w, p, imp.centre_now(R, p))[3:] == pytest.approx(np.zeros(3), abs=1e-15)


def test_ball_socket_rotates_freely_but_for_bounded_friction(ref):
    imp = BallSocketImplant()
    c, axis = imp.centre, imp.axis
    # pure rotation about the centre, no contact force: nothing resists (rounding in the
    # pose leaves ~1e-17 m of penetration: 1.7e-11 N with numpy 2.4.6)
    R, p = pose_about(ref, c, np.zeros(3), np.radians([0.0, 8.0, 0.0]))
    assert np.abs(imp.static_wrench(R, p, np.eye(3))[0]).max() < 1e-9
    # under 49 N of compression the moment about the centre is the friction, |M| <= mu F R
    d = -4.9e-6 * axis
    for th in (np.radians([0, 5, 0]), np.radians([3, 0, -2]), np.array([0, 2e-4, 0])):
        R, p = pose_about(ref, c, d, th)
        w, _ = imp.static_wrench(R, p, np.eye(3))
        M_c = transport(w, p, imp.centre_now(R, p))[3:]
        limit = BALL_FRICTION_COEFFICIENT * np.linalg.norm(w[:3]) * imp.ball_radius
        assert np.linalg.norm(M_c) <= limit * (1 + 1e-12)
        assert M_c @ th < 0.0                                   # opposes the rotation
        if np.linalg.norm(th) > 0.01:                          # slipped: at the Coulomb limit
            assert np.linalg.norm(M_c) == pytest.approx(limit, rel=0.01)
    assert limit == pytest.approx(0.08 * 49.0 * 6e-3, rel=1e-3)


def test_ball_socket_friction_sticks_and_reverses_along_a_path(ref):
    """Stateful HIL call: slip one way, then a small way back unloads the bristle and reverses it."""
    imp = BallSocketImplant()
    c, axis = imp.centre, imp.axis
    d = -4.9e-6 * axis

    def M_y(phi):
        R, p = pose_about(ref, c, d, np.array([0.0, phi, 0.0]))
        w = imp.wrench(R, p)
        return transport(w, p, imp.centre_now(R, p))[4]

    limit = imp.friction_limit(*pose_about(ref, c, d, np.zeros(3)))
    for phi in np.linspace(0, 0.05, 26):
        m = M_y(phi)
    assert m == pytest.approx(-limit, rel=0.01)                 # slipping forward
    assert -limit < M_y(0.05 - 0.001) < 0.0                     # 1 mrad back: still sticking, less
    assert M_y(0.05 - 0.004) > 0.0                              # 4 mrad back: reversed
    imp.reset()
    assert np.array_equal(imp.state, np.eye(3))
    # contact damping dissipates while in contact
    R, p = pose_about(ref, c, d, np.zeros(3))
    twist = np.array([1e-3, -2e-3, -5e-4, 0.0, 0.0, 0.0])
    assert (imp.wrench(R, p, twist) - imp.wrench(R, p)) @ twist < 0.0


# ------------------------------------------------------------------ equilibria and load sharing

@pytest.mark.parametrize("params", [None, "de_jager_1996"])
@pytest.mark.parametrize("name", ["elastomeric", "ball_socket"])
def test_the_rigs_implant_is_unloaded_at_the_neutral_tcp(name, params):
    """The simulated rig's implant (spinehil.hil.specimens.implant_of) is implanted at the
    unloaded pose of the intact segment whose tissues the model renders around it, where rig
    and model place K5: with nothing applied it carries nothing. Referred to another set's
    pose, the ball started 0.3 mm off in a 10 kN/mm lining (a 200 N target at the first cycle)."""
    from platform_ctrl.geometry import load_platform
    from spinehil.hil.nodes import reference_K5
    from spinehil.hil.specimens import ImplantSpecimen, implant_of
    g = load_platform()
    spec = ImplantSpecimen(implant_of(name=name, params=params), g, T_0K5=reference_K5(g, params))
    w = spec.update(np.eye(3), g.p_EE0.copy(), np.zeros(6))       # the static wrench at the neutral TCP
    assert np.abs(w[:3]).max() < 1e-6 and np.abs(w[3:]).max() < 1e-8, w


@pytest.mark.parametrize("make", [ElastomericDisc, BallSocketImplant])
def test_implanted_equilibrium_balances(no_disc, make):
    imp = make()
    load = (PRELOAD, np.array([0.0, 1.8, 0.0]))
    eq = implanted_equilibrium(no_disc, imp, load, state=imp.initial_state)
    assert set(eq.shares) == {"implant", "ALL", "PLL", "FL", "ISL", "CL", "facets", "load"}
    assert np.abs(eq.balance).max() < 1e-6
    # independent check: generalized forces of tissues + load + implant vanish
    R, p, J_K5 = _kinematics(no_disc, eq.q)
    tau = no_disc.evaluate(eq.q, load=no_disc.load(*load)).tau + J_K5.T @ imp.static_wrench(R, p, imp.initial_state)[0]
    assert np.abs(tau[:3]).max() < 1e-6 and np.abs(tau[3:]).max() < 1e-8
    assert eq.load.moment[1] == 1.8 and eq.carrier == "implant"


def _implanted(name, F, M):
    """The thesis set's tissues without disc, the rig's implant ``name`` implanted at their
    unloaded pose (as the implant test has them), and their statics under (F [N], M [Nm])."""
    from spinehil.hil.specimens import implant_of
    from vertebra_model.parameters import resolve_params
    sp = resolve_params("de_jager_1996")
    tissues, imp = Segment(sp, disc=False), implant_of(name=name, params=sp)
    eq = implanted_equilibrium(tissues, imp, (np.asarray(F, float), np.asarray(M, float)),
                               state=getattr(imp, "initial_state", None))
    return tissues, imp, eq


@pytest.mark.parametrize("name", ["elastomeric", "ball_socket"])
def test_sliding_stiffness_is_the_condensed_tangent_without_friction(name):
    """The oracle: central differences of the generalized forces (tissues + load + the implant
    with its friction off), the translations condensed by hand."""
    import dataclasses
    tissues, imp, eq = _implanted(name, [0.0, 0.0, -150.0], [0.0, -1.5, 0.0])
    free = dataclasses.replace(imp, friction_coefficient=0.0) if name == "ball_socket" else imp
    load = tissues.load(eq.load.force, eq.load.moment)

    def tau(q):
        R, p, J_K5 = _kinematics(tissues, q)
        return tissues.evaluate(q, load=load).tau + J_K5.T @ free.static_wrench(R, p, eq.implant_state)[0]
    K = np.zeros((6, 6))
    for j in range(6):
        dq = np.zeros(6)
        dq[j] = 1e-7
        K[:, j] = -(tau(eq.q + dq) - tau(eq.q - dq)) / 2e-7
    K_rr = K[3:, 3:] - K[3:, :3] @ np.linalg.solve(K[:3, :3], K[:3, 3:])
    lam, modes = sliding_stiffness(tissues, imp, eq)
    assert np.allclose(lam, np.sort(np.linalg.eigvals(K_rr).real), rtol=0.02, atol=0.05)
    assert np.allclose(K_rr @ modes[:, 0], lam[0] * modes[:, 0], atol=0.05)
    assert np.allclose(np.linalg.norm(modes, axis=0), 1.0)


def test_the_ball_and_socket_statics_is_a_saddle_while_it_slides_in_extension():
    """Under the ball-and-socket protocol's extension extreme (150 N, -1.5 Nm) the implanted
    statics holds against a sideways turn only while the articulation sticks: sliding, its
    softest mode (lateral bending coupled to axial rotation) has negative stiffness, so a rig
    leaves that equilibrium along it (docs/implants.md, "Stability while sliding"). The
    elastomeric disc, at the same load, holds in every direction."""
    tissues, imp, eq = _implanted("ball_socket", [0.0, 0.0, -150.0], [0.0, -1.5, 0.0])
    lam, modes = sliding_stiffness(tissues, imp, eq)
    assert lam[0] < 0.0 < lam[1]
    assert abs(modes[1, 0]) < 0.1 and abs(modes[0, 0]) > 0.3 and abs(modes[2, 0]) > 0.3
    tissues, imp, eq = _implanted("elastomeric", [0.0, 0.0, -150.0], [0.0, -1.5, 0.0])
    assert sliding_stiffness(tissues, imp, eq)[0][0] > 0.0
    with pytest.raises(InputError, match="disc=False"):
        sliding_stiffness(Segment(), imp, eq)


def test_intact_equilibrium_matches_statics(segment):
    eq = intact_equilibrium(segment, (PRELOAD, np.zeros(3)))
    assert np.abs(eq.balance).max() < 1e-6
    assert eq.shares["disc"][2] > 0.0          # the disc pushes C5 up against the preload


def test_implanted_equilibrium_refuses_tissues_with_disc(segment):
    with pytest.raises(InputError, match="disc=False"):
        implanted_equilibrium(segment, ElastomericDisc(), (PRELOAD, np.zeros(3)))
    with pytest.raises(InputError, match="load"):
        implanted_equilibrium(Segment(disc=False), ElastomericDisc(), "49 N")


def test_flexion_load_sharing_intact_vs_implants(monkeypatch):
    """What the numbers show (docs/implants.md): the ball and socket, with no disc stiffness, rotates
    more than the intact segment in flexion and carries almost no moment; the elastomeric disc
    (0.3 Nm/deg, stiffer than the natural disc's 0.21 Nm/deg in flexion) stays near intact.
    Figures of the thesis parameter set (docs/implants.md; load_sharing_report builds its
    segments from the default set, so the test pins the set)."""
    import functools

    from vertebra_model import implants
    from vertebra_model.parameters import THESIS_SET, load_params
    monkeypatch.setattr(implants, "Segment", functools.partial(Segment, load_params(THESIS_SET)))
    rep = load_sharing_report(cases=[("FLX", [0, 0, 0], [0, 1.8, 0])])
    row = rep["cases"][0]
    intact, ball, elasto = row["intact"], row["ball_socket"], row["elastomeric"]
    assert intact["main"] == pytest.approx(2.612, abs=0.005)   # the validation table's FLX
    assert ball["main"] > 1.15 * intact["main"]
    assert abs(elasto["main"] - intact["main"]) < 0.15 * intact["main"]
    assert abs(ball["carrier_own_moment_share"]) < 0.05
    assert "warning" not in ball and np.linalg.norm(ball["socket_offset_mm"]) < 0.05   # seated
    assert 0.2 < intact["carrier_own_moment_share"] < 0.5
    for s in (intact, ball, elasto):
        assert np.abs(s["balance"]).max() < 1e-6
        assert s["carrier_compression_N"] > 49.0      # ligament tension adds to the preload


# ------------------------------------------------------------------ bad input

@pytest.mark.parametrize("kwargs,match", [
    ({"k_axial": -1.0}, "k_axial"),
    ({"k_shear": float("nan")}, "k_shear"),
    ({"b_rotation": -1.0}, "b_rotation"),
    ({"stiffness": np.ones((6, 5))}, "6x6"),
    ({"stiffness": np.triu(np.ones((6, 6))) + np.eye(6)}, "symmetric"),
    ({"stiffness": -np.eye(6)}, "positive definite"),
    ({"centre": [0.0, 0.0, 8.7]}, "metres"),
])
def test_elastomeric_bad_parameters(kwargs, match):
    with pytest.raises(InputError, match=match):
        ElastomericDisc(**kwargs)


@pytest.mark.parametrize("kwargs,match", [
    ({"contact_stiffness": 0.0}, "contact_stiffness"),
    ({"friction_coefficient": -0.1}, "friction_coefficient"),
    ({"friction_coefficient": 2.0}, "implausible"),
    ({"ball_radius": 6.0}, "metres"),
    ({"ball_radius": 0.0}, "ball_radius"),
    ({"stick_angle": 0.0}, "stick_angle"),
    ({"axis": [0.0, 0.0, 0.0]}, "axis"),
    ({"reference": "neutral"}, "reference"),
])
def test_ball_socket_bad_parameters(kwargs, match):
    with pytest.raises(InputError, match=match):
        BallSocketImplant(**kwargs)


def test_bad_pose_and_twist(ref):
    R, p = ref
    for imp in (BallSocketImplant(), ElastomericDisc()):
        with pytest.raises(InputError, match="non-finite"):
            imp.wrench(R, p + np.array([np.nan, 0, 0]))
        with pytest.raises(InputError, match="rotation matrix"):
            imp.wrench(2.0 * R, p)
        with pytest.raises(InputError, match="twist"):
            imp.wrench(R, p, np.zeros(5))
    with pytest.raises(InputError, match="steps"):
        load_sharing_report(steps=0)


# ------------------------------------------------------------------ rendering the tissues (spinehil.implant_run)
# The HIL's extremes against the statics of what it renders (issue 16): within 0.3 deg under 0.5 Hz
# cycles and 0.1 deg under 0.1 Hz ones, in every motion, every plant effect on (docs/hil.md,
# "Rendering accuracy"). Keys: the frequency [Hz] as max_error_deg has it.
RENDER_TARGET_DEG = {"0.5": 0.3, "0.1": 0.1}

ONE_CYCLE_FLEXION = '''
name = "one_cycle_flexion"
mode = "implant"
frame = "segment"
[specimen]
type = "elastomeric"
[limits]
"Fx [N]" = 200.0
"Fy [N]" = 200.0
"Fz [N]" = 300.0
"My [Nm]" = 3.5
"phiy [deg]" = 10.0
[preload]
"Fz [N]" = -50.0
"ramp [s]" = 1.0
"hold [s]" = 0.5
[[segment]]
type = "cycle"
name = "flexion/extension"
wave = "sine"
"frequency [Hz]" = 0.5
cycles = 1
[segment.axes.My]
"amplitude [Nm]" = 3.0
[segment.axes.Fz]
"amplitude [N]" = 50.0
"offset [N]" = -50.0
"phase [deg]" = 90.0
harmonic = 2
[unload]
"ramp [s]" = 1.0
'''


def test_retimed_protocols_keep_their_loads_at_another_frequency():
    from spinehil.hil.protocol import load_protocol
    from spinehil.implant_run import frequency_key, retimed
    shipped = load_protocol("implant_siskey")
    slow = retimed("implant_siskey", 0.1, cycles=1)
    assert frequency_key(shipped, None) == "0.5" and frequency_key(slow, 0.1) == "0.1"
    cyc = [ph for ph in slow.phases if "cycle" in ph.name or ph.name in ("flexion/extension", "lateral bending",
                                                                       "axial rotation")]
    assert cyc and all(math.isclose(ph.t_end - ph.t_start, 10.0) for ph in cyc)   # one 0.1 Hz cycle each
    assert np.allclose(slow.envelope, shipped.envelope)                         # the same loads
    pm = retimed("pure_moment_flexext", 0.5, cycles=1)                          # ramp-and-hold: a 2 s cycle
    body = [ph for ph in pm.phases if ph.name.startswith("cycle")]
    assert math.isclose(body[-1].t_end - body[0].t_start, 2.0)
    assert np.allclose(pm.envelope, load_protocol("pure_moment_flexext").envelope)
    with pytest.raises(InputError, match="frequency"):
        retimed("implant_siskey", -1.0)
    with pytest.raises(InputError, match="cycles"):
        retimed("implant_siskey", 0.5, cycles=0)
    with pytest.raises(Exception, match="Hz"):                                # beyond what the rig renders
        retimed("implant_siskey", 5.0)


def test_max_error_table_is_per_motion_and_frequency():
    from spinehil.implant_run import max_errors, merge_errors
    rows = [{"axis": "My", "moment_Nm": 1.5, "error_deg": 0.2}, {"axis": "My", "moment_Nm": -1.5, "error_deg": 0.1},
            {"axis": "Mx", "moment_Nm": 0.5, "error_deg": 0.4}, {"axis": "Mx", "moment_Nm": -0.5, "error_deg": 0.6},
            {"axis": "Mz", "moment_Nm": 3.0, "error_deg": 0.05}, {"axis": "My", "moment_Nm": 1.4, "error_deg": 0.3}]
    t = max_errors(rows, "0.5")
    assert t == {"flexion": {"0.5": 0.3}, "extension": {"0.5": 0.1}, "lateral_bending": {"0.5": 0.6},
                 "axial_rotation": {"0.5": 0.05}}
    both = merge_errors([{"max_error_deg": t}, {"max_error_deg": {"flexion": {"0.1": 0.02}}}])
    assert both["flexion"] == {"0.5": 0.3, "0.1": 0.02}


@pytest.mark.xfail(strict=False, raises=AssertionError,
                   reason="measured 1.09 deg in flexion (0.92 with the thesis parameter set de_jager_1996), "
                          "0.03-0.13 in extension, against 0.3 deg")
def test_one_half_hertz_flexion_cycle_is_rendered_within_target(tmp_path):
    """The elastomeric disc under one 0.5 Hz +-3 Nm flexion/extension cycle (50-150 N), every
    plant effect on: both extremes within 0.3 deg of the implanted statics (a few seconds; the
    protocols' full runs: test_rendering_within_target)."""
    from spinehil.implant_run import implant_test
    f = tmp_path / "one_cycle.toml"
    f.write_text(ONE_CYCLE_FLEXION)
    res = implant_test(str(f))
    assert set(res["max_error_deg"]) == {"flexion", "extension"}
    for motion, by_f in res["max_error_deg"].items():
        assert by_f["0.5"] < RENDER_TARGET_DEG["0.5"], (motion, by_f)


# (protocol, frequency [Hz], cycles per segment (None: the file's)) -> the largest error measured
# [deg] per motion where a target is missed (docs/hil.md, "Rendering accuracy"; lockstep, every
# effect on, thesis parameter set de_jager_1996)
RENDER_CASES = {
    ("implant_siskey", 0.5, None): "flexion 0.47, lateral bending 0.40 deg",
    ("implant_siskey", 0.1, 1): None,
    ("implant_ball_socket", 0.5, None): "flexion 1.37, lateral bending 0.82 deg",
    ("implant_ball_socket", 0.1, 1): "flexion 0.18, lateral bending 0.20 deg",
    ("pure_moment_flexext", 0.5, 1): "flexion 1.82, extension 1.38 deg",
    ("pure_moment_flexext", 0.1, 1): "extension 0.16 deg (the end of the ramp to -1.8 Nm)",
    ("pure_moment_lateral", 0.5, 1): "lateral bending 2.43 deg",
    ("pure_moment_lateral", 0.1, 1): None,
    ("pure_moment_axial", 0.5, 1): "axial rotation 1.23 deg",
    ("pure_moment_axial", 0.1, 1): None,
}


def _render_case(case, missed):
    marks = [pytest.mark.slow]
    if missed:
        target = RENDER_TARGET_DEG[f"{case[1]:g}"]
        marks.append(pytest.mark.xfail(strict=False, raises=AssertionError,
                                       reason=f"measured {missed} against {target} deg"))
    return pytest.param(*case, marks=marks, id=f"{case[0]}-{case[1]:g}Hz")


@pytest.mark.parametrize("protocol,freq,cycles", [_render_case(c, m) for c, m in RENDER_CASES.items()])
def test_rendering_within_target(protocol, freq, cycles):
    """Each implant and pure-moment protocol at 0.5 and 0.1 Hz (lockstep, every plant effect on):
    at every moment extreme C5's rotation measured by the rig within the target of the statics
    of what the model renders (the implanted segment, or the intact one in virtual mode)."""
    from spinehil.implant_run import implant_test, virtual_test
    run = virtual_test if protocol.startswith("pure_moment") else implant_test
    # the set the table above was measured with (the default set's figures: docs/hil.md)
    res = run(protocol, freq_hz=freq, cycles=cycles, hil_options={"params": "de_jager_1996"})
    key = f"{freq:g}"
    assert res["max_error_deg"]
    worst = {m: by_f[key] for m, by_f in res["max_error_deg"].items()}
    assert max(worst.values()) < RENDER_TARGET_DEG[key], worst


@pytest.mark.slow
def test_the_ball_and_socket_rig_leaves_the_saddle_along_its_soft_mode():
    """No plant effect at all, so nothing but the loop's own small errors disturbs the rig: at
    the ball and socket's extension extreme (0.5 Hz, the file's three cycles) C5 has turned
    sideways, off the implanted statics by more than the rendering target, along the statics'
    soft mode while sliding, which is negative there. The coupled-motion error the implant test
    reports at that extreme is the implanted segment's instability (a specimen on any rig would
    leave it), not the rig's rendering (docs/implants.md, "Stability while sliding")."""
    from spinehil.implant_run import implant_test
    res = implant_test("implant_ball_socket", effects="none", hil_options={"params": "de_jager_1996"})
    row = [r for r in res["instants"] if r["axis"] == "My" and r["moment_Nm"] < 0][-1]
    off = np.array(row["motion_hil"][3:]) - np.array(row["motion_implanted_model"][3:])
    mode = np.array(row["sliding_soft_mode"])
    off[1] = mode[1] = 0.0                       # about x and z: the principal axis is y
    assert row["sliding_stiffness_Nm_per_rad"] < 0.0
    assert row["off_axis_error_deg"] > RENDER_TARGET_DEG["0.5"]
    assert abs(off @ mode) / (np.linalg.norm(off) * np.linalg.norm(mode)) > 0.9, (off, mode)
