import numpy as np
import pytest

from platform_ctrl.identification import fit_force_polynomial, table_4_2
from spinehil.core.channels import read_csv
from spinehil.core.errors import InputError


def test_read_csv_converts_units(tmp_path):
    f = tmp_path / "d.csv"
    f.write_text("t [ms],u1 [V],p1 [bar],s1 [mm],Q1 [kN],phix [deg]\n0,5,1.5,-8,0.2,90\n1,6,2.0,-7,0.3,45\n")
    c = read_csv(f)
    assert c["t"] == pytest.approx([0.0, 1e-3])
    assert c["p1"] == pytest.approx([1.5e5, 2e5])
    assert c["s1"] == pytest.approx([-8e-3, -7e-3])
    assert c["Q1"] == pytest.approx([200.0, 300.0])
    assert c["phix"] == pytest.approx([np.pi / 2, np.pi / 4])
    assert len(c) == 2 and c.units["p1"] == "bar"


@pytest.mark.parametrize("header,row,match", [
    ("t [s],p7 [bar]", "0,1", "unknown channel 'p7'"),
    ("t [s],p1 [mm]", "0,1", r"pressure; \[mm\] is a length"),
    ("t [s],p1", "0,1", "no unit"),
    ("t [s],p1 [psi]", "0,1", "unknown unit"),
    ("t [s],t [s]", "0,1", "twice"),
    ("t [s],p1 [bar]", "0,nan", "line 2.*not finite"),
    ("t [s],p1 [bar]", "0,x", "line 2.*not a number"),
    ("t [s],p1 [bar]", "0", "line 2 has 1 values"),
])
def test_read_csv_errors_name_the_problem(tmp_path, header, row, match):
    f = tmp_path / "d.csv"
    f.write_text(f"{header}\n{row}\n")
    with pytest.raises(InputError, match=match):
        read_csv(f)


def test_force_polynomial_recovers_known_surface():
    rng = np.random.default_rng(0)
    s = rng.uniform(-0.02, 0.02, 400)
    p = rng.uniform(0.0, 5e5, 400)
    Q = 250.0 - 7e3 * s - 1.6e-3 * p * (1 - 8 * s) + 3e-10 * p ** 2
    fit = fit_force_polynomial(s, p, Q, degree=3)
    assert fit.max_error_N < 1e-8
    noisy = Q + rng.normal(0, 0.625, Q.shape)           # the load cell's accuracy
    fit = fit_force_polynomial(s, p, noisy, degree=3)
    assert np.abs(fit(s, p) - Q).max() < 0.6


def test_table_4_2_is_linear_in_pressure():
    s, p, Q = table_4_2()
    assert len(Q) == 19 and np.all(s == pytest.approx(-8e-3))   # duplicate row dropped (item 7)
    fit = fit_force_polynomial(s, p, Q, degree=1)
    slope_N_per_bar = fit.coefficients[1] / 5.0
    assert slope_N_per_bar == pytest.approx(-157.2, abs=0.5)   # F_m/p = -dV/ds ~ 15.7 cm^2
    assert fit.max_error_N < 2.5 and fit.max_error_percent < 1.0
