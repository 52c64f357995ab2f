import numpy as np
import pytest

from vertebra_model import elements as el


def test_disc_bilinear_by_sign(params):
    d = params.disc
    q = np.array([1e-4, -2e-4, -1e-4, 0.01, -0.02, 0.03])
    tau = el.disc_generalized_force(q, np.zeros(6), d)
    expected = -np.array([62e3 * 1e-4, 73e3 * -2e-4, 492e3 * -1e-4,
                          0.33 * 57.29577951 * 0.01, 0.32 * 57.29577951 * -0.02, 0.42 * 57.29577951 * 0.03])
    assert tau == pytest.approx(expected, rel=1e-6)
    q2 = -q
    tau2 = el.disc_generalized_force(q2, np.zeros(6), d)
    assert tau2[0] == pytest.approx(50e3 * 1e-4)        # PS stiffness for dr_x < 0
    assert tau2[4] == pytest.approx(-0.21 * 57.29577951 * 0.02, rel=1e-6)  # FLX stiffness
    v = np.array([0.01, 0, 0, 0, 0.1, 0])
    assert el.disc_generalized_force(np.zeros(6), v, d) == pytest.approx(-np.array([10.0, 0, 0, 0, 0.15, 0]))


def test_ligament_curve_hand_values(params):
    curves = el.LigamentCurves(params.ligaments)
    all_ = params.ligaments[0]  # ALL: eps_max 0.58, F_max 111 N, A (0.24, 0.11), B (0.8, 0.88)
    eA, FA = 0.24 * 0.58, 0.11 * 111
    eB, FB = 0.8 * 0.58, 0.88 * 111
    eps = np.full(6, 0.0)
    for e, F_expected in [(-0.01, 0.0), (eA / 2, FA / 2), (eA, FA), ((eA + eB) / 2, (FA + FB) / 2),
                          ((eB + 0.58) / 2, (FB + 111) / 2), (0.58, 111.0), (0.7, 111.0)]:
        eps[0] = e
        F, dF, failed = curves.elastic(eps)
        assert F[0] == pytest.approx(F_expected, rel=1e-9, abs=1e-12), e
        assert failed[0] == (e >= 0.58)
    eps[0] = 0.7
    assert curves.elastic(eps)[1][0] == 0.0  # plateau past failure: no stiffness
    assert all_.name == "ALL"


def test_ligament_tension_only_and_damping_conventions(params):
    curves = el.LigamentCurves(params.ligaments)
    l0 = np.array([g.l0 for g in params.ligaments])
    eps = np.array([0.05, -0.01, 0.05, 0.05, 0.05, 0.05])
    rate = np.full(6, 0.01)
    F_el, _, _ = curves.elastic(eps)
    F, _, _ = el.ligament_force(eps, rate, l0, curves, 300.0, "elongation_rate")
    assert F[1] == 0.0
    assert F[0] == pytest.approx(F_el[0] + 300.0 * 0.01)
    F2, _, _ = el.ligament_force(eps, rate, l0, curves, 300.0, "strain_rate")
    assert F2[0] == pytest.approx(F_el[0] + 300.0 * 0.01 / l0[0])
    F3, _, _ = el.ligament_force(eps, -10 * rate, l0, curves, 300.0, "elongation_rate")
    assert np.all(F3 >= 0.0)  # the damper cannot push


def test_contact_law_eq_2_5(params):
    law = params.contact
    assert el.contact_force(-1e-5, 0.0, law) == (0.0, 0.0)
    F, k = el.contact_force(0.2e-3, 0.0, law)
    assert F == pytest.approx(2e9 * 0.2e-3 ** 2) and k == pytest.approx(4e9 * 0.2e-3)
    F, k = el.contact_force(0.5e-3, 0.0, law)
    assert F == pytest.approx(180 + 1.2e6 * 0.2e-3) and k == pytest.approx(1.2e6)
    below, _ = el.contact_force(0.3e-3 - 1e-12, 0.0, law)
    above, _ = el.contact_force(0.3e-3 + 1e-12, 0.0, law)
    assert below == pytest.approx(180.0, rel=1e-6) and above == pytest.approx(180.0, rel=1e-6)
    F, _ = el.contact_force(0.2e-3, 0.01, law)
    assert F == pytest.approx(80.0 + 300 * 0.01)
    assert el.contact_force(1e-6, -1.0, law)[0] == 0.0  # never tensile


def test_contact_energy_derivative(params):
    law = params.contact
    for u in (1e-4, 0.29e-3, 0.31e-3, 0.6e-3):
        h = 1e-9
        dE = (el.contact_energy(u + h, law) - el.contact_energy(u - h, law)) / (2 * h)
        assert dE == pytest.approx(el.contact_force(u, 0.0, law)[0], rel=1e-6)


def test_blending_eq_2_6():
    r, C = 6e-3, 60.0
    for s in (0.0, 1e-10, 0.01, 0.05, 0.3):
        m = np.array([s, 0.0, 0.0])
        off, doff, beta, dbeta = el.blend_offset(m, r, C)
        assert beta == pytest.approx(1 - np.exp(-C * s), abs=1e-9)
        assert np.linalg.norm(off) == pytest.approx(r * beta, abs=1e-12)
        h = 1e-8
        for j in range(3):
            dm = np.zeros(3)
            dm[j] = h
            num = (el.blend_offset(m + dm, r, C)[0] - el.blend_offset(m - dm, r, C)[0]) / (2 * h)
            assert num == pytest.approx(doff[:, j], rel=1e-4, abs=1e-9)


def test_ligament_toe_is_c1_and_small(params):
    toe = params.toe_strain
    assert toe == pytest.approx(1e-4)
    exact = el.LigamentCurves(params.ligaments)
    smooth = el.LigamentCurves(params.ligaments, toe)
    eps = np.full(6, toe)
    below = smooth.elastic(eps - 1e-12)
    above = smooth.elastic(eps + 1e-12)
    assert below[0] == pytest.approx(above[0], abs=1e-9)
    assert below[1] == pytest.approx(above[1], rel=1e-6)      # slope continuous
    eps = np.full(6, 0.05)
    shift = exact.elastic(eps)[0] - smooth.elastic(eps)[0]
    assert np.all(shift > 0) and np.all(shift < 0.02)          # < 0.02 N everywhere above the toe
