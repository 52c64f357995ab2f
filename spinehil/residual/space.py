"""The hypothesis space: every change of the model the residual could come from, generated from
the model's structure, each physically parameterised and bounded (docs/residual.md,
"Hypothesis space").

A :class:`Term` changes the predictions of one or more output channels:

    y_c = base_c(inputs transformed by the input terms) + offset_c(h) + X_c(h) beta

with h its nonlinear ("hyper") parameters (bounded, searched on a grid then refined) and beta
its linear coefficients (least squares, shared by every channel it touches: an element's
stiffness acts on all six wrench components with one coefficient). Levels:

- ``element``: a physical parameter of an element of the model, through the model's own
  sensitivities (exact where the model is linear in the parameter: a ligament's or the disc's
  stiffness, a leg's force gain; finite differences of the model elsewhere: a ligament's
  reference length, the facet gap, a leg's length offset, the valve's identified rates);
- ``sensor``: offset, gain, cross-talk row of a multi-axis sensor, mount rotation (three
  angles), first-order sensor lag, quantisation;
- ``input``: per actuator (valve) delay, first- and second-order dynamics, dead band,
  saturation, supply (the model re-simulated with the valve input transformed);
- ``regime``: one-sided (hinge) stiffness past a fitted knee, viscous, Coulomb, Dahl
  hysteresis, creep (Maxwell), cubic stiffening, preload dependence;
- ``time``: drift (exponential, tau within the record), ramp.

The eleven effects of the first library (:data:`spinehil.residual.effects.EFFECTS`) keep their
names as members. Every term reports physical parameters (SI, unit in the key) and
:meth:`Term.violations` says which bound a fit breaks (a gain beyond +-50 %, a negative
stiffness or damping, a time constant longer than the record ...): such a fit is refused.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from spinehil.residual.effects import dahl_state, delayed, lowpass1

GAIN_BOUND = 0.5            # a gain error beyond +-50 % is no miscalibration
SCALE_BOUNDS = (1 / 3, 3.0)  # an element parameter scaled by more than 3x either way is another model
ANGLE_BOUND_RAD = math.radians(15.0)
CROSSTALK_BOUND = 0.5       # a cross-talk coefficient x rms(other) / rms(own) beyond 0.5


@dataclass(frozen=True)
class Hyper:
    key: str                  # name [unit]
    lo: float
    hi: float
    grid: tuple[float, ...]
    log: bool = True


@dataclass
class Term:
    """One hypothesis (module doc). ``columns(h)`` -> {channel: (n, k)}, ``offset(h)`` ->
    {channel: (n,)}, ``transforms(h)`` -> {channel: [(name, h)]} (input terms: the model
    re-simulated); ``physical(h, beta)`` -> {"key [unit]": value}; ``bounds(phys)`` -> the
    violated bounds (sentences)."""

    name: str                 # the family (kept names of the first library where they exist)
    level: str                # element | sensor | input | regime | time
    kind: str                 # actuator | vertebra | platform | sensor | input
    target: str               # the element or channel it applies to
    channels: tuple[str, ...]
    hypers: tuple[Hyper, ...] = ()
    coefs: tuple[str, ...] = ()
    columns: Callable | None = None
    offset: Callable | None = None
    transforms: Callable | None = None
    physical: Callable | None = None
    bounds: Callable | None = None
    describe: Callable | None = None
    group: str = ""           # terms of one group are accepted together (a family on several channels)

    @property
    def n_params(self) -> int:
        return len(self.coefs) + len(self.hypers)

    @property
    def label(self) -> str:
        return f"{self.name} [{self.target}]"

    def phys(self, h, beta) -> dict:
        return self.physical(h, beta) if self.physical else {}

    def violations(self, h, beta) -> list[str]:
        return self.bounds(self.phys(h, beta)) if self.bounds else []

    def text(self, h, beta) -> str:
        return self.describe(self.phys(h, beta)) if self.describe else self.label


def _span(x):
    return float(np.percentile(x, 99) - np.percentile(x, 1)) or 1e-12


def _rms(x):
    return float(np.sqrt(np.mean(np.square(x)))) or 1e-300


def _slope(y, x) -> float:
    """Least-squares slope of y on x (the model's own stiffness on a channel)."""
    xc = x - x.mean()
    d = float(np.einsum('i,i->', xc, xc))
    return float(np.einsum('i,i->', xc, y - y.mean())) / d if d > 0 else 0.0


def _need(cond: bool, msg: str, out: list):
    if not cond:
        out.append(msg)


# ====================================================================== per-channel terms

def channel_terms(base, name: str, o, sign_k: float, q_seen: float | None = None) -> list[Term]:
    """Sensor, time and regime terms of one output channel ``o`` (:class:`baselines.Output`).
    ``sign_k``: the sign a positive stiffness (or damping) has on this channel's output."""
    t, dt = base.t, base.dt
    T = float(t[-1] - t[0])
    u = o.unit
    yf = o.yfeat if o.yfeat is not None else o.yhat
    terms: list[Term] = []
    kind = "sensor"

    def add(**kw):
        kw.setdefault("group", kw["name"])
        terms.append(Term(channels=(name,), **kw))

    one = np.ones_like(t)
    scale = o.scale

    def ureport(v):               # an offset in the channel's report unit
        return float(v) * scale

    add(name="sensor_offset", level="sensor", kind=kind, target=name, coefs=(f"offset [{u}]",),
        columns=lambda h: {name: one[:, None]},
        physical=lambda h, b: {f"offset [{u}]": ureport(b[0])},
        describe=lambda p: f"{name} offset {p[f'offset [{u}]']:+.3g} {u}")

    def gain_b(p):
        v = []
        _need(abs(p["gain_error"]) <= GAIN_BOUND, f"gain error {100 * p['gain_error']:+.0f} % beyond "
              f"+-{100 * GAIN_BOUND:.0f} %", v)
        return v
    add(name="sensor_gain", level="sensor", kind=kind, target=name, coefs=(f"offset [{u}]", "gain_error"),
        columns=lambda h: {name: np.column_stack([one, yf])},
        physical=lambda h, b: {f"offset [{u}]": ureport(b[0]), "gain_error": float(b[1])},
        bounds=gain_b, describe=lambda p: f"{name} gain {100 * p['gain_error']:+.1f} %, offset "
                                          f"{p[f'offset [{u}]']:+.3g} {u}")

    lag_hi = min(2.0, T / 10)
    add(name="sensor_lag", level="sensor", kind=kind, target=name,
        hypers=(Hyper("tau [s]", 2 * dt, lag_hi, tuple(np.geomspace(2 * dt, lag_hi, 16))),),
        offset=lambda h: {name: lowpass1(np.ascontiguousarray(yf), dt, float(h[0])) - yf},
        physical=lambda h, b: {"tau [s]": float(h[0])},
        describe=lambda p: f"{name} sensor lag (1st order) tau {1e3 * p['tau [s]']:.3g} ms")

    sd = max(float(np.sqrt(np.var(np.diff(o.y - o.yhat, 2)) / 6)), 1e-12)
    qhi = 30 * sd
    qgrid = tuple(sorted(tuple(np.geomspace(0.5 * sd, qhi, 24)) + ((q_seen,) if q_seen else ())))
    add(name="quantisation", level="sensor", kind=kind, target=name,
        hypers=(Hyper("step [SI]", 0.5 * sd, max(qhi, 1.01 * (q_seen or 0)), qgrid),),
        offset=lambda h: {name: float(h[0]) * np.round(yf / float(h[0])) - yf},
        physical=lambda h, b: {f"step [{u}]": ureport(h[0])},
        describe=lambda p: f"{name} quantised in steps of {p[f'step [{u}]']:.3g} {u}")

    if not (o.group == "pressure" and o.resim is not None):     # a pressure's delay is the valve's
        dmax = min(0.1, T / 20)
        add(name="transport_delay", level="sensor", kind=kind, target=name,
            hypers=(Hyper("delay [s]", dt, dmax, tuple(np.linspace(dt, dmax, 20))),),
            offset=lambda h: {name: delayed(yf, dt, float(h[0])) - yf},
            physical=lambda h, b: {"delay [s]": float(h[0])},
            describe=lambda p: f"{name} delayed {1e3 * p['delay [s]']:.3g} ms")

    # ---------------------------------------------------------------- time
    tau_lo = max(T / 100, 5 * dt)
    def drift_b(p):
        v = []
        _need(p["tau [s]"] <= T, f"drift time constant {p['tau [s]']:.3g} s longer than the record ({T:.0f} s)", v)
        return v
    add(name="drift", level="time", kind=kind, target=name,
        hypers=(Hyper("tau [s]", tau_lo, T, tuple(np.geomspace(tau_lo, T, 18))),),
        coefs=(f"offset [{u}]", f"amplitude [{u}]"),
        columns=lambda h: {name: np.column_stack([one, 1.0 - np.exp(-(t - t[0]) / float(h[0]))])},
        physical=lambda h, b: {"tau [s]": float(h[0]), f"offset [{u}]": ureport(b[0]),
                               f"amplitude [{u}]": ureport(b[1])},
        bounds=drift_b, describe=lambda p: f"{name} drift {p[f'amplitude [{u}]']:+.3g} {u}, tau {p['tau [s]']:.3g} s")
    add(name="ramp", level="time", kind=kind, target=name, coefs=(f"offset [{u}]", f"rate [{u}/s]"),
        columns=lambda h: {name: np.column_stack([one, t - t[0]])},
        physical=lambda h, b: {f"offset [{u}]": ureport(b[0]), f"rate [{u}/s]": ureport(b[1])},
        describe=lambda p: f"{name} ramp {p[f'rate [{u}/s]']:+.3g} {u}/s")

    if o.group == "pressure":
        return terms

    # ---------------------------------------------------------------- regime (mechanical)
    x, v = np.ascontiguousarray(o.x), o.v
    xu = "m" if (o.group == "force") else "rad"
    k_model = abs(_slope(o.yhat, x))
    ku = f"{u}/{xu}"

    def dissip(key, what):
        def b(p):
            out = []
            _need(p[key] * sign_k >= 0, f"{what} {p[key]:+.3g}: negative (it would feed energy in)", out)
            return out
        return b

    add(name="viscous_friction", level="regime", kind=base.kind, target=name, coefs=(f"damping [{u} s/{xu}]",),
        columns=lambda h: {name: v[:, None]},
        physical=lambda h, b: {f"damping [{u} s/{xu}]": float(b[0])},
        bounds=dissip(f"damping [{u} s/{xu}]", "damping"),
        describe=lambda p: f"{name} viscous damping {abs(p[f'damping [{u} s/{xu}]']):.3g} {u} s/{xu}")
    vs = float(np.percentile(np.abs(v), 90)) or 1e-9
    add(name="coulomb_friction", level="regime", kind=base.kind, target=name,
        hypers=(Hyper(f"v0 [{xu}/s]", vs * 3e-3, vs, tuple(vs * np.geomspace(3e-3, 1.0, 14))),),
        coefs=(f"amplitude [{u}]",), columns=lambda h: {name: np.tanh(v / float(h[0]))[:, None]},
        physical=lambda h, b: {f"v0 [{xu}/s]": float(h[0]), f"amplitude [{u}]": float(b[0])},
        bounds=dissip(f"amplitude [{u}]", "friction"),
        describe=lambda p: f"{name} Coulomb friction {abs(p[f'amplitude [{u}]']):.3g} {u}")
    sp = _span(x)
    add(name="hysteresis", level="regime", kind=base.kind, target=name,
        hypers=(Hyper(f"width [{xu}]", sp * 1e-3, sp * 0.5, tuple(sp * np.geomspace(1e-3, 0.5, 16))),),
        coefs=(f"amplitude [{u}]",), columns=lambda h: {name: dahl_state(x, float(h[0]))[:, None]},
        physical=lambda h, b: {f"width [{xu}]": float(h[0]), f"amplitude [{u}]": float(b[0])},
        bounds=dissip(f"amplitude [{u}]", "hysteresis force"),
        describe=lambda p: f"{name} Dahl hysteresis {abs(p[f'amplitude [{u}]']):.3g} {u}, width {p[f'width [{xu}]']:.3g} {xu}")
    c_lo, c_hi = max(5 * dt, 0.02), T / 2

    def creep_b(p):
        out = []
        _need(p[f"stiffness [{ku}]"] * sign_k >= 0, f"creep stiffness {p[f'stiffness [{ku}]']:+.3g} {ku}: negative", out)
        _need(p["tau [s]"] <= T / 2, f"creep time constant {p['tau [s]']:.3g} s: not resolved in a {T:.0f} s record", out)
        return out
    add(name="creep", level="regime", kind=base.kind, target=name,
        hypers=(Hyper("tau [s]", c_lo, c_hi, tuple(np.geomspace(c_lo, c_hi, 18))),),
        coefs=(f"stiffness [{ku}]",),
        columns=lambda h: {name: (x - lowpass1(x, dt, float(h[0])))[:, None]},
        physical=lambda h, b: {"tau [s]": float(h[0]), f"stiffness [{ku}]": float(b[0])},
        bounds=creep_b, describe=lambda p: f"{name} creep (Maxwell) {abs(p[f'stiffness [{ku}]']):.3g} {ku}, tau {p['tau [s]']:.3g} s")
    add(name="stiffening", level="regime", kind=base.kind, target=name, coefs=(f"cubic [{u}/{xu}^3]", f"quadratic [{u}/{xu}^2]"),
        columns=lambda h: {name: np.column_stack([x ** 3, x * np.abs(x)])},
        physical=lambda h, b: {f"cubic [{u}/{xu}^3]": float(b[0]), f"quadratic [{u}/{xu}^2]": float(b[1])},
        describe=lambda p: f"{name} cubic stiffening")
    q = np.percentile(x, [10, 90])
    for side, f in (("above", lambda x, k: np.maximum(x - k, 0.0)), ("below", lambda x, k: np.minimum(x - k, 0.0))):
        def hinge_b(p, side=side):
            out = []
            if base.kind != "platform":
                _need(p[f"stiffness [{ku}]"] * sign_k >= -k_model, f"stiffness past the knee "
                      f"{p[f'stiffness [{ku}]']:+.3g} {ku}: the total would be negative", out)
            return out
        add(name=f"hinge_{side}", level="regime", kind=base.kind, target=name, group="hinge",
            hypers=(Hyper(f"knee [{xu}]", float(q[0]), float(q[1]), tuple(np.linspace(q[0], q[1], 17)), log=False),),
            coefs=(f"stiffness [{ku}]",), columns=lambda h, f=f: {name: f(x, float(h[0]))[:, None]},
            physical=lambda h, b: {f"knee [{xu}]": float(h[0]), f"stiffness [{ku}]": float(b[0])},
            bounds=hinge_b,
            describe=lambda p, side=side: f"{name} stiffness {p[f'stiffness [{ku}]']:+.3g} {ku} {side} a knee at "
                                          f"{p[f'knee [{xu}]']:.3g} {xu}")
    if base.kind == "vertebra" and base.load is not None:
        load = base.load
        add(name="preload_dependence", level="regime", kind=base.kind, target=name, coefs=(f"stiffness_per_N [{ku}/N]",),
            columns=lambda h: {name: (load * x)[:, None]},
            physical=lambda h, b: {f"stiffness_per_N [{ku}/N]": float(b[0])},
            describe=lambda p: f"{name} stiffness growing with the compression")
    return terms


# ====================================================================== multi-axis sensors

def six_axis_terms(base) -> list[Term]:
    """Cross-talk rows and the mount rotation of a six-axis load cell (vertebra, platform)."""
    names = ("Fx", "Fy", "Fz", "Mx", "My", "Mz")
    if not all(n in base.outputs for n in names):
        return []
    Y = {n: (base.outputs[n].yfeat if base.outputs[n].yfeat is not None else base.outputs[n].yhat) for n in names}
    rms = {n: _rms(Y[n] - Y[n].mean()) for n in names}
    terms = []
    for n in names:
        others = [m for m in names if m != n]

        def xt_b(p, n=n, others=others):
            out = []
            for m in others:
                c = p[f"from {m}"] * rms[m] / rms[n]
                _need(abs(c) <= CROSSTALK_BOUND, f"cross-talk from {m} {c:+.2f} of {n}'s size", out)
            return out
        terms.append(Term(name="crosstalk", level="sensor", kind="sensor", target=f"load cell row {n}", channels=(n,),
                          coefs=tuple(f"from {m}" for m in others), group="crosstalk",
                          columns=lambda h, n=n, others=others: {n: np.column_stack([Y[m] for m in others])},
                          physical=lambda h, b, others=others: {f"from {m}": float(c) for m, c in zip(others, b)},
                          bounds=xt_b,
                          describe=lambda p, n=n: f"load cell cross-talk into {n}: " + ", ".join(
                              f"{k[5:]} {v:+.3g}" for k, v in p.items() if abs(v) > 0)))
    F = np.stack([Y[n] for n in names[:3]], axis=1)
    M = np.stack([Y[n] for n in names[3:]], axis=1)
    E = np.eye(3)

    def rot_cols(h):
        # a small rotation theta of the load cell's axes: F' = F - theta x F (the same for M)
        cols = {}
        for j, n in enumerate(names):
            V = F if j < 3 else M
            jj = j % 3
            cols[n] = np.column_stack([-np.cross(E[k], V)[:, jj] for k in range(3)])
        return cols

    def rot_b(p):
        out = []
        for a in ("x", "y", "z"):
            _need(abs(p[f"theta_{a} [rad]"]) <= ANGLE_BOUND_RAD, f"mount rotation about {a} "
                  f"{math.degrees(p[f'theta_{a} [rad]']):+.1f} deg beyond 15 deg", out)
        return out
    terms.append(Term(name="mount_rotation", level="sensor", kind="sensor", target="load cell", channels=names,
                      coefs=("theta_x [rad]", "theta_y [rad]", "theta_z [rad]"), columns=rot_cols,
                      physical=lambda h, b: {f"theta_{a} [rad]": float(c) for a, c in zip("xyz", b)},
                      bounds=rot_b, describe=lambda p: "load cell mount rotated " + ", ".join(
                          f"{math.degrees(v):+.2f} deg about {k[6]}" for k, v in p.items())))
    return terms


# ====================================================================== element level

def _scale_term(name, kind, target, channels, cols_fn, what, group=None):
    """An element parameter scaled by (1 + a): columns = d prediction / d ln(parameter)."""
    def b(p):
        out = []
        f = p["factor"]
        _need(SCALE_BOUNDS[0] <= f <= SCALE_BOUNDS[1], f"{target} {what} x{f:.2f} outside "
              f"x{SCALE_BOUNDS[0]:.2f}..x{SCALE_BOUNDS[1]:.0f}", out)
        return out
    return Term(name=name, level="element", kind=kind, target=target, channels=channels, coefs=("change",),
                columns=cols_fn, physical=lambda h, bb: {"factor": 1.0 + float(bb[0])}, bounds=b,
                describe=lambda p: f"{target} {what} x{p['factor']:.3g}", group=group or f"{name} {target}")


def _offset_term(name, kind, target, channels, cols_fn, key, bound, what, scale_txt=1.0, unit_txt=""):
    def b(p):
        out = []
        _need(abs(p[key]) <= bound, f"{target} {what} {p[key]:+.3g} beyond +-{bound:g}", out)
        return out
    return Term(name=name, level="element", kind=kind, target=target, channels=channels, coefs=(key,),
                columns=cols_fn, physical=lambda h, bb: {key: float(bb[0])}, bounds=b,
                describe=lambda p: f"{target} {what} {p[key] * scale_txt:+.3g} {unit_txt}", group=f"{name} {target}")


# ---------------------------------------------------------------- actuator

ACTUATOR_PARAMS = {          # identified parameter -> (what it is, how it is changed)
    "k2": "fill rate k2 (eq. 4.31)", "l2": "exhaust rate l2 (eq. 4.33)",
    "V0": "dead volume V0 (eq. 4.25)", "dVds": "volume slope dV/ds (eq. 4.25)",
}


def modified_actuator(m, changes: list[dict]):
    """A copy of ActuatorModel ``m`` with identified parameters scaled: {name: factor}."""
    k, l, V0, dv = np.array(m.k, float), np.array(m.l, float), float(m.V0), np.array(m.dVds_coef, float)
    for ch in changes:
        for nm, f in ch.items():
            if nm == "k2":
                k[1] = k[1] * f
            elif nm == "l2":
                l[1] = l[1] * f
            elif nm == "V0":
                V0 *= f
            elif nm == "dVds":
                dv = dv * f
            else:
                raise ValueError(f"not an identified actuator parameter: {nm}")
    return dataclasses.replace(m, k=k, l=l, V0=V0, dVds_coef=dv, _grid=None, _vcache=None)


def actuator_terms(base) -> list[Term]:
    terms = []
    info = base.info.get("actuators", {})
    for i, inf in info.items():
        pn, qn = f"p{i}", f"Q{i}"
        m, s, p = inf["model"], inf["s_loo"], inf["p_loo"]
        # ---- input terms, per valve
        def tr(nm, pn=pn):
            return lambda h: {pn: [(nm, float(h[0]))]}
        dmax = 0.1
        u = base.signals[f"u{i}"]
        ulo, uhi = float(np.percentile(u, 1)), float(np.percentile(u, 99))
        umed = float(np.median(u))
        for nm, hy, what in (
                ("transport_delay", Hyper("delay [s]", 0.5e-3, dmax, tuple(np.geomspace(1e-3, dmax, 14))), "delay"),
                ("valve_lag", Hyper("tau [s]", 0.5e-3, 0.5, tuple(np.geomspace(1e-3, 0.5, 12))), "1st-order lag"),
                ("valve_dynamics", Hyper("f [Hz]", 1.0, 100.0, tuple(np.geomspace(1.0, 100.0, 12))), "2nd-order dynamics"),
                ("saturation_high", Hyper("u_max [V]", umed, uhi, tuple(np.linspace(umed, uhi, 10)), log=False), "saturates above"),
                ("saturation_low", Hyper("u_min [V]", ulo, umed, tuple(np.linspace(ulo, umed, 10)), log=False), "saturates below")):
            key = hy.key
            unit = key.split("[")[1].rstrip("]")
            terms.append(Term(name=nm, level="input", kind="input", target=f"valve {i}", channels=(pn,), hypers=(hy,),
                              transforms=tr(nm), physical=lambda h, b, key=key: {key: float(h[0])},
                              describe=lambda p, key=key, what=what, unit=unit, i=i:
                              f"valve {i} {what} {p[key] * (1e3 if unit == 's' else 1):.3g} {'ms' if unit == 's' else unit}"))
        cgrid = tuple(np.linspace(ulo, uhi, 6))
        wgrid = tuple(np.geomspace(0.02, 0.6, 5))
        terms.append(Term(name="dead_band", level="input", kind="input", target=f"valve {i}", channels=(pn,),
                          hypers=(Hyper("centre [V]", ulo, uhi, cgrid, log=False), Hyper("width [V]", 0.005, 1.0, wgrid)),
                          transforms=lambda h, pn=pn: {pn: [("dead_band", (float(h[0]), float(h[1])))]},
                          physical=lambda h, b: {"centre [V]": float(h[0]), "width [V]": float(h[1])},
                          describe=lambda p, i=i: f"valve {i} dead band {p['width [V]']:.3g} V about {p['centre [V]']:.3g} V"))
        if "psup" in base.signals:
            ps = float(np.mean(base.signals["psup"]))
            terms.append(Term(name="supply_variation", level="input", kind="input", target=f"valve {i}", channels=(pn,),
                              hypers=(Hyper("p_ref [Pa]", 0.8 * ps, 1.2 * ps, tuple(ps * np.linspace(0.85, 1.15, 13)), log=False),),
                              transforms=tr("supply_variation"), physical=lambda h, b: {"p_ref [Pa]": float(h[0])},
                              describe=lambda p, i=i: f"valve {i} filling follows the supply (p_ref {p['p_ref [Pa]'] / 1e5:.3g} bar)"))
        # ---- element terms: identified parameters, the model re-simulated with the parameter
        # scaled (a hyper-parameter: refitted jointly without linearisation)
        for par, what in ACTUATOR_PARAMS.items():
            def sb(p, par=par, what=what, i=i):
                out = []
                _need(SCALE_BOUNDS[0] <= p["factor"] <= SCALE_BOUNDS[1], f"actuator {i} {what} x{p['factor']:.2f} "
                      f"outside x{SCALE_BOUNDS[0]:.2f}..x{SCALE_BOUNDS[1]:.0f}", out)
                return out
            terms.append(Term(name="actuator_parameter", level="element", kind="actuator", target=f"actuator {i} {par}",
                              channels=(pn,), group=f"actuator_parameter {i} {par}",
                              hypers=(Hyper("factor", SCALE_BOUNDS[0], SCALE_BOUNDS[1],
                                            tuple(np.geomspace(0.5, 2.0, 9))),),
                              transforms=lambda h, par=par, pn=pn: {pn: [("model", ((par, float(h[0])),))]},
                              physical=lambda h, b: {"factor": float(h[0])}, bounds=sb,
                              describe=lambda p, par=par, what=what, i=i: f"actuator {i} {what} x{p['factor']:.3g}"))
        # force side: eq. 4.28's g(s, p) scaled, or shifted in stroke or pressure
        g0 = m.force(s, p)
        terms.append(_scale_term("actuator_parameter", "actuator", f"actuator {i} force polynomial", (qn,),
                                 lambda h, qn=qn, g0=g0: {qn: g0[:, None]}, "force polynomial g(s, p)"))
        # the polynomial at the shifted stroke / pressure (a hyper-parameter), by its Taylor
        # series to third order from central differences (one evaluation set, not one per value)
        taylor: dict = {}

        def shifted(d, which, m=m, s=s, p=p, g0=g0, taylor=taylor):
            if which not in taylor:
                hh = 1e-3 if which == "s" else 2e4
                f = lambda k: m.force(s + k * hh, p) if which == "s" else m.force(s, p + k * hh)
                fm2, fm1, fp1, fp2 = f(-2), f(-1), f(1), f(2)
                taylor[which] = ((fp1 - fm1) / (2 * hh), (fp1 - 2 * g0 + fm1) / hh ** 2,
                                 (fp2 - 2 * fp1 + 2 * fm1 - fm2) / (2 * hh ** 3))
            d1, d2, d3 = taylor[which]
            return d1 * d + d2 * d * d / 2 + d3 * d ** 3 / 6
        for what, key, lim, sc, un, which in (
                ("stroke zero", "offset [m]", 5e-3, 1e3, "mm", "s"),
                ("pressure zero", "offset [Pa]", 5e4, 1e-5, "bar", "p")):
            grid = tuple(np.r_[-np.geomspace(lim, lim / 100, 8), np.geomspace(lim / 100, lim, 8)])
            terms.append(Term(name="actuator_parameter", level="element", kind="actuator", target=f"actuator {i} {what}",
                              channels=(qn,), group=f"actuator_parameter {i} {what}",
                              hypers=(Hyper(key, -lim, lim, grid, log=False),),
                              offset=lambda h, qn=qn, which=which, shifted=shifted: {qn: shifted(float(h[0]), which)},
                              physical=lambda h, b, key=key: {key: float(h[0])},
                              describe=lambda p, key=key, what=what, sc=sc, un=un, i=i:
                              f"actuator {i} {what} offset {p[key] * sc:+.3g} {un}"))
    return terms


# ---------------------------------------------------------------- vertebra

DISC_DIRECTIONS = {          # name -> [(row, column)] of kernels' disc arrays (row 0: q >= 0, 1: q < 0)
    "k_x+": [(0, 0)], "k_x-": [(1, 0)], "k_y": [(0, 1), (1, 1)], "k_z+": [(0, 2)], "k_z-": [(1, 2)],
    "k_phix": [(0, 3), (1, 3)], "k_phiy+": [(0, 4)], "k_phiy-": [(1, 4)], "k_phiz": [(0, 5), (1, 5)],
}
VERTEBRA_DECIMATE = 5        # element sensitivities every 5th sample (20 Hz at 100 Hz), interpolated
L0_STEP = 1e-3


def _decimated_poses(base):
    """A copy of the record's segment, the indices of every VERTEBRA_DECIMATE-th
    sample (and the last), the record's length, and C5's pose (R, p [m] in K6) at those samples
    from the leave-one-out smoothed displacement."""
    from spinehil.core.spatial import bryant_matrix
    from vertebra_model.model import Segment
    seg0 = base.info["segment"]
    seg = Segment(seg0.params, seg0.facet_model, seg0.elements)
    d = base.info["d_loo"]
    n = len(d)
    idx = np.unique(np.r_[np.arange(0, n, VERTEBRA_DECIMATE), n - 1])
    r0 = seg.params.r_K6_K5
    poses = [(np.ascontiguousarray(bryant_matrix(d[k, 3:]) @ seg.R0), d[k, :3] + r0) for k in idx]
    return seg, idx, n, poses


def vertebra_sensitivities(base) -> dict[str, np.ndarray]:
    """d(load)/d(parameter) at the leave-one-out smoothed pose, (n, 6) per element parameter:
    stiffness scales per ligament and disc direction and of the facets (d/d ln k: exact, the
    wrench is linear in them) and a ligament's reference length (d/d ln l0, a forward
    difference); the facet gap is re-evaluated instead (:func:`vertebra_gap_change`). Every
    VERTEBRA_DECIMATE-th sample, interpolated."""
    seg, idx, n, poses = _decimated_poses(base)

    def load_all():
        return np.array([-seg.wrench(R, p) for R, p in poses])
    W0 = load_all()
    out = {}

    def record(name, W, step):
        S = (W - W0) / step
        if np.max(np.abs(S)) > 0:
            out[name] = np.stack([np.interp(np.arange(n), idx, S[:, j]) for j in range(6)], axis=1)
    F0 = seg.lig_curves.F.copy()
    for li, nm in enumerate(seg.lig_names):
        seg.lig_curves.F[li] = F0[li] * 2.0
        record(f"ligament {nm} stiffness", load_all(), 1.0)
        seg.lig_curves.F[li] = F0[li]
    l00 = seg.lig_l0.copy()
    for li, nm in enumerate(seg.lig_names):
        seg.lig_l0[li] = l00[li] * (1 + L0_STEP)
        record(f"ligament {nm} reference length", load_all(), L0_STEP)
        seg.lig_l0[li] = l00[li]
    K0 = seg._disc_k.copy()
    for nm, cells in DISC_DIRECTIONS.items():
        for r, c in cells:
            seg._disc_k[r, c] = K0[r, c] * 2.0
        record(f"disc {nm}", load_all(), 1.0)
        seg._disc_k[:] = K0
    law0 = seg._law.copy()
    seg._law[0], seg._law[2] = law0[0] * 2.0, law0[2] * 2.0
    record("facet stiffness", load_all(), 1.0)
    seg._law[:] = law0
    return out


def vertebra_gap_change(base, gap_m: float) -> np.ndarray:
    """The load's change (n, 6) when the facet gap widens by ``gap_m`` [m] (negative: closes;
    :func:`vertebra_model.parameters.with_facet_gap`), the segment with that gap evaluated (the
    contact is lost or gained: no linearisation), every VERTEBRA_DECIMATE-th sample,
    interpolated."""
    from vertebra_model.model import Segment
    from vertebra_model.parameters import with_facet_gap
    cache = base.info.setdefault("_gap", {})
    if "seg" not in cache:
        seg, idx, n, poses = _decimated_poses(base)
        cache.update(seg=seg, idx=idx, n=n, poses=poses)
        cache["W0"] = np.array([-seg.wrench(R, p) for R, p in cache["poses"]])
    seg0, idx, n = cache["seg"], cache["idx"], cache["n"]
    seg = Segment(with_facet_gap(seg0.params, gap_m), seg0.facet_model, seg0.elements)
    D = np.array([-seg.wrench(R, p) for R, p in cache["poses"]]) - cache["W0"]
    return np.stack([np.interp(np.arange(n), idx, D[:, j]) for j in range(6)], axis=1)


def vertebra_terms(base) -> list[Term]:
    names = tuple(n for n in ("Fx", "Fy", "Fz", "Mx", "My", "Mz") if n in base.outputs)
    order = ("Fx", "Fy", "Fz", "Mx", "My", "Mz")
    lazy: dict = {}

    def S(name):
        if "s" not in lazy:
            lazy["s"] = vertebra_sensitivities(base)
        return lazy["s"].get(name)

    def cols(name):
        def f(h):
            M = S(name)
            return {c: (M[:, order.index(c)][:, None] if M is not None else np.zeros((len(base.t), 1))) for c in names}
        return f
    seg = base.info["segment"]
    terms = []
    for nm in seg.lig_names:
        terms.append(_scale_term("element_stiffness", "vertebra", f"ligament {nm}", names,
                                 cols(f"ligament {nm} stiffness"), "stiffness"))
        l0 = float(seg.lig_l0[list(seg.lig_names).index(nm)])

        def b(p, l0=l0, nm=nm):
            out = []
            _need(abs(p["change"]) <= 0.2, f"ligament {nm} reference length {100 * p['change']:+.0f} % beyond +-20 %", out)
            return out
        terms.append(Term(name="element_reference_length", level="element", kind="vertebra",
                          target=f"ligament {nm}", channels=names, coefs=("change",),
                          columns=cols(f"ligament {nm} reference length"),
                          physical=lambda h, bb, l0=l0: {"change": float(bb[0]), "delta_l0 [m]": float(bb[0]) * l0},
                          bounds=b, group=f"element_reference_length {nm}",
                          describe=lambda p, nm=nm: f"ligament {nm} reference length {1e3 * p['delta_l0 [m]']:+.3g} mm "
                                                    f"(pre-strain {-100 * p['change']:+.2g} %)"))
    for nm in DISC_DIRECTIONS:
        terms.append(_scale_term("element_stiffness", "vertebra", f"disc {nm}", names, cols(f"disc {nm}"), "stiffness"))
    terms.append(_scale_term("element_stiffness", "vertebra", "facets", names, cols("facet stiffness"), "contact stiffness"))
    gmax = 1e-3
    ggrid = tuple(np.r_[-np.geomspace(gmax / 2, 2e-5, 5), np.geomspace(2e-5, gmax / 2, 5)])

    def gap_off(h):
        D = vertebra_gap_change(base, float(h[0]))
        return {c: D[:, order.index(c)] for c in names}
    terms.append(Term(name="element_gap", level="element", kind="vertebra", target="facet gap", channels=names,
                      hypers=(Hyper("gap [m]", -gmax, gmax, ggrid, log=False),), offset=gap_off,
                      physical=lambda h, b: {"gap [m]": float(h[0])}, group="element_gap",
                      describe=lambda p: f"facet gap {1e3 * p['gap [m]']:+.3g} mm"))
    return terms


# ---------------------------------------------------------------- platform

PLATFORM_LENGTH_STEP_M = 1e-5
PLATFORM_DECIMATE = 10


def platform_terms(base) -> list[Term]:
    names = ("Fx", "Fy", "Fz", "Mx", "My", "Mz")
    inf = base.info
    M, Ql = inf["M"], inf["Q_loo"]
    terms = []
    lazy: dict = {}

    def length_sens():
        if "L" not in lazy:
            from platform_ctrl import kinetostatics as ks
            g = inf["geometry"]
            s = inf["s_loo"]
            n = len(s)
            idx = np.unique(np.r_[np.arange(0, n, PLATFORM_DECIMATE), n - 1])
            out = np.zeros((6, len(idx), 6))
            for j, k in enumerate(idx):
                W0 = M[k] @ Ql[k] - g.weight_wrench(inf["R"][k], inf["p"][k])
                for i in range(6):
                    ds = np.zeros(6)
                    ds[i] = PLATFORM_LENGTH_STEP_M
                    R, p, _ = ks.forward_kinematics(g, g.rho_mid + s[k] + ds, inf["R"][k], inf["p"][k])
                    out[i, j] = (ks.wrench_of_leg_forces(g, R, p, Ql[k]) - g.weight_wrench(R, p) - W0) / PLATFORM_LENGTH_STEP_M
            lazy["L"] = np.stack([np.stack([np.interp(np.arange(n), idx, out[i, :, c]) for c in range(6)], axis=1)
                                  for i in range(6)])
        return lazy["L"]

    for i in range(6):
        gain = M[:, :, i] * Ql[:, i:i + 1]
        off = M[:, :, i]

        def gb(p, i=i):
            out = []
            _need(abs(p["gain_error"]) <= GAIN_BOUND, f"leg {i + 1} force gain {100 * p['gain_error']:+.0f} % beyond +-50 %", out)
            return out
        terms.append(Term(name="leg_force_gain", level="element", kind="platform", target=f"leg {i + 1}", channels=names,
                          coefs=("gain_error",), columns=lambda h, G=gain: {c: G[:, j][:, None] for j, c in enumerate(names)},
                          physical=lambda h, b: {"gain_error": float(b[0])}, bounds=gb, group=f"leg_force_gain {i + 1}",
                          describe=lambda p, i=i: f"leg {i + 1} force gain {100 * p['gain_error']:+.2g} %"))
        terms.append(_offset_term("leg_force_offset", "platform", f"leg {i + 1}", names,
                                  lambda h, O=off: {c: O[:, j][:, None] for j, c in enumerate(names)},
                                  "offset [N]", 200.0, "force offset", 1.0, "N"))
        terms.append(_offset_term("leg_length_offset", "platform", f"leg {i + 1}", names,
                                  lambda h, i=i: {c: length_sens()[i][:, j][:, None] for j, c in enumerate(names)},
                                  "offset [m]", 5e-3, "length offset", 1e3, "mm"))
    return terms


# ====================================================================== the space of a baseline

def hypotheses(base, channels: list[str] | None = None, quantised: dict | None = None) -> list[Term]:
    """Every term of the space that applies to ``base`` (restricted to ``channels``;
    ``quantised``: channel -> the lattice step its readings lie on, added to its grid)."""
    chans = [c for c in base.outputs if channels is None or c in channels]
    terms: list[Term] = []
    for c in chans:
        o = base.outputs[c]
        if base.kind == "platform":
            sign_k = -1.0            # the TCP wrench the legs deliver: joint friction takes from it
        else:
            sl = _slope(o.yhat, o.x)
            sign_k = 1.0 if sl >= 0 else -1.0
        terms += channel_terms(base, c, o, sign_k, (quantised or {}).get(c))
    if base.kind in ("vertebra", "platform"):
        terms += six_axis_terms(base)
    if base.kind == "actuator":
        terms += actuator_terms(base)
    elif base.kind == "vertebra":
        terms += vertebra_terms(base)
    elif base.kind == "platform":
        terms += platform_terms(base)
    keep = set(chans)
    return [t for t in terms if set(t.channels) & keep]
