import math

import numpy as np
import pytest

from spinehil.core.errors import ParameterError
from vertebra_model import params_path
from vertebra_model.parameters import load_params


def test_default_set_is_the_biofidelic_one(params):
    assert params.name == "biofidelic"


def test_biofidelic_set_differs_from_the_thesis_set_only_in_open_points(params):
    """Every table value is the thesis's; l0 follows one neutral strain per ligament group,
    and the plates touch at neutral (docs/vertebra_model.md, "The biofidelic set")."""
    from vertebra_model.calibration import (
        LIGAMENT_GROUPS,
        neutral_facet_depth,
        neutral_ligament_lengths,
    )

    thesis = load_params("de_jager_1996")
    assert params.disc.__dict__ == thesis.disc.__dict__
    assert params.o_K5 == pytest.approx(thesis.o_K5) and params.r_K6_K5 == pytest.approx(thesis.r_K6_K5)
    L = neutral_ligament_lengths(params)
    for group, names in LIGAMENT_GROUPS.items():
        eps0 = {n: L[n] / next(g.l0 for g in params.ligaments if g.name == n) - 1 for n in names}
        assert max(eps0.values()) - min(eps0.values()) < 1e-6, (group, eps0)
        assert -0.15 <= min(eps0.values()) <= 0.05
    for a, b in zip(params.ligaments, thesis.ligaments):
        assert (a.eps_A, a.F_A, a.eps_B, a.F_B, a.eps_max, a.F_max) == (b.eps_A, b.F_A, b.eps_B, b.F_B,
                                                                          b.eps_max, b.F_max)
        assert np.array_equal(a.p_K5, b.p_K5) and np.array_equal(a.p_K6, b.p_K6)
    for side in ("left", "right"):
        for body in ("C5", "C6"):
            f, g = params.facets[side][body], thesis.facets[side][body]
            assert np.array_equal(f.centre, g.centre) and (f.a, f.b, f.c, f.radius) == (g.a, g.b, g.c, g.radius)
    assert neutral_facet_depth(thesis) == pytest.approx(0.29e-3, abs=0.01e-3)
    assert neutral_facet_depth(params) <= 1e-9  # touching (the file rounds the half-height to 1 nm)
    h = params.facets["left"]["C5"].half_height
    assert neutral_facet_depth(load_params(overrides={
        f"facets.{s}.{b}.half_height [mm]": h * 1e3 + 1e-3 for s in ("left", "right") for b in ("C5", "C6")})) > 0


def test_thesis_set_is_si():
    params = load_params("de_jager_1996")
    assert params.name == "de_jager_1996"
    assert params.disc.k_x_plus == pytest.approx(62e3)            # 62 N/mm
    assert params.disc.k_phiy_plus == pytest.approx(0.21 * 180 / math.pi)  # Nm/deg -> Nm/rad
    assert params.inertia_com[0, 0] == pytest.approx(2.3e-4)       # kg cm^2 -> kg m^2
    assert params.r_K6_K5 == pytest.approx(np.array([-2.8e-3, 0.0, 17.4e-3]))
    fl = next(g for g in params.ligaments if g.name == "FL")
    assert fl.eps_A == pytest.approx(0.33 * 0.21) and fl.F_B == pytest.approx(0.89 * 115)


def _write(tmp_path, old, new):
    text = (params_path("de_jager_1996")).read_text()
    assert old in text
    path = tmp_path / "bad.toml"
    path.write_text(text.replace(old, new, 1))
    return path


def test_misspelled_key_names_key_and_file(tmp_path):
    path = _write(tmp_path, '"k_x_plus [N/mm]"', '"k_x_pluss [N/mm]"')
    with pytest.raises(ParameterError, match=r"k_x_pluss.*did you mean 'k_x_plus'") as e:
        load_params(path)
    assert str(path) in str(e.value)


def test_missing_unit(tmp_path):
    path = _write(tmp_path, '"k_y [N/mm]" = 73.0', '"k_y" = 73.0')
    with pytest.raises(ParameterError, match=r"k_y.*no unit"):
        load_params(path)


def test_wrong_dimension_unit(tmp_path):
    path = _write(tmp_path, '"k_y [N/mm]"', '"k_y [mm]"')
    with pytest.raises(ParameterError, match=r"\[mm\] is a length, expected a stiffness"):
        load_params(path)


def test_nan_value(tmp_path):
    path = _write(tmp_path, '"b_r [Ns/m]" = 1000.0', '"b_r [Ns/m]" = nan')
    with pytest.raises(ParameterError, match=r"b_r.*not finite"):
        load_params(path)


def test_unknown_override():
    with pytest.raises(ParameterError, match="o_K5_q"):
        load_params(overrides={"disc_centre.o_K5_q [mm]": 1.0})


def test_override_converts_units():
    p = load_params(overrides={"disc_centre.o_K5_z [m]": -0.007})
    assert p.o_K5[2] == pytest.approx(-0.007)


def test_a_wider_facet_gap_takes_its_width_off_the_contact_depth():
    """with_facet_gap (the residual analysis's facet-gap term): at the extension equilibrium
    (a rim on a face, eq. 2.4), each facet's force is the contact law's at the depth less the
    gap (times (1 + cos alpha) / 2, both plates thinner, alpha their angle), for gaps smaller
    than the depth (once, the depth was cut only where the gap exceeded
    it, so a 0.1 mm gap left the force unchanged and a 0.2 mm one took it away at once)."""
    from vertebra_model import kernels
    from vertebra_model.model import Segment
    from vertebra_model.parameters import with_facet_gap
    from vertebra_model.statics import solve_equilibrium
    P = load_params()
    seg = Segment(P)
    R, p = seg.pose_from_q(solve_equilibrium(seg, seg.load([0.0, 0.0, -49.0], [0.0, -1.8, 0.0])).q)
    seg.wrench(R, p)
    u0 = seg._contacts[:, kernels.C_DEPTH].copy()
    cos_alpha = np.sqrt(1.0 - seg._fac_out[:, kernels.O_SIN] ** 2)
    assert np.all(seg._fac_out[:, kernels.O_F] > 0.0) and np.all(u0 > 1e-4)
    c = P.contact
    for gap in (-5e-5, 2e-5, 5e-5, 1e-4):
        g = Segment(with_facet_gap(P, gap))
        g.wrench(R, p)
        for k in range(2):
            law = kernels.contact_law(u0[k] - gap * (1.0 + cos_alpha[k]) / 2, 0.0, c.k_quadratic, c.u_transition, c.k_linear, c.b_f)[0]
            assert g._fac_out[k, kernels.O_F] == pytest.approx(law, rel=1e-9), (gap, k)
    with pytest.raises(ParameterError, match="no thickness"):
        with_facet_gap(P, 1.0)
