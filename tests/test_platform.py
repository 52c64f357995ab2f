"""Stewart platform kinetostatics (thesis 3.3-3.5, 5.1)."""

import math

import numpy as np
import pytest

from platform_ctrl import analysis as an
from platform_ctrl import kinetostatics as ks
from platform_ctrl.dynamics import PlatformDynamics
from platform_ctrl.geometry import load_platform
from spinehil.core.errors import InputError, SolverError
from spinehil.core.spatial import so3_exp


@pytest.fixture(scope="module")
def g():
    return load_platform()


def random_poses(g, n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, size=(n, 6)) * g.target_pose


def test_layout_and_neutral_height(g):
    assert g.layout == "text_3_4"
    assert math.degrees(g.alpha_A) == pytest.approx(-20.0) and math.degrees(g.alpha_B) == pytest.approx(5.0)
    rho = ks.inverse_kinematics(g, np.eye(3), g.p_EE0)
    assert rho == pytest.approx(np.full(6, 0.6455), abs=1e-12)   # mid-stroke at neutral
    assert g.with_layout("table_3_5").alpha_A == pytest.approx(math.radians(20))


def test_actuator_limits_eqs_3_4_3_5(g):
    lo, hi = ks.actuator_limits(g, np.array([0.6255, 0.6655]))
    assert hi == pytest.approx([-7 * 625.5 + 4768.5, -7 * 665.5 + 4768.5])   # 390 N, 110 N push
    assert lo[1] == pytest.approx(-0.304 * 665.5 ** 2 + 361.3 * 665.5 - 107095.7)  # about -1300 N at 665.5 mm
    assert -1300 < lo[1] < -1280


def test_ik_fk_round_trip(g):
    for pose in random_poses(g, 50):
        R, p = ks.pose_matrix(pose)
        p = p + g.p_EE0
        rho = ks.inverse_kinematics(g, R, p)
        R2, p2, it = ks.forward_kinematics(g, rho)          # from the neutral pose
        assert np.abs(p2 - p).max() < 1e-9 and np.abs(R2 - R).max() < 1e-9
        assert it <= 6


def test_forward_kinematics_hands_back_the_jacobian_at_its_pose(g):
    # the controller maps wrenches to leg forces with this J_EE^-1: it must be the one
    # at the pose found, and leg forces through it must match leg_forces there
    w = np.array([20.0, -20.0, -49.0, 1.8, 0.5, -0.3])
    for pose in random_poses(g, 10, seed=2):
        R, p = ks.pose_matrix(pose)
        p = p + g.p_EE0
        R2, p2, _, Jinv = ks.forward_kinematics_jacobian(g, ks.inverse_kinematics(g, R, p))
        assert np.abs(Jinv - ks.inverse_jacobian(g, R2, p2)).max() < 1e-12
        assert ks.leg_forces_of_jacobian(Jinv, w) == pytest.approx(ks.leg_forces(g, R2, p2, w), abs=1e-9)


def test_inverse_jacobian_against_finite_differences(g):
    for pose in random_poses(g, 5, seed=1):
        R, p = ks.pose_matrix(pose)
        p = p + g.p_EE0
        Jinv = ks.inverse_jacobian(g, R, p)
        h = 1e-7
        fd = np.zeros((6, 6))
        for j in range(6):
            t = np.zeros(6)
            t[j] = h
            rp = ks.inverse_kinematics(g, so3_exp(t[3:]) @ R, p + t[:3])
            rm = ks.inverse_kinematics(g, so3_exp(-t[3:]) @ R, p - t[:3])
            fd[:, j] = (rp - rm) / (2 * h)
        assert np.abs(Jinv - fd).max() < 1e-7


def test_virtual_work(g):
    rng = np.random.default_rng(2)
    R, p = ks.pose_matrix(random_poses(g, 1, 3)[0])
    p = p + g.p_EE0
    w = rng.normal(size=6) * [20, 20, 75, 1.8, 1.8, 1.8]
    Q = ks.leg_forces(g, R, p, w)
    dt = rng.normal(size=6) * 1e-6
    drho = ks.inverse_jacobian(g, R, p) @ dt
    assert Q @ drho == pytest.approx(w @ dt, rel=1e-10)
    assert ks.wrench_of_leg_forces(g, R, p, Q) == pytest.approx(w, rel=1e-10)


def test_stiffness_symmetric_positive_definite(g):
    for pose in random_poses(g, 20, seed=4):
        R, p = ks.pose_matrix(pose)
        K = ks.stiffness(g, R, p + g.p_EE0)
        assert np.abs(K - K.T).max() <= 1e-9 * np.abs(K).max()
        assert np.linalg.eigvalsh(K).min() > 0


def test_architectural_singularity_at_equal_angles(g):
    for a in (0.0, 10.0, -25.0):
        gg = g.with_angles(math.radians(a), math.radians(a))
        det, dist = ks.manipulability(gg, np.eye(3), gg.p_EE0)
        assert abs(det) < 1e-6 and dist < 1e-9
        # singular throughout the workspace, not only at neutral
        R, p = ks.pose_matrix(np.array([1e-3, 0, 0, 0.05, 0, 0.03]))
        assert abs(ks.manipulability(gg, R, p + gg.p_EE0)[0]) < 1e-6
    det, dist = ks.manipulability(g, np.eye(3), g.p_EE0)
    assert det == pytest.approx(5.9e5, rel=0.2)          # thesis 3.4: 5.9e5 for this layout
    assert dist > 0.3
    with pytest.raises(SolverError, match="singular"):
        gs = g.with_angles(math.radians(5), math.radians(5))
        ks.forward_kinematics(gs, ks.inverse_kinematics(gs, np.eye(3), gs.p_EE0))


def test_bad_input(g):
    with pytest.raises(InputError, match="not finite"):
        ks.inverse_kinematics(g, np.eye(3), np.array([0, 0, np.nan]))
    with pytest.raises(InputError, match="finite"):
        ks.forward_kinematics(g, np.array([0.64, 0.64, np.nan, 0.64, 0.64, 0.64]))
    with pytest.raises(InputError, match="outside the strokes"):
        ks.forward_kinematics(g, np.full(6, 0.9))
    # lengths inside the strokes whose only pose twists the platform by 50 deg,
    # past the spherical joints: no reachable pose has them
    with pytest.raises(SolverError, match="no reachable pose"):
        ks.forward_kinematics(g, np.array([0.6255, 0.6655] * 3))
    with pytest.raises(InputError, match="wrench"):
        ks.leg_forces(g, np.eye(3), g.p_EE0, np.array([1.0, 2.0]))


def test_workspace_and_consistency_small_grid(g):
    ws = an.workspace_check(g, 3)
    assert ws["thesis_style"]["translations"]["reachable"] and ws["thesis_style"]["orientations"]["reachable"]
    # the full 6-D box is not reachable with the text layout (docs/platform.md)
    assert not ws["target_workspace_reachable"] and -3.0 < ws["min_stroke_margin_mm"] < 0.0
    assert an.workspace_check(g.with_layout("table_3_5"), 3)["target_workspace_reachable"]
    sc = an.static_consistency(g, 3)
    assert sc["static_consistency"] and sc["min_leg_force_margin_N"] > 0


def test_wrench_capability_against_table_3_6(g):
    cap = an.wrench_capability(g, 3)["components"]
    # forces within 5 % of Table 3.6 (the thesis's F_z is our -F_z)
    for k in ("Fx", "Fy"):
        assert cap[k]["min"] == pytest.approx(cap[k]["thesis_min"], rel=0.05)
        assert cap[k]["max"] == pytest.approx(cap[k]["thesis_max"], rel=0.05)
    assert -cap["Fz"]["max"] == pytest.approx(cap["Fz"]["thesis_min"], rel=0.05)
    assert -cap["Fz"]["min"] == pytest.approx(cap["Fz"]["thesis_max"], rel=0.05)
    for k in cap:   # the required Table 3.1 range lies inside
        assert cap[k]["min"] < -g.target_wrench["FxFyFzMxMyMz".index(k) // 2] < g.target_wrench["FxFyFzMxMyMz".index(k) // 2] < cap[k]["max"]


def test_platform_dynamics_statics(g):
    dyn = PlatformDynamics(g)
    q = dyn.configuration(np.eye(3), g.p_EE0)
    R, p = dyn.tcp_pose(q)
    assert p == pytest.approx(g.p_EE0)
    # legs holding the weight: the acceleration vanishes, at the neutral pose and tilted
    Q = ks.leg_forces(g, R, p, g.weight_wrench(R, p))
    a = dyn.acceleration(q, np.zeros(6), Q)
    assert np.abs(a).max() < 1e-9
    R_t, p_t = ks.pose_matrix(np.r_[g.p_EE0 + [1e-3, -1e-3, 0.0], 0.1, -0.08, 0.05])
    q_t = dyn.configuration(R_t, p_t)
    a_t = dyn.acceleration(q_t, np.zeros(6), ks.leg_forces(g, R_t, p_t, g.weight_wrench(R_t, p_t)))
    assert np.abs(a_t).max() < 1e-9
    assert g.mass_diag == pytest.approx([g.mass] * 3 + list(np.diag(g.inertia)))
    a_free = dyn.acceleration(q, np.zeros(6), np.zeros(6))
    assert a_free[2] == pytest.approx(-9.81)
