"""The library of candidate effects a model may lack, each with physical meaning.

An effect explains part of the residual r = y - yhat of one output channel as
a linear combination of feature columns, X(ctx; h) c, where h are its
nonlinear ("hyper") parameters, searched on a grid, and c its linear
coefficients, fitted by least squares. ``ctx``: the channel's context (see
:class:`spinehil.residual.baselines.Output`): time t [s], the prediction
yhat (and ``yfeat``, the prediction from leave-one-out smoothed inputs, which
the features use: see :func:`spinehil.residual.baselines.smooth_loo`), the
own-axis displacement x from the reference and its rate v, the
axial compression (vertebra) and, for an actuator's pressure, a
re-simulation of the model with a transformed valve input.

Effects (name: features; hyper-parameters; channels):

- ``sensor_gain``: [1, yhat] (offset and gain error of the sensor); -; all.
- ``drift``: [1, 1 - exp(-t / tau)] (a slow drift with time, e.g. warm-up; a
  large tau is a linear drift); tau [s]; all.
- ``transport_delay``: the model delayed by d: for an actuator's pressure the
  valve input u(t - d) re-simulated (a hose or bus delay), elsewhere
  yhat(t - d) - yhat(t); d [s]; all.
- ``valve_dynamics``: higher-order valve dynamics: the valve input through a
  second-order low-pass (natural frequency f, damping 0.7), re-simulated;
  f [Hz]; actuator pressure.
- ``supply_variation``: a rising pressure rate (eqs. 4.17/4.20: air from the
  supply) scaled by the measured supply pressure over the one the valve tables
  were identified at (needs a ``psup`` channel); p_ref [Pa]; actuator pressure.
- ``hysteresis``: a Dahl (rate-independent) state of x with memory width w:
  dz/dx = (1 - z sign(dx)) / w, z in [-1, 1]; w [m or rad]; force, moment.
- ``coulomb_friction``: tanh(v / v0); v0 [m/s or rad/s]; force, moment.
- ``viscous_friction``: v; -; force, moment.
- ``stiffening``: [x^3, x|x|] (a stiffening nonlinearity the model's law
  lacks); -; force, moment.
- ``creep``: x - lowpass_tau(x) (a Maxwell element: viscoelastic creep and
  relaxation); tau [s]; force, moment.
- ``preload_dependence``: compression * x (stiffness growing with the axial
  preload); -; vertebra force, moment.

The ``parameters`` each reports are its hyper-parameters in SI (unit in the
key) and the fitted coefficients of each channel. An effect without
coefficients (a delay, the valve's dynamics, the supply) acts whole: its one
column enters with weight 1 (a delay is there or not; a fitted fraction of
a re-simulated model would be no physical effect).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
from numba import njit


@dataclass(frozen=True)
class Effect:
    name: str
    groups: tuple[str, ...]                 # output groups it applies to
    hyper: str | None                        # name of the hyper-parameter (unit in it) or None
    grid: Callable | None                    # ctx -> grid of hyper values
    features: Callable                       # (ctx, h) -> (n, k) columns
    coef_names: tuple[str, ...]
    explanatory: str                         # what to plot the residual against
    kind: str = "output"                     # output | input (re-simulates the model)
    needs: str | None = None                 # a channel the effect needs in the data
    vertebra_only: bool = False

    @property
    def n_params(self) -> int:
        return len(self.coef_names) + (1 if self.hyper else 0)

    def fit(self, X: np.ndarray, r: np.ndarray) -> np.ndarray:
        """Least-squares coefficients of the columns X for the residual r (fixed 1 without coefficients)."""
        if not self.coef_names:
            return np.ones(X.shape[1])
        return np.linalg.lstsq(X, r, rcond=None)[0]


# ------------------------------------------------------------------ building blocks

@njit(cache=True)
def dahl_state(x, w):
    """Dahl hysteresis state z in [-1, 1] of a path x with memory width w (dz/dx = (1 - z sgn dx)/w)."""
    z = np.zeros(len(x))
    zk = 0.0
    for k in range(1, len(x)):
        dx = x[k] - x[k - 1]
        sg = 1.0 if dx > 0 else -1.0
        a = math.exp(-abs(dx) / w)              # exact for constant sign over the step
        zk = sg + (zk - sg) * a
        z[k] = zk
    return z


@njit(cache=True)
def lowpass1(x, dt, tau):
    """First-order low-pass (time constant tau [s]) of a sampled signal, exact discretisation."""
    y = np.empty(len(x))
    a = math.exp(-dt / tau)
    yk = x[0]
    for k in range(len(x)):
        yk = a * yk + (1 - a) * x[k]
        y[k] = yk
    return y


@njit(cache=True)
def lowpass2(x, dt, f_hz, zeta):
    """Second-order low-pass (natural frequency f [Hz], damping zeta), semi-implicit Euler in
    10 substeps per sample; unit static gain, starts at rest at x[0]."""
    w = 2 * math.pi * f_hz
    y = np.empty(len(x))
    yk, vk = x[0], 0.0
    h = dt / 10
    for k in range(len(x)):
        for _ in range(10):
            vk += h * (w * w * (x[k] - yk) - 2 * zeta * w * vk)
            yk += h * vk
        y[k] = yk
    return y


def delayed(x: np.ndarray, dt: float, d: float) -> np.ndarray:
    """x(t - d) by linear interpolation; the first samples hold x[0]."""
    t = np.arange(len(x)) * dt
    return np.interp(t - d, t, x)


def _span(x: np.ndarray) -> float:
    return float(np.percentile(x, 99) - np.percentile(x, 1)) or 1e-9


# ------------------------------------------------------------------ the library

def _f_sensor(ctx, h):
    y = ctx.get("yfeat", ctx["yhat"])
    return np.column_stack([np.ones_like(y), y])


def _f_drift(ctx, h):
    t = ctx["t"]
    return np.column_stack([np.ones_like(t), 1.0 - np.exp(-t / h)])


def _g_drift(ctx):
    T = float(ctx["t"][-1])
    return np.geomspace(max(0.5, T / 200), 20 * T, 28)


def _f_delay(ctx, h):
    if ctx.get("resim") is not None:
        return (ctx["resim"]([("transport_delay", h)]) - ctx["yhat"])[:, None]
    y = ctx.get("yfeat", ctx["yhat"])
    return (delayed(y, ctx["dt"], h) - y)[:, None]


def _g_delay(ctx):
    return np.arange(1, 61) * 1e-3 if ctx["dt"] <= 2e-3 else np.arange(1, 31) * ctx["dt"]


def _f_valve(ctx, h):
    return (ctx["resim"]([("valve_dynamics", h)]) - ctx["yhat"])[:, None]


def _f_supply(ctx, h):
    return (ctx["resim"]([("supply_variation", h)]) - ctx["yhat"])[:, None]


def _g_supply(ctx):
    return float(np.mean(ctx["channels"]["psup"])) * np.linspace(0.85, 1.15, 31)


def _f_hyst(ctx, h):
    return dahl_state(np.ascontiguousarray(ctx["x"]), h)[:, None]


def _g_hyst(ctx):
    span = _span(ctx["x"])
    return span * np.geomspace(1e-3, 0.5, 24)


def _f_coulomb(ctx, h):
    return np.tanh(ctx["v"] / h)[:, None]


def _g_coulomb(ctx):
    vs = float(np.percentile(np.abs(ctx["v"]), 90)) or 1e-9
    return vs * np.geomspace(3e-3, 1.0, 20)


def _f_viscous(ctx, h):
    return ctx["v"][:, None]


def _f_stiff(ctx, h):
    x = ctx["x"]
    return np.column_stack([x ** 3, x * np.abs(x)])


def _f_creep(ctx, h):
    x = np.ascontiguousarray(ctx["x"])
    return (x - lowpass1(x, ctx["dt"], h))[:, None]


def _g_creep(ctx):
    T = float(ctx["t"][-1])
    return np.geomspace(max(5 * ctx["dt"], 0.02), T / 3, 26)


def _f_preload(ctx, h):
    return (ctx["load"] * ctx["x"])[:, None]


MECH = ("force", "moment")
ALL = ("pressure", "force", "moment")

EFFECTS: dict[str, Effect] = {e.name: e for e in [
    Effect("sensor_gain", ALL, None, None, _f_sensor, ("offset", "gain_error"), "model prediction"),
    Effect("drift", ALL, "tau [s]", _g_drift, _f_drift, ("offset", "amplitude"), "time"),
    Effect("transport_delay", ALL, "delay [s]", _g_delay, _f_delay, (), "model rate"),
    Effect("valve_dynamics", ("pressure",), "f [Hz]", lambda ctx: np.geomspace(1.0, 80.0, 26), _f_valve,
           (), "valve input rate", kind="input"),
    Effect("supply_variation", ("pressure",), "p_ref [Pa]", _g_supply, _f_supply, (), "supply pressure",
           kind="input", needs="psup"),
    Effect("hysteresis", MECH, "width", _g_hyst, _f_hyst, ("amplitude",), "displacement"),
    Effect("coulomb_friction", MECH, "v0", _g_coulomb, _f_coulomb, ("amplitude",), "velocity"),
    Effect("viscous_friction", MECH, None, None, _f_viscous, ("damping",), "velocity"),
    Effect("stiffening", MECH, None, None, _f_stiff, ("cubic", "quadratic"), "displacement"),
    Effect("creep", MECH, "tau [s]", _g_creep, _f_creep, ("stiffness",), "displacement"),
    Effect("preload_dependence", MECH, None, None, _f_preload, ("stiffness_per_N",), "compression x displacement",
           vertebra_only=True),
]}


def applicable(effect: Effect, group: str, kind: str, ctx: dict) -> bool:
    """Whether ``effect`` can act on a channel of ``group`` of a ``kind`` model with this context."""
    if group not in effect.groups:
        return False
    if effect.vertebra_only and kind != "vertebra":
        return False
    if effect.kind == "input" and ctx.get("resim") is None:
        return False
    if effect.needs and effect.needs not in ctx.get("channels", {}):
        return False
    return True


def dead_band(u: np.ndarray, centre_V: float, width_V: float) -> np.ndarray:
    """A valve's dead band [V]: no response within +-width/2 of ``centre``, the rest shifted
    toward it (a continuous dead zone)."""
    d = u - centre_V
    return centre_V + np.sign(d) * np.maximum(np.abs(d) - 0.5 * width_V, 0.0)


def input_transform(name: str, h, u: np.ndarray, dt: float, channels: dict) -> tuple[np.ndarray, np.ndarray | None]:
    """An input effect on the valve voltage u [V]: (u', the gain of a rising rate or None).

    ``h``: the effect's hyper-parameter (a number) or, for ``dead_band``, (centre [V], width [V]).
    transport_delay d [s]; valve_dynamics f [Hz] (2nd order, damping 0.7); valve_lag tau [s]
    (1st order); dead_band (centre, width) [V]; saturation_high / saturation_low: the command
    clipped above / below h [V]; supply_variation p_ref [Pa] (a rising rate x psup / p_ref)."""
    uc = np.ascontiguousarray(u, dtype=float)
    if name == "transport_delay":
        return delayed(uc, dt, float(h)), None
    if name == "valve_dynamics":
        return lowpass2(uc, dt, float(h), 0.7), None
    if name == "valve_lag":
        return lowpass1(uc, dt, float(h)), None
    if name == "dead_band":
        c, w = (float(v) for v in h)
        return dead_band(uc, c, w), None
    if name == "saturation_high":
        return np.minimum(uc, float(h)), None
    if name == "saturation_low":
        return np.maximum(uc, float(h)), None
    if name == "supply_variation":
        ps = np.asarray(channels["psup"], float)
        return uc, ps / float(h)
    raise ValueError(f"not an input effect: {name}")


def hyper_unit(effect: Effect, group: str) -> str:
    """The hyper-parameter's key with its unit for this channel group (width/v0 follow x)."""
    if effect.hyper in ("width", "v0"):
        lin = group != "moment"
        return {"width": "width [m]" if lin else "width [rad]",
                "v0": "v0 [m/s]" if lin else "v0 [rad/s]"}[effect.hyper]
    return effect.hyper or ""
