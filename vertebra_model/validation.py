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
    return {
        "cases": cases,
        "facets": segment.facet_model,
        "parameters": segment.params.name,
        "preload": load_dict(protocol.preload_force, protocol.preload_moment),
        "unloaded_equilibrium": {"pose": pose_dict(segment.displacement(unloaded.q)),
                                 "elements": element_report(segment, unloaded)},
        "preloaded_equilibrium": {"pose": pose_dict(segment.displacement(preload.q))},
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
             f"{'case':5s} {'load':>14s} {'model':>8s} {'ref mean':>9s} {'ref SD':>7s} {'z':>6s}  "
             f"{'coupled motions (mm, deg)':48s}"]
    for c in result["cases"]:
        load = next(f"{k.split('_')[0]}={v:+.1f}{k.split('_')[1]}" for k, v in c["load"].items() if v)
        ref = f"{c['ref_mean']:9.3f}" if c["ref_mean"] is not None else f"{'-':>9s}"
        sd = f"{c['ref_sd']:7.2f}" if c["ref_sd"] is not None else f"{'-':>7s}"
        z = f"{c['z']:+6.2f}" if c["z"] is not None else (f"x{c['ratio']:5.2f}" if "ratio" in c else f"{'-':>6s}")
        coupled = " ".join(f"{k.rsplit('_', 1)[0]}={v:+.2f}" for k, v in c["coupled"].items())
        lines.append(f"{c['name']:5s} {load:>14s} {c['model']:7.3f}{c['unit'][:2]:2s}{ref} {sd} {z}  {coupled}")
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
