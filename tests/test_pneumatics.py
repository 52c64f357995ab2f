"""Valve and muscle gas dynamics of the truth plant (thesis 4.1; Festo MPYE catalogue)."""

import math

import numpy as np
import pytest

from platform_ctrl import pneumatics as pn

V = pn.ValveParams()
PS = pn.P_ATM + 6.5e5


def test_iso6358_choked_subsonic_continuous():
    C, b = V.C, V.b
    choked = pn.iso6358_mass_flow(7e5, 7e5 * b, C, b)
    assert choked == pytest.approx(C * 7e5 * pn.RHO_REF)
    assert pn.iso6358_mass_flow(7e5, 7e5 * b * (1 + 1e-9), C, b) == pytest.approx(choked, rel=1e-6)
    assert pn.iso6358_mass_flow(7e5, 7e5, C, b) == 0.0
    assert pn.iso6358_mass_flow(5e5, 7e5, C, b) == 0.0
    flows = [pn.iso6358_mass_flow(7e5, p2, C, b) for p2 in np.linspace(1e5, 7e5, 50)]
    assert np.all(np.diff(flows) <= 1e-15)   # less flow as the downstream pressure rises


def test_closed_muscle_compression_is_polytropic():
    """m_dot = 0: eq. 4.9 integrates to p V^gamma = const."""
    p, vol, dt = pn.P_ATM + 2e5, 8e-5, 1e-6
    inv0 = p * vol ** pn.GAMMA_MUSCLE
    for k in range(20000):
        v_dot = -1e-3 * math.cos(k * dt * 100)          # volume oscillating by ~10 cm^3
        p += dt * pn.pressure_rate(p, 0.0, vol, v_dot)
        vol += dt * v_dot
    assert p * vol ** pn.GAMMA_MUSCLE == pytest.approx(inv0, rel=1e-4)


def test_filling_obeys_the_energy_balance():
    """Constant volume, inflow at temperature T: dp = gamma R T dm / V (enthalpy in = internal energy)."""
    p, vol, dt, m_in = pn.P_ATM, 8e-5, 1e-5, 0.0
    for _ in range(3000):
        m = pn.valve_mass_flow(1.0, p, PS, V)
        p += dt * pn.pressure_rate(p, m, vol, 0.0)
        m_in += dt * m
    assert p - pn.P_ATM == pytest.approx(pn.GAMMA_MUSCLE * pn.R_AIR * pn.T_REF * m_in / vol, rel=1e-9)
    assert p < PS


def test_fill_rate_and_leak_match_the_references():
    # the ISO 6358 law with the MPYE's flow: a 20 mm x 250 mm muscle fills at roughly 100-200 bar/s
    rate = pn.pressure_rate(pn.P_ATM + 1e5, pn.valve_mass_flow(1.0, pn.P_ATM + 1e5, PS, V), 7.9e-5, 0.0)
    assert 100e5 < rate < 250e5
    # closed-centre leakage up to 20 l/min (ANR)
    leak = pn.iso6358_mass_flow(PS, pn.P_ATM, V.leak_fraction * V.C, V.b) / pn.RHO_REF * 60000
    assert 10 < leak < 25


def test_voltage_to_steady_pressure_as_the_thesis_measured():
    """4.3.3: inflation starts at 3.4 V, full pressure near 6.4 V; monotone in between."""
    us = np.linspace(2.0, 8.0, 31)
    ps = np.array([pn.steady_pressure(u, PS, V) for u in us]) - pn.P_ATM
    assert np.all(np.diff(ps) >= -1e-6)
    assert pn.steady_pressure(3.2, PS, V) - pn.P_ATM < 0.2e5
    assert pn.steady_pressure(6.4, PS, V) - pn.P_ATM > 0.95 * (PS - pn.P_ATM)
    assert pn.spool_setpoint(12.0, V) == 1.0 and pn.spool_setpoint(-3.0, V) == -1.0   # 0-10 V only


def test_spool_is_a_95_hz_second_order_lag():
    dt, f = 1e-5, 95.0
    s = pn.Spool(V)
    t = np.arange(0, 0.2, dt)
    x = np.array([s.step(0.1 * math.sin(2 * math.pi * f * tk), dt) for tk in t])
    amp = np.abs(x[len(x) // 2:]).max() / 0.1
    assert amp == pytest.approx(1 / math.sqrt(2), abs=0.03)   # -3 dB at the limit frequency
