
import numpy as np
import pinocchio as pin
import pytest

from tests.conftest import fd_stiffness
from vertebra_model.model import Segment
from vertebra_model.parameters import THESIS_SET, load_params

QS = [np.array([1e-5, 2e-5, -3e-5, 0.01, -0.03, 0.02]),
      np.array([-1e-4, 3e-5, -1e-4, -0.02, 0.05, -0.01]),
      np.array([2e-4, -1e-4, 1e-4, 0.03, 0.02, 0.04])]


def test_neutral_ligament_lengths_near_l0():
    """Table 2.6's l0 agree with the insertions at the neutral pose (thesis set; the default
    set's l0 are fitted to neutral strains, tests/test_parameters.py)."""
    seg = Segment(load_params(THESIS_SET))
    ev = seg.evaluate(np.zeros(6))
    assert np.all(np.abs(ev.ligament_strain) < 0.05), dict(zip(seg.lig_names, ev.ligament_strain))


def test_plus_5_2_deg_would_overstretch_posterior_ligaments():
    seg = Segment(load_params(THESIS_SET, overrides={"frames.phi_y_K6_K5 [deg]": 5.2}))
    eps = dict(zip(seg.lig_names, seg.evaluate(np.zeros(6)).ligament_strain))
    assert 0.25 < eps["FL"] < 0.45 and 0.25 < eps["ISL"] < 0.45


def test_pinocchio_frames_match_insertion_points(segment):
    q = QS[1]
    pin.framesForwardKinematics(segment.model, segment.data, q)
    ev = segment.evaluate(q)
    for i, name in enumerate(segment.lig_names):
        p5 = segment.data.oMf[segment.model.getFrameId(f"{name}_K5")].translation
        p6 = segment.data.oMf[segment.model.getFrameId(f"{name}_K6")].translation
        assert np.linalg.norm(p6 - p5) == pytest.approx(ev.ligament_length[i], rel=1e-12)
    R, p = segment.pose_from_q(q)
    K5 = segment.data.oMf[segment.model.getFrameId("K5")]
    assert K5.translation == pytest.approx(p) and K5.rotation == pytest.approx(R)
    assert segment.q_from_pose(R, p) == pytest.approx(q, abs=1e-14)


def test_c5_inertia_from_table_2_3(segment):
    body = segment.model.inertias[segment.jid]
    assert body.mass == pytest.approx(0.23)
    assert np.trace(body.inertia) == pytest.approx(2.3e-4 + 2.3e-4 + 4.5e-4)  # about the COG, rotated
    R, p = segment.pose_from_q(np.zeros(6))
    com_world = body.lever + segment.p_D0
    assert com_world == pytest.approx(p + R @ np.array([-8.1e-3, 0, 0]))  # s_x of Table 2.3


@pytest.mark.parametrize("facets", ["cylinder", "hyperellipsoid"])
def test_tangent_stiffness_matches_finite_differences(params, facets):
    seg = Segment(params, facets=facets)
    for q in QS:
        K = seg.evaluate(q, tangent=True).stiffness
        K_fd = fd_stiffness(seg, q)
        assert np.abs(K - K_fd).max() <= 1e-5 * np.abs(K_fd).max(), q


@pytest.mark.parametrize("elements,facets", [(("disc", "ligaments"), "cylinder"),
                                             (("disc", "ligaments", "facets"), "hyperellipsoid")])
def test_forces_are_minus_gradient_of_energy(params, elements, facets):
    seg = Segment(params, facets=facets, elements=elements)
    for q in QS:
        tau = seg.evaluate(q).tau
        grad = np.zeros(6)
        for j in range(6):
            dq = np.zeros(6)
            dq[j] = 1e-8
            grad[j] = (seg.elastic_energy(q + dq) - seg.elastic_energy(q - dq)) / 2e-8
        assert tau == pytest.approx(-grad, rel=1e-5, abs=1e-6 * np.abs(tau).max())


def test_wrench_at_pose_and_twist(segment):
    q = QS[0]
    R, p = segment.pose_from_q(q)
    w = segment.wrench(R, p, precise=True)
    ev = segment.evaluate(q)
    # same virtual work as the generalized forces: tau = J_K5^T w with J about K5
    J = ev.J.copy()
    J[:3] += np.cross(J[3:].T, p).T  # world-origin twist -> velocity of the K5 origin
    assert J.T @ w == pytest.approx(ev.tau, rel=1e-9, abs=1e-9)
    # the HIL default asks coal at 1e-8 m instead of 1e-10 m
    assert segment.wrench(R, p) == pytest.approx(w, rel=2e-5, abs=1e-6)
    twist = np.array([1e-3, -2e-3, 5e-4, 0.1, -0.05, 0.02])
    dw = segment.wrench(R, p, twist) - w
    assert dw @ twist < 0.0  # damping dissipates


def test_elements_switch_removes_disc(params):
    seg = Segment(params, elements=("ligaments", "facets"))
    ev = seg.evaluate(QS[0])
    assert np.all(ev.tau_disc == 0.0)


def test_wrench_rejects_non_finite_input(segment):
    from spinehil.core.errors import InputError
    R, p = segment.pose_from_q(np.zeros(6))
    with pytest.raises(InputError, match="non-finite"):
        segment.wrench(R, p + np.array([np.nan, 0, 0]))
    with pytest.raises(InputError, match="non-finite"):
        segment.wrench(R, p, np.array([0, 0, np.inf, 0, 0, 0]))
