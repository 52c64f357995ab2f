"""Pneumatics of one actuator of the truth plant: valve flow and muscle gas dynamics.

Pure functions in SI units (absolute pressures where the physics needs them):

* :func:`iso6358_mass_flow`: ISO 6358 flow of a restriction with sonic
  conductance C and critical pressure ratio b (Festo MPYE catalogue).
* :func:`valve_mass_flow`: the proportional 5/3 valve (MPYE-5-1/8-LF) on one
  muscle port: spool position -> a supply metering edge and an exhaust
  metering edge, with a leak-balance centre.
* :func:`pressure_rate`: eq. 4.9, dp/dt = gamma R T / V m_dot - gamma p / V dV/dt,
  with the polytropic exponent gamma = 1.26 (thesis 4.1). The truth plant
  writes it in absolute pressure (the polytropic law holds for it); the
  thesis's controller model uses the relative pressure.
* :class:`Spool`: the spool as a second-order lag of the set-point
  (limit frequency 95 Hz, Festo MPYE catalogue), a thin stateful wrapper.

The valve centre is 5 V (Festo; open point 6, docs/open_points.md, docs/actuator_notes.md). Below it
the muscle port is open to exhaust, above it to supply; around the centre both
metering edges pass a little air (the leak balance of the closed centre, up
to 20 l/min), so that a set-point between about 3.4 V and 6.4 V holds a
steady pressure between ambient and supply, as the thesis measured (4.3.3:
"inflation starts at 3.4 V", full at 6.4 V).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from numba import njit

R_AIR = 287.05        # J/(kg K)
T_REF = 293.15        # K, ISO 6358 reference (ANR)
RHO_REF = 1.185       # kg/m^3, air at 20 C, 1 atm (ANR)
P_ATM = 101325.0      # Pa
GAMMA_MUSCLE = 1.26   # polytropic exponent of the muscle's air, thesis 4.1 [40]


@dataclass(frozen=True)
class ValveParams:
    """MPYE-5-1/8-LF on one port. C [m^3/(s Pa)] of the fully open edge, b, spool
    fraction that both edges stay open at centre (leak balance), dead zone."""

    C: float = 1.5625e-8          # 6.25 l/(s bar) x 350/1400 (estimate: not published for the LF variant)
    b: float = 0.23
    u_centre_V: float = 5.0
    u_span_V: float = 5.0         # 0 V and 10 V are the ends of the spool stroke
    overlap: float = 0.32         # edges open over |x| <= overlap around the centre
    leak_fraction: float = 0.03   # of C left open at the centre on each edge
    dead_zone: float = 0.02       # soft dead zone of the spool position
    f_limit_Hz: float = 95.0
    damping: float = 0.7071       # with w = 2 pi 95 Hz: -3 dB at 95 Hz


@njit(cache=True)
def iso6358_mass_flow(p_up: float, p_down: float, C: float, b: float, T_up: float = T_REF) -> float:
    """ISO 6358 mass flow [kg/s] from absolute pressure p_up to p_down [Pa] (>= 0).

    Choked for p_down/p_up <= b: m = C p_up rho0 sqrt(T0/T_up); subsonic: times
    sqrt(1 - ((p_down/p_up - b)/(1 - b))^2). Zero when p_down >= p_up.
    """
    if p_up <= p_down or C <= 0.0:
        return 0.0
    choked = C * p_up * RHO_REF * math.sqrt(T_REF / T_up)
    r = p_down / p_up
    if r <= b:
        return choked
    return choked * math.sqrt(max(0.0, 1.0 - ((r - b) / (1.0 - b)) ** 2))


@njit(cache=True)
def soft_dead_zone(x: float, width: float) -> float:
    """A smooth dead zone: ~0 for |x| << width, x -+ width far outside (C1)."""
    if width <= 0.0:
        return x
    return x - width * math.tanh(x / width)


@njit(cache=True)
def edge_openings_k(x, dead_zone, overlap, leak):
    """Fractions (0..1) of C open on the supply and exhaust edges at spool x (-1..1)."""
    xe = soft_dead_zone(x, dead_zone)
    supply = leak + (1.0 - leak) * min(1.0, max(0.0, (xe + overlap) / (1.0 + overlap)))
    exhaust = leak + (1.0 - leak) * min(1.0, max(0.0, (overlap - xe) / (1.0 + overlap)))
    return supply, exhaust


@njit(cache=True)
def valve_mass_flow_k(x, p_muscle, p_supply, C, b, dead_zone, overlap, leak, T):
    """Net mass flow into the muscle [kg/s]: supply edge in, exhaust edge out to ambient."""
    s_open, e_open = edge_openings_k(x, dead_zone, overlap, leak)
    m_in = iso6358_mass_flow(p_supply, p_muscle, s_open * C, b, T)
    m_out = iso6358_mass_flow(p_muscle, P_ATM, e_open * C, b, T)
    return m_in - m_out


def edge_openings(x: float, v: ValveParams) -> tuple[float, float]:
    """Fractions (0..1) of C open on the supply edge and the exhaust edge at spool x (-1..1)."""
    return edge_openings_k(x, v.dead_zone, v.overlap, v.leak_fraction)


def valve_mass_flow(x: float, p_muscle: float, p_supply: float, v: ValveParams,
                    T: float = T_REF) -> float:
    """Net mass flow into the muscle [kg/s] at spool position x (-1 exhaust .. +1 supply)
    and absolute pressures [Pa]: supply edge in, exhaust edge out to the atmosphere."""
    return valve_mass_flow_k(x, p_muscle, p_supply, v.C, v.b, v.dead_zone, v.overlap,
                             v.leak_fraction, T)


def spool_setpoint(u_V: float, v: ValveParams) -> float:
    """Spool position set-point (-1..1) for a valve voltage [V], clipped to the 0-10 V range."""
    u = min(10.0, max(0.0, u_V))
    return (u - v.u_centre_V) / v.u_span_V


@njit(cache=True)
def pressure_rate(p_abs: float, m_dot: float, V: float, V_dot: float, T: float = T_REF,
                  gamma: float = GAMMA_MUSCLE) -> float:
    """Eq. 4.9: dp/dt [Pa/s] = gamma R T / V m_dot - gamma p / V dV/dt (absolute p [Pa],
    mass flow [kg/s], volume [m^3], its rate [m^3/s], gas temperature [K])."""
    return gamma * (R_AIR * T * m_dot - p_abs * V_dot) / V


class Spool:
    """Second-order spool lag: x'' = w^2 (x_set - x) - 2 zeta w x' (thin stateful wrapper)."""

    def __init__(self, v: ValveParams, x0: float = 0.0):
        self.v, self.x, self.xd = v, x0, 0.0
        self.w = 2.0 * math.pi * v.f_limit_Hz

    def step(self, x_set: float, dt: float) -> float:
        """Advance by dt [s] (semi-implicit Euler, stable for dt << 1/w) and return x."""
        w, z = self.w, self.v.damping
        self.xd += dt * (w * w * (x_set - self.x) - 2.0 * z * w * self.xd)
        self.x = min(1.0, max(-1.0, self.x + dt * self.xd))
        return self.x


def steady_pressure(u_V: float, p_supply: float, v: ValveParams) -> float:
    """Absolute pressure [Pa] a closed muscle settles at for a constant voltage (leak balance)."""
    x = spool_setpoint(u_V, v)
    lo, hi = P_ATM, p_supply
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if valve_mass_flow(x, mid, p_supply, v) > 0.0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def mass_in_muscle(p_abs: float, V: float, T: float = T_REF) -> float:
    """Air mass [kg] in volume V [m^3] at absolute pressure p [Pa] (eq. 4.1)."""
    return p_abs * V / (R_AIR * T)
