"""spinehil.core.spatial: the one home of rotations and wrench transport, checked against SciPy's
independent rotation code and against rigid-body power."""
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from spinehil.core import spatial as sp

RNG = np.random.default_rng(11)


def test_skew_and_cross_are_the_cross_product():
    a, b = RNG.normal(size=3), RNG.normal(size=3)
    assert sp.cross(a, b) == pytest.approx(np.cross(a, b), rel=1e-14, abs=1e-15)
    assert sp.skew(a) @ b == pytest.approx(np.cross(a, b), rel=1e-14, abs=1e-15)
    assert sp.skew(a) == pytest.approx(-sp.skew(a).T)


@pytest.mark.parametrize("angle", [0.0, 1e-14, 1e-9, 1e-5, 0.3, 2.0, math.pi - 1e-3, math.pi - 1e-7, math.pi])
def test_exp_matches_scipy_and_log_inverts_it_over_all_angles(angle):
    for _ in range(4):
        n = RNG.normal(size=3)
        th = angle * n / np.linalg.norm(n)
        R = sp.so3_exp(th)
        assert R == pytest.approx(Rotation.from_rotvec(th).as_matrix(), abs=1e-12)
        back = sp.so3_log(R)
        assert np.all(np.isfinite(back))
        assert np.linalg.norm(back) <= math.pi + 1e-12
        # at pi, theta and -theta are the same rotation: compare the rotations
        assert sp.so3_exp(back) == pytest.approx(R, abs=1e-9)
        if angle < math.pi - 1e-6:
            assert back == pytest.approx(th, rel=1e-9, abs=1e-13)


def test_log_of_scipy_rotations():
    for q in Rotation.random(50, random_state=3):
        assert sp.so3_log(q.as_matrix()) == pytest.approx(q.as_rotvec(), abs=1e-9)


def test_left_jacobian_inverse_is_the_derivative_of_log():
    th = RNG.normal(0, 0.6, 3)
    R = sp.so3_exp(th)
    h = 1e-7
    J = np.column_stack([(sp.so3_log(sp.so3_exp(h * e) @ R) - sp.so3_log(sp.so3_exp(-h * e) @ R)) / (2 * h)
                         for e in np.eye(3)])
    assert sp.so3_left_jacobian_inv(th) == pytest.approx(J, abs=1e-6)
    assert sp.so3_left_jacobian_inv(np.full(3, 1e-6)) == pytest.approx(np.eye(3), abs=1e-5)


def test_bryant_angles_are_scipys_intrinsic_xyz_and_invert_the_matrix():
    phi = np.array([0.1, -0.3, 0.25])
    R = sp.bryant_matrix(phi)
    assert R == pytest.approx(Rotation.from_euler("XYZ", phi).as_matrix(), abs=1e-14)
    assert R == pytest.approx(sp.rot_x(phi[0]) @ sp.rot_y(phi[1]) @ sp.rot_z(phi[2]), abs=1e-14)
    assert sp.bryant_angles(R) == pytest.approx(phi, abs=1e-14)


def test_transport_keeps_the_power_of_a_rigid_motion():
    w = RNG.normal(size=6)
    A, B = RNG.normal(size=3) * 0.01, RNG.normal(size=3) * 0.01
    v_A, om = RNG.normal(size=3), RNG.normal(size=3)
    v_B = v_A + np.cross(om, B - A)
    wB = sp.transport(w, A, B)
    assert wB[:3] == pytest.approx(w[:3])
    assert wB[3:] - w[3:] == pytest.approx(np.cross(A - B, w[:3]))     # changes as r x F
    assert w[:3] @ v_A + w[3:] @ om == pytest.approx(wB[:3] @ v_B + wB[3:] @ om)
