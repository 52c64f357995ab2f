"""Validation of the C5-C6 model against Moroney et al. 1988 (thesis 2.3.3, Figure 2.17).

Runs the load cases of ``vertebra_model/reference/moroney_1988_load_cases.toml`` (Table 2.1 directions,
49 N preload) by continuation from the preloaded equilibrium and compares the
main motion with the reference data of ``vertebra_model/reference``.
"""

from __future__ import annotations

import math
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from spinehil.core.errors import InputError, ParameterError
from spinehil.core.units import split_key, to_si
from vertebra_model import reference_path
from vertebra_model.model import LOAD_POINTS, Segment
from vertebra_model.parameters import LIGAMENT_NAMES
from vertebra_model.statics import Equilibrium, load_curve, solve_equilibrium

REFERENCE_FILE = reference_path("moroney_1988")
LOAD_CASES_FILE = reference_path("moroney_1988_load_cases")
LOAD_KEYS = {"Fx": ("force", 0), "Fy": ("force", 1), "Fz": ("force", 2),
             "Mx": ("moment", 0), "My": ("moment", 1), "Mz": ("moment", 2)}
MOTIONS = ("x", "y", "z", "phix", "phiy", "phiz")


def motion_units(name: str) -> tuple[str, float]:
    """Human unit and factor from SI for a displacement component."""
    return ("mm", 1e3) if name in ("x", "y", "z") else ("deg", 180.0 / math.pi)


def parse_load_table(table: dict[str, Any], where: str) -> tuple[np.ndarray, np.ndarray]:
    """``{"Fx [N]": 20, "My [Nm]": 1.8}`` -> (force [N], moment [Nm]); names the bad key."""
    F, M = np.zeros(3), np.zeros(3)
    for key, value in table.items():
        name, unit = split_key(key)
        if name not in LOAD_KEYS:
            raise InputError(f"{where}: unknown load component {key!r}; expected {', '.join(LOAD_KEYS)}")
        if unit is None:
            raise InputError(f"{where}: {key!r} has no unit, write e.g. '{name} [N]' or '{name} [Nm]'")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise InputError(f"{where}: {key!r} = {value!r} is not a finite number")
        dim, i = LOAD_KEYS[name]
        try:
            si = to_si(float(value), unit, dim, f"{where}: {key!r}")
        except ParameterError as exc:
            raise InputError(str(exc)) from None
        (F if dim == "force" else M)[i] = si
    return F, M


@dataclass
class LoadCase:
    name: str
    force: np.ndarray
    moment: np.ndarray
    main: str


@dataclass
class LoadCases:
    name: str
    point: str
    steps: int
    preload_force: np.ndarray
    preload_moment: np.ndarray
    cases: list[LoadCase] = field(default_factory=list)


def load_cases(path: str | Path = LOAD_CASES_FILE) -> LoadCases:
    """Read and check a static load-case file (Moroney 1988 by default); a bad field raises naming it."""
    where = str(path)
    try:
        tree = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise InputError(f"{where}: cannot read load cases: {exc}") from None
    allowed = {"name", "point", "steps", "preload", "cases"}
    for k in tree:
        if k not in allowed:
            raise InputError(f"{where}: unknown field {k!r}; expected {', '.join(sorted(allowed))}")
    point = tree.get("point", "K5")
    if point not in LOAD_POINTS:
        raise InputError(f"{where}: point = {point!r}; expected one of {', '.join(LOAD_POINTS)}")
    steps = tree.get("steps", 10)
    if not isinstance(steps, int) or steps < 1:
        raise InputError(f"{where}: steps = {steps!r} must be a positive integer")
    pF, pM = parse_load_table(tree.get("preload", {}), f"{where} [preload]")
    cases = []
    for i, c in enumerate(tree.get("cases", [])):
        c = dict(c)
        name = c.pop("name", None)
        main = c.pop("main", None)
        label = f"{where} cases[{i}] ({name})"
        if not isinstance(name, str):
            raise InputError(f"{label}: missing 'name'")
        if main not in MOTIONS:
            raise InputError(f"{label}: main = {main!r}; expected one of {', '.join(MOTIONS)}")
        F, M = parse_load_table(c, label)
        cases.append(LoadCase(name, F, M, main))
    if not cases:
        raise InputError(f"{where}: no [[cases]]")
    return LoadCases(tree.get("name", Path(path).stem), point, steps, pF, pM, cases)


def load_reference(path: Path = REFERENCE_FILE) -> dict[str, dict[str, Any]]:
    """Reference mean/SD [deg] or whole-segment stiffness [N/m] per case name, with provenance."""
    tree = tomllib.loads(path.read_text())
    out = {}
    for case, t in tree.items():
        ref: dict[str, Any] = {"provenance": t.get("provenance", "")}
        for key, value in t.items():
            name, unit = split_key(key)
            if name == "mean":
                ref["mean"] = to_si(value, unit, "angle", f"{path} [{case}] {key}")
            elif name == "sd":
                ref["sd"] = to_si(value, unit, "angle", f"{path} [{case}] {key}")
            elif name == "stiffness":
                ref["stiffness"] = to_si(value, unit, "stiffness", f"{path} [{case}] {key}")
        out[case] = ref
    return out


def pose_dict(d: np.ndarray) -> dict[str, float]:
    """Displacement [m, rad] -> {"x_mm", ..., "phiz_deg"}."""
    out = {}
    for name, x in zip(MOTIONS, d):
        unit, f = motion_units(name)
        out[f"{name}_{unit}"] = float(x * f)
    return out


def element_report(segment: Segment, eq: Equilibrium) -> dict[str, Any]:
    """Every element's load at an equilibrium: ligament force/strain, facet force/state, disc."""
    ev = eq.evaluation
    out: dict[str, Any] = {}
    for i, name in enumerate(segment.lig_names):
        out[name] = {"force_N": float(ev.ligament_force[i]), "strain": float(ev.ligament_strain[i]),
                     "length_mm": float(ev.ligament_length[i] * 1e3),
                     "failed": bool(ev.ligament_failed[i])}
    for side, g, F in segment.facet_contacts(ev):
        out[f"facet_{side}"] = {
            "force_N": float(F), "state": g.state if g else "separated",
            "penetration_mm": float(g.depth * 1e3) if g else 0.0,
            "point_mm": (g.point * 1e3).round(4).tolist() if g else None,
        }
    td = ev.tau_disc
    out["disc"] = {"Fx_N": float(td[0]), "Fy_N": float(td[1]), "Fz_N": float(td[2]),
                   "Mx_Nm": float(td[3]), "My_Nm": float(td[4]), "Mz_Nm": float(td[5])}
    return out


def load_dict(F: np.ndarray, M: np.ndarray) -> dict[str, float]:
    return {"Fx_N": float(F[0]), "Fy_N": float(F[1]), "Fz_N": float(F[2]),
            "Mx_Nm": float(M[0]), "My_Nm": float(M[1]), "Mz_Nm": float(M[2])}


def run_case(segment: Segment, protocol: LoadCases, case: LoadCase, preload: Equilibrium,
             ref: dict[str, Any] | None) -> dict[str, Any]:
    """One load case by continuation from the preloaded equilibrium; the result as a dict."""
    base = segment.load(protocol.preload_force, protocol.preload_moment, protocol.point)
    inc = segment.load(case.force, case.moment, protocol.point)
    curve = load_curve(segment, base, inc, protocol.steps, q0=preload.q)
    d0 = segment.displacement(preload.q)
    k = MOTIONS.index(case.main)
    unit, f = motion_units(case.main)
    loads = np.concatenate([case.force, case.moment])
    main_load = loads[np.abs(loads).argmax()]
    magnitude, sign = float(abs(main_load)), float(np.sign(main_load))
    disp = [segment.displacement(e.q) - d0 for e in curve]
    main = [sign * d[k] * f for d in disp]
    final = curve[-1]
    out: dict[str, Any] = {
        "name": case.name, "load": load_dict(case.force, case.moment),
        "model": main[-1], "unit": unit, "main_motion": case.main,
        "ref_mean": None, "ref_sd": None, "z": None, "provenance": "",
        "coupled": {k2: v for k2, v in pose_dict(disp[-1]).items() if not k2.startswith(case.main + "_")},
        "elements": element_report(segment, final),
        "iterations": int(sum(e.iterations for e in curve[1:])),
        "residual": float(max(e.residual for e in curve)),
        "curve": {"load": [magnitude * j / protocol.steps for j in range(protocol.steps + 1)],
                  "motion": main},
    }
    if ref:
        out["provenance"] = ref["provenance"]
        if "mean" in ref:
            out["ref_mean"] = ref["mean"] * f
            out["ref_sd"] = ref["sd"] * f
            out["z"] = (out["model"] - out["ref_mean"]) / out["ref_sd"]
        elif "stiffness" in ref:
            out["ref_mean"] = magnitude / ref["stiffness"] * f
            out["ratio"] = out["model"] / out["ref_mean"]
    return out


def validate(segment: Segment, protocol: LoadCases | None = None,
             reference: dict[str, dict[str, Any]] | None = None) -> dict[str, Any]:
    """All cases of a protocol for one segment; the JSON-shaped result."""
    protocol = protocol or load_cases()
    reference = reference if reference is not None else load_reference()
    t0 = time.perf_counter()
    unloaded = solve_equilibrium(segment, segment.load(np.zeros(3), np.zeros(3), protocol.point))
    preload = solve_equilibrium(segment, segment.load(protocol.preload_force, protocol.preload_moment,
                                                      protocol.point), unloaded.q)
    cases = [run_case(segment, protocol, c, preload, reference.get(c.name)) for c in protocol.cases]
    elapsed = time.perf_counter() - t0
    alone = {}
    for c in protocol.cases:  # each case's load without the preload: the facets' share of it
        eq = solve_equilibrium(segment, segment.load(c.force, c.moment, protocol.point), unloaded.q)
        alone[c.name] = {"facet_force_N": [float(F) for _, _, F in segment.facet_contacts(eq.evaluation)],
                         "pose": pose_dict(segment.displacement(eq.q))}
    return {
        "cases": cases,
        "facets": segment.facet_model,
        "parameters": segment.params.name,
        "preload": load_dict(protocol.preload_force, protocol.preload_moment),
        "unloaded_equilibrium": {"pose": pose_dict(segment.displacement(unloaded.q)),
                                 "elements": element_report(segment, unloaded)},
        "preloaded_equilibrium": {"pose": pose_dict(segment.displacement(preload.q))},
        "without_preload": alone,
        "solver": {"method": "Newton-Raphson, analytic tangent, line search + load stepping",
                   "iterations": int(sum(c["iterations"] for c in cases)),
                   "max_relative_residual": float(max(c["residual"] for c in cases)),
                   "continuation_steps": protocol.steps, "time_s": elapsed},
    }


# ------------------------------------------------------------------ reports

def format_table(result: dict[str, Any]) -> str:
    """The validation table: main and coupled motions, reference, z, element loads."""
    lines = [f"Moroney validation, facets = {result['facets']}, parameters = {result['parameters']}, "
             f"preload Fz = {result['preload']['Fz_N']:.0f} N",
             f"{'case':5s} {'load':>14s} {'model':>11s} {'ref mean':>9s} {'ref SD':>7s} {'z':>6s}  "
             f"{'coupled motions (mm, deg)':48s}"]
    for c in result["cases"]:
        load = next(f"{k.split('_')[0]}={v:+.1f}{k.split('_')[1]}" for k, v in c["load"].items() if v)
        ref = f"{c['ref_mean']:9.3f}" if c["ref_mean"] is not None else f"{'-':>9s}"
        sd = f"{c['ref_sd']:7.2f}" if c["ref_sd"] is not None else f"{'-':>7s}"
        z = f"{c['z']:+6.2f}" if c["z"] is not None else (f"x{c['ratio']:5.2f}" if "ratio" in c else f"{'-':>6s}")
        coupled = " ".join(f"{k.rsplit('_', 1)[0]}={v:+.2f}" for k, v in c["coupled"].items())
        lines.append(f"{c['name']:5s} {load:>14s} {c['model']:7.3f} {c['unit']:3s}{ref} {sd} {z}  {coupled}")
    lines.append("")
    names = list(LIGAMENT_NAMES)
    lines.append(f"{'case':5s} " + " ".join(f"{n:>8s}" for n in names)
                 + f" {'facet L':>16s} {'facet R':>16s} {'disc F [N]':>22s} {'disc M [Nm]':>22s}")
    for c in result["cases"]:
        e = c["elements"]
        ligs = " ".join(f"{e[n]['force_N']:7.1f}{'!' if e[n]['failed'] else 'N'}" for n in names)
        fac = " ".join(f"{e[s]['force_N']:6.1f}N {e[s]['state'][:9]:9s}" for s in ("facet_left", "facet_right"))
        d = e["disc"]
        lines.append(f"{c['name']:5s} {ligs} {fac} "
                     f"{d['Fx_N']:+7.1f}{d['Fy_N']:+7.1f}{d['Fz_N']:+7.1f}  "
                     f"{d['Mx_Nm']:+7.3f}{d['My_Nm']:+7.3f}{d['Mz_Nm']:+7.3f}")
    s = result["solver"]
    lines.append(f"solver: {s['iterations']} Newton iterations, max relative residual "
                 f"{s['max_relative_residual']:.1e}, {s['time_s'] * 1e3:.0f} ms")
    return "\n".join(lines)


def format_comparison(sets: dict[str, dict[str, dict[str, Any]]], variants: list[str]) -> str:
    """Parameter sets side by side: main motion, z (moment cases) or x ratio (force cases), and
    the larger facet force of the two sides with the preload / under the case load alone."""
    names = list(sets)
    lines = ["Parameter sets side by side (z: (model - mean) / SD; x: model / (load / Table 2.4 "
             "stiffness); facets: larger side [N] with the 49 N preload / the case load alone):"]
    head = f"{'case':5s}"
    for fm in variants:
        for n in names:
            head += f" {(n + ' ' + fm[:5]):>36s}"
    lines.append(head)
    first = sets[names[0]][variants[0]]["cases"]
    for i, c in enumerate(first):
        row = f"{c['name']:5s}"
        for fm in variants:
            for n in names:
                r = sets[n][fm]
                k = r["cases"][i]
                fit = f"z {k['z']:+5.2f}" if k["z"] is not None else f"x {k['ratio']:5.2f}"
                f_pre = max(r["cases"][i]["elements"][s]["force_N"] for s in ("facet_left", "facet_right"))
                f_alone = max(r["without_preload"][k["name"]]["facet_force_N"])
                row += f" {k['model']:7.3f}{k['unit'][:3]:>4s} {fit:8s} {f_pre:6.1f}/{f_alone:5.1f} N"
        lines.append(row)
    for fm in variants:
        for n in names:
            moments = [c for c in sets[n][fm]["cases"] if c["z"] is not None]
            inside = [c["name"] for c in moments if abs(c["z"]) <= 1.0]
            lines.append(f"{n} ({fm}): moment cases within 1 SD {len(inside)}/{len(moments)} ({', '.join(inside)})")
    return "\n".join(lines)


def plot(results: list[dict[str, Any]], path: str | Path) -> None:
    """Figure 2.17 style: load-rotation curves of LB, FLX, EXT, AR over the reference mean +- SD."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = ["LB", "FLX", "EXT", "AR"]
    fig, axes = plt.subplots(1, 4, figsize=(14, 3.6), sharey=True)
    for ax, name in zip(axes, names):
        for res, style in zip(results, ("-", "--", ":")):
            c = next((c for c in res["cases"] if c["name"] == name), None)
            if c is None:
                continue
            ax.plot(c["curve"]["motion"], c["curve"]["load"], style, label=f"model ({res['facets']})")
            if c["ref_mean"] is not None and style == "-":
                top = max(c["curve"]["load"])
                ax.errorbar([c["ref_mean"]], [top], xerr=[c["ref_sd"]], fmt="o", color="k",
                            capsize=4, label="Moroney mean +- SD")
        ax.set_title(name)
        ax.set_xlabel("rotation [deg]")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("moment [Nm]")
    axes[-1].legend(fontsize=8, loc="lower right")
    fig.suptitle("C5-C6 model vs Moroney et al. 1988 (49 N preload)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ------------------------------------------------------------ moment-rotation curves

# Directions of the moment-rotation curves: name -> (moment axis 0/1/2 = Mx/My/Mz
# in K6, rotation index in MOTIONS, names of the positive / negative direction;
# flexion is +My, item 5).
CURVE_AXES = {"flexion-extension": (1, 4, ("flexion", "extension")),
              "lateral bending": (0, 3, ("+Mx", "-Mx")),
              "axial rotation": (2, 5, ("+Mz", "-Mz"))}


def _viscous_step(segment: Segment, q_prev: np.ndarray, load, dt: float) -> np.ndarray:
    """One implicit-Euler step of the quasi-static viscoelastic segment (no inertia).

    Solves tau(q, v = (q - q_prev) / dt) + J^T w = 0 by damped Newton on the
    static tangent K plus C / dt, C = -dtau/dv of all dampers (disc,
    ligaments, facets) by differences in v at the step's first iterate (tau
    is linear in v between the clamps that keep a damper from making a
    ligament push or a facet pull).
    A step that does not converge is split in two half steps.
    """
    from spinehil.core.errors import SolverError
    from vertebra_model.statics import damped_newton, out_of_range

    C: list[np.ndarray] = []

    def residual(q):
        v = (q - q_prev) / dt
        ev = segment.evaluate(q, v, tangent=True, load=load)
        if not C:  # the damping matrix at the step's first iterate, kept for the step
            C.append(np.zeros((6, 6)))
            for j in range(6):
                dv = v.copy()
                dv[j] += 1e-6
                C[0][:, j] = -(segment.evaluate(q, dv, load=load).tau - ev.tau) / 1e-6
        return ev.tau, ev.stiffness + C[0] / dt, ev.force_scale, None

    res = damped_newton(residual, q_prev, tol=1e-9, max_iter=60, range_check=out_of_range)
    if res.converged:
        return res.q
    if dt < 1e-4:
        raise SolverError(f"moment-rotation cycle: step not converged (relative residual {res.relative:.1e}"
                          f"{', ' + res.why if res.why else ''}) for M={np.round(load.moment, 4).tolist()} Nm")
    raise _SplitStep()


class _SplitStep(Exception):
    """A viscous step that needs halving (internal to :func:`moment_rotation_curve`)."""


def _viscous_path(segment: Segment, q: np.ndarray, load_at, t0: float, t1: float) -> np.ndarray:
    """Implicit Euler from t0 to t1 (one step, halved recursively where Newton fails)."""
    try:
        return _viscous_step(segment, q, load_at(t1), t1 - t0)
    except _SplitStep:
        tm = 0.5 * (t0 + t1)
        return _viscous_path(segment, _viscous_path(segment, q, load_at, t0, tm), load_at, tm, t1)


def moment_rotation_curve(segment: Segment, axis: str, peak_Nm: float = 2.5, rate_Nm_s: float = 0.5,
                          cycles: int = 3, steps_per_ramp: int = 25,
                          preload: LoadCases | None = None) -> dict[str, Any]:
    """Cyclic moment-rotation curve of one direction, as spine testers run it.

    A triangular moment 0 -> +peak -> -peak -> ... -> 0 at ``rate_Nm_s``
    (default 0.5 Nm/s, peak 2.5 Nm: 20 s per cycle) about one K6 axis, on top
    of the Moroney preload; quasi-static (inertia neglected) with the
    model's rate terms (disc, ligament, facet dampers) by implicit Euler
    (:func:`_viscous_step`). Rotations [deg] from the preloaded equilibrium.
    Figures from the last cycle (Wilke et al. 1998 conventions):
    ROM+/- (rotation at +-peak), NZ (the distance between the zero-moment
    rotations of the two unloading branches), EZ+/- (ROM minus the
    zero-moment rotation of its unloading branch), stiffness in the NZ (slope
    of the loading branch through zero, +-0.25 Nm) and at the end of the EZ
    (slope over the last 20 % of the load), hysteresis (loop area, Nm deg).
    """
    protocol = preload or load_cases()
    m_axis, k, labels = CURVE_AXES[axis]
    pF, pM = protocol.preload_force, protocol.preload_moment
    pre = solve_equilibrium(segment, segment.load(pF, pM, protocol.point),
                            solve_equilibrium(segment, segment.load(np.zeros(3), np.zeros(3), protocol.point)).q)
    dt = peak_Nm / rate_Nm_s / steps_per_ramp
    # moment path: quarter ramps 0->+P, +P->0, 0->-P, -P->0 per cycle
    unit = np.concatenate([np.linspace(0, 1, steps_per_ramp + 1)[1:], np.linspace(1, 0, steps_per_ramp + 1)[1:],
                           -np.linspace(0, 1, steps_per_ramp + 1)[1:], -np.linspace(1, 0, steps_per_ramp + 1)[1:]])
    path = np.concatenate([[0.0], np.tile(unit, cycles)]) * peak_Nm
    q = pre.q.copy()
    d0 = segment.displacement(pre.q)
    rot = [0.0]
    def load_at(t):
        """The load at time t [s] (linear between the path's samples)."""
        M = pM.copy()
        M[m_axis] += np.interp(t, times, path)
        return segment.load(pF, M, protocol.point)

    times = np.arange(len(path)) * dt
    for i in range(1, len(path)):
        q = _viscous_path(segment, q, load_at, times[i - 1], times[i])
        rot.append(math.degrees(segment.displacement(q)[k] - d0[k]))
    rot = np.array(rot)
    n4 = 4 * steps_per_ramp
    last = slice(len(path) - n4 - 1, len(path))
    m_l, r_l = path[last], rot[last]

    def zero_crossing(i0, i1):
        """Rotation where the moment crosses zero in path[i0:i1] (linear interpolation)."""
        mm, rr = m_l[i0:i1], r_l[i0:i1]
        for j in range(len(mm) - 1):
            if mm[j] == 0.0:
                return float(rr[j])
            if mm[j] * mm[j + 1] < 0:
                return float(rr[j] + (rr[j + 1] - rr[j]) * (0 - mm[j]) / (mm[j + 1] - mm[j]))
        return float(rr[-1])

    s = steps_per_ramp
    rom_pos, rom_neg = float(r_l[s]), float(r_l[3 * s])
    zero_after_pos = zero_crossing(s, 2 * s + 1)      # unloading from +peak
    zero_after_neg = zero_crossing(3 * s, 4 * s + 1)  # unloading from -peak
    area = float(abs(np.sum(0.5 * (m_l[1:] + m_l[:-1]) * np.diff(r_l))))
    # loading branch through zero of the last cycle: -P -> 0 (end) and 0 -> +P of the repeat; use
    # the last ramp (-P -> 0) and the first ramp of the last cycle (0 -> +P)
    up = np.concatenate([r_l[3 * s:4 * s + 1], r_l[1:s + 1] - r_l[0] + r_l[4 * s]])
    mu = np.concatenate([m_l[3 * s:4 * s + 1], m_l[1:s + 1]])
    sel = np.abs(mu) <= 0.25 + 1e-12
    k_nz = float(np.polyfit(up[sel], mu[sel], 1)[0]) if sel.sum() >= 2 else float("nan")
    hi = mu >= 0.8 * peak_Nm - 1e-12
    k_ez = float(np.polyfit(up[hi], mu[hi], 1)[0]) if hi.sum() >= 2 else float("nan")
    return {
        "axis": axis, "positive": labels[0], "negative": labels[1],
        "peak_Nm": peak_Nm, "rate_Nm_s": rate_Nm_s, "cycles": cycles,
        "moment_Nm": path.tolist(), "rotation_deg": rot.tolist(),
        "rom_deg": {labels[0]: rom_pos, labels[1]: -rom_neg},
        "neutral_zone_deg": zero_after_pos - zero_after_neg,
        "elastic_zone_deg": {labels[0]: rom_pos - zero_after_pos, labels[1]: -(rom_neg - zero_after_neg)},
        "stiffness_Nm_per_deg": {"neutral_zone": k_nz, "elastic_zone_end": k_ez},
        "hysteresis_Nm_deg": area,
        "hysteresis_energy_mJ": area * math.pi / 180.0 * 1e3,
    }


def moment_rotation_curves(segment: Segment, **kw) -> dict[str, dict[str, Any]]:
    """:func:`moment_rotation_curve` for flexion-extension, lateral bending and axial rotation."""
    return {axis: moment_rotation_curve(segment, axis, **kw) for axis in CURVE_AXES}


def format_curves(curves: dict[str, dict[str, Any]]) -> str:
    """The curves' figures as a table (last cycle)."""
    c0 = next(iter(curves.values()))
    lines = [f"moment-rotation curves, 0 to +-{c0['peak_Nm']:.1f} Nm at {c0['rate_Nm_s']} Nm/s, "
             f"{c0['cycles']} cycles, figures of the last (quasi-static with the model's dampers):",
             "(ROM and EZ per side; NZ, the stiffnesses and the hysteresis are the whole loop's)",
             f"{'direction':30s} {'ROM [deg]':>10s} {'EZ [deg]':>9s} {'NZ [deg]':>9s} "
             f"{'k_NZ [Nm/deg]':>14s} {'k_EZ end':>9s} {'hysteresis [Nm deg]':>20s}"]
    for c in curves.values():
        for side in (c["positive"], c["negative"]):
            loop = (f" {c['neutral_zone_deg']:9.4f} {c['stiffness_Nm_per_deg']['neutral_zone']:14.3f} "
                    f"{c['stiffness_Nm_per_deg']['elastic_zone_end']:9.3f} {c['hysteresis_Nm_deg']:20.4f}"
                    if side == c["positive"] else "")
            lines.append(f"{c['axis'] + ', ' + side:30s} {c['rom_deg'][side]:10.3f} "
                         f"{c['elastic_zone_deg'][side]:9.3f}{loop}")
    return "\n".join(lines)


def plot_curves(curves_by_set: dict[str, dict[str, dict[str, Any]]], path: str | Path) -> None:
    """Moment-rotation loops of each direction, one line per parameter set."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes_names = list(CURVE_AXES)
    fig, axes = plt.subplots(1, len(axes_names), figsize=(13, 3.8))
    for ax, name in zip(axes, axes_names):
        for (label, curves), style in zip(curves_by_set.items(), ("-", "--", ":")):
            c = curves[name]
            ax.plot(c["rotation_deg"], c["moment_Nm"], style, lw=1, label=label)
        ax.set_title(f"{name} (positive: {curves[name]['positive']})")
        ax.set_xlabel("rotation [deg]")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("moment [Nm]")
    axes[-1].legend(fontsize=8, loc="lower right")
    fig.suptitle("C5-C6 model, cyclic moment-rotation curves (49 N preload)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
