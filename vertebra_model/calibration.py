"""The biofidelic parameter set: the open points of thesis chapter 2 decided by rule or fitted.

The thesis set (``params/de_jager_1996.toml``) overlaps the facet plates at the
neutral pose and starts the ligaments pre-stretched (docs/vertebra_model.md,
item 9). The biofidelic set (``params/biofidelic.toml``, the default) keeps
every thesis table and decides the open points:

- **Facet gap (rule, not fitted).** The plate half-height at which the
  cylinders just touch at the neutral pose (zero gap, zero force):
  :func:`touching_half_height`.
- **Ligament reference lengths (fitted).** l0 = L_neutral / (1 + eps0): the
  strain eps0 each ligament has at the neutral pose, one value for the
  midline ligaments (ALL, PLL, FL, ISL) and one for the capsular ligaments.
- **Disc centre** stays at the thesis decision: o_x, tried as a third fitted
  value, is not identifiable from these data (:data:`CANDIDATES`).

The fit is least squares over the nine Moroney cases (:func:`fit_residuals`):
moment cases as z = (model - mean) / SD, force cases as
log(model / reference) / FORCE_SIGMA_LOG. :func:`identifiability` gives the
normalised sensitivities, the correlation matrix from (J^T J)^-1 and the
condition number; :func:`calibrate` runs it and :func:`write_parameter_set`
writes the set. :func:`sensitivity` is the one-at-a-time table of the open
points around a set (default: the default set).
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from spinehil.core.errors import SolverError
from spinehil.core.files import write_atomic
from spinehil.core.progress import bar
from vertebra_model import params_path
from vertebra_model.model import Segment
from vertebra_model.parameters import SIDES, THESIS_SET, SegmentParams, load_params
from vertebra_model.validation import load_cases, load_reference, validate

BIOFIDELIC_SET = "biofidelic"
BIOFIDELIC_FILE = params_path(BIOFIDELIC_SET)
MOMENT_CASES = ("LB", "FLX", "EXT", "AR")
FORCE_CASES = ("AS", "PS", "LS", "TNS", "CMP")
FIT_CASES = FORCE_CASES + MOMENT_CASES
# The force cases have no SD (load / Table 2.4 stiffness): their log ratio is
# weighted by the mean coefficient of variation of Moroney's moment cases,
# mean(SD / mean) over LB, FLX, EXT, AR = 0.46 (docs/vertebra_model.md).
FORCE_SIGMA_LOG = 0.46
LIGAMENT_GROUPS = {"midline": ("ALL", "PLL", "FL", "ISL"), "capsular": ("CL_left", "CL_right")}

# Fitted open points: name -> (bounds, start, finite-difference step), in
# the units of the name. Bounds argued in docs/vertebra_model.md.
FITTED = {
    "midline_neutral_strain": ((-0.15, 0.05), -0.05, 0.005),
    "capsular_neutral_strain": ((-0.15, 0.05), 0.0, 0.005),
}
# Candidates examined and not fitted (docs/vertebra_model.md): the disc centre
# o_x in [-2, 2] mm came out unidentifiable (standard error 6 mm against its
# 4 mm range, rms residual 0.696 at o_x = +0.36 mm against 0.70 at 0), so it
# stays at the thesis decision; :func:`calibrate` takes ``fitted`` to re-run that.
CANDIDATES = {"o_K5_x_mm": ((-2.0, 2.0), 0.0, 0.25)}


# ------------------------------------------------------------ open points

def neutral_ligament_lengths(p: SegmentParams) -> dict[str, float]:
    """Length [m] of every ligament at the neutral pose of Table 2.3 (insertions of Table 2.6)."""
    out = {}
    for g in p.ligaments:
        p_K6 = p.r_K6_K5 + p.R_K6_K5 @ g.p_K5
        out[g.name] = float(np.linalg.norm(p_K6 - g.p_K6))
    return out


def neutral_facet_depth(p: SegmentParams) -> float:
    """Deepest facet plate overlap [m] at the neutral pose (cylinder variant; <= 0: apart)."""
    seg = Segment(p, facets="cylinder")
    depths = [g.depth if g is not None else 0.0 for _, g, _ in seg.facet_contacts(seg.evaluate(np.zeros(6)))]
    return max(depths)


def facet_half_height_overrides(h_mm: float) -> dict[str, float]:
    """One facet plate half-height [mm] for all four facets (item 9)."""
    return {f"facets.{s}.{b}.half_height [mm]": h_mm for s in SIDES for b in ("C5", "C6")}


def facet_radius_scale_overrides(scale: float, base: SegmentParams | None = None) -> dict[str, float]:
    """All four cylinder radii scaled from a parameter set (default: the default set; item 2)."""
    base = base or load_params()
    return {f"facets.{s}.{b}.radius [mm]": base.facets[s][b].radius * 1e3 * scale
            for s in SIDES for b in ("C5", "C6")}


def touching_half_height(base: SegmentParams, tol_m: float = 1e-9) -> float:
    """Plate half-height [m] at which the facet cylinders just touch at the neutral pose.

    Both plates of a pair shrink by the same amount and are near parallel, so
    the overlap falls by twice that: h <- h - overlap / 2, iterated until the
    overlap is below ``tol_m`` (a last step past contact leaves a gap of that order).
    """
    h = base.facets["left"]["C5"].half_height
    for _ in range(20):
        depth = neutral_facet_depth(load_params(base.path, overrides=facet_half_height_overrides(h * 1e3)))
        if depth <= tol_m:
            return h
        h -= depth / 2.0
    raise RuntimeError(f"touching_half_height: overlap {depth:.3e} m left after 20 steps")


def open_point_overrides(values: dict[str, float], base: SegmentParams, half_height_m: float) -> dict[str, float]:
    """Overrides of the thesis set (file units) for fitted values and a plate half-height [m]."""
    L = neutral_ligament_lengths(base)
    out: dict[str, float] = facet_half_height_overrides(half_height_m * 1e3)
    for group, names in LIGAMENT_GROUPS.items():
        eps0 = values[f"{group}_neutral_strain"]
        for n in names:
            out[f"ligaments.{n}.l0 [mm]"] = L[n] * 1e3 / (1.0 + eps0)
    if "o_K5_x_mm" in values:
        out["disc_centre.o_K5_x [mm]"] = values["o_K5_x_mm"]
    return out


# ------------------------------------------------------------ fit

def fit_residuals(result: dict[str, Any], cases=FIT_CASES) -> np.ndarray:
    """Weighted residuals of a validation result: z for moment cases, log ratio / sigma for force cases."""
    by = {c["name"]: c for c in result["cases"]}
    out = []
    for n in cases:
        c = by[n]
        out.append(c["z"] if c["z"] is not None else math.log(c["ratio"]) / FORCE_SIGMA_LOG)
    return np.array(out)


def _evaluate(values: dict[str, float], base: SegmentParams, h: float, cases=FIT_CASES) -> np.ndarray:
    p = load_params(base.path, overrides=open_point_overrides(values, base, h))
    return fit_residuals(validate(Segment(p, facets="cylinder")), cases)


def jacobian(values: dict[str, float], base: SegmentParams, h: float, cases=FIT_CASES,
             fitted: dict = FITTED) -> np.ndarray:
    """Central-difference Jacobian of the weighted residuals [per unit of each fitted value]."""
    names = list(fitted)
    J = np.zeros((len(cases), len(names)))
    for j, n in enumerate(names):
        d = fitted[n][2]
        up, dn = dict(values), dict(values)
        up[n] += d
        dn[n] -= d
        J[:, j] = (_evaluate(up, base, h, cases) - _evaluate(dn, base, h, cases)) / (2 * d)
    return J


def identifiability(J: np.ndarray, residuals: np.ndarray, fitted: dict = FITTED) -> dict[str, Any]:
    """Identifiability of the fitted values from the Jacobian J of the weighted residuals.

    Normalised sensitivity: dr_i/dtheta_j x (bound range of theta_j), the
    change of a residual (in SDs) across the plausible range. Correlation:
    from (J^T J)^-1. Condition number: of J scaled by the bound ranges.
    Standard errors: sqrt(diag((J^T J)^-1) s^2), s^2 = |r|^2 / (m - n).
    """
    names = list(fitted)
    ranges = np.array([fitted[n][0][1] - fitted[n][0][0] for n in names])
    Js = J * ranges
    cov = np.linalg.pinv(J.T @ J)  # pinv: a parameter no datum moves gets zero variance, flagged below
    d = np.sqrt(np.maximum(np.diag(cov), 1e-300))
    m, n = J.shape
    s2 = float(residuals @ residuals) / max(m - n, 1)
    return {
        "parameters": names,
        "normalised_sensitivity": Js.tolist(),
        "correlation": (cov / np.outer(d, d)).tolist(),
        "condition_number": float(np.linalg.cond(Js)),
        "unidentified": [n for n, col in zip(names, Js.T) if not np.any(np.abs(col) > 1e-9)],
        "standard_error": (d * math.sqrt(s2)).tolist(),
        "data": m, "fitted": n,
    }


def calibrate(base_name: str = THESIS_SET, cases=FIT_CASES, fitted: dict = FITTED) -> dict[str, Any]:
    """Fit the open points ``fitted`` (default :data:`FITTED`) to ``cases`` (weighted least
    squares within the bounds) from the thesis set; the plate half-height by the touching rule."""
    from scipy.optimize import least_squares

    base = load_params(base_name)
    h = touching_half_height(base)
    names = list(fitted)
    lo = np.array([fitted[n][0][0] for n in names])
    hi = np.array([fitted[n][0][1] for n in names])
    x0 = np.array([fitted[n][1] for n in names])
    steps = np.array([fitted[n][2] for n in names])
    calls = [0]
    pb = bar(total=60, desc="calibrate: validation runs", unit="run")   # max_nfev (+ the Jacobian's)

    def fun(x):
        calls[0] += 1
        pb.update()
        try:
            return _evaluate(dict(zip(names, x)), base, h, cases)
        except SolverError:  # a trial the solver cannot carry: a large residual steers the fit away
            return np.full(len(cases), 10.0)

    fit = least_squares(fun, x0, bounds=(lo, hi), x_scale=hi - lo, diff_step=steps / (hi - lo) / 4,
                        max_nfev=60)
    pb.close()
    values = {n: float(round(v, 4)) for n, v in zip(names, fit.x)}
    r = _evaluate(values, base, h, cases)
    J = jacobian(values, base, h, cases, fitted)
    at_bound = [n for n, v, a, b in zip(names, fit.x, lo, hi) if min(v - a, b - v) < 1e-3 * (b - a)]
    return {"values": values, "half_height_mm": h * 1e3, "fitted_on": list(cases),
            "held_out": [c for c in FIT_CASES if c not in cases],
            "residuals": dict(zip(cases, r.tolist())), "rms_residual": float(np.sqrt(np.mean(r ** 2))),
            "evaluations": calls[0], "at_bound": at_bound, "identifiability": identifiability(J, r, fitted),
            "thesis_neutral_depth_mm": neutral_facet_depth(base) * 1e3}


def write_parameter_set(result: dict[str, Any], path: Path = BIOFIDELIC_FILE,
                        base_name: str = THESIS_SET) -> None:
    """Write the biofidelic set: the thesis file with the open points replaced, provenance on top."""
    base = load_params(base_name)
    text = Path(base.path).read_text()
    ov = open_point_overrides(result["values"], base, result["half_height_mm"] * 1e-3)
    L = neutral_ligament_lengths(base)
    section = None
    lines = []
    for line in text.splitlines():
        m = re.match(r"\[(.+)\]\s*$", line)
        if m:
            section = m.group(1)
        key = re.match(r'"([^"]+)"\s*=', line)
        if key is not None and f"{section}.{key.group(1)}" in ov:
            value = ov[f"{section}.{key.group(1)}"]
            line = f'"{key.group(1)}" = {value:.6f}'
            if key.group(1) == "l0 [mm]":
                name = section.split(".")[1]
                group = next(g for g, ns in LIGAMENT_GROUPS.items() if name in ns)
                eps0 = result['values'][group + '_neutral_strain']
                line += (f"   # FITTED: neutral length {L[name] * 1e3:.4f} mm / (1 {'-' if eps0 < 0 else '+'} "
                         f"{abs(eps0):.4f}); Table 2.6: "
                         f"{next(g.l0 for g in base.ligaments if g.name == name) * 1e3:.1f}")
            elif key.group(1) == "half_height [mm]":
                line += "   # RULE: plates touch at the neutral pose (zero gap)"
            elif key.group(1) == "o_K5_x [mm]":
                line += "   # FITTED (thesis decision: 0.0)"
        line = line.replace(f'name = "{base_name}"', f'name = "{BIOFIDELIC_SET}"')
        lines.append(line)
    ident = result["identifiability"]
    head = [
        "# Biofidelic C5-C6 parameter set: the thesis set (de_jager_1996.toml, Singh 2010",
        "# ch. 2 after de Jager 1996) with the points the thesis leaves open decided so that",
        "# the facets are force-free at neutral and the ligaments' reference lengths fit",
        "# Moroney et al. 1988. Written by `spinehil calibrate moroney`; argued in",
        "# docs/vertebra_model.md (section 'The biofidelic set'). Every table value is the",
        "# thesis's; only lines marked RULE or FITTED differ.",
        f"# Facet plates: thesis geometry overlaps {result['thesis_neutral_depth_mm']:.3f} mm at neutral;",
        f"#   half-height {result['half_height_mm']:.4f} mm makes the gap zero (RULE).",
        f"# Fitted: {', '.join(ident['parameters'])} = "
        + ", ".join(f"{result['values'][n]:+.4f}" for n in ident["parameters"]),
        f"#   on {len(result['fitted_on'])} data ({', '.join(result['fitted_on'])}); held out: "
        + (", ".join(result["held_out"]) or "none of the Moroney cases")
        + "; facet forces in flexion and compression alone, the hyperellipsoid variant.",
        f"#   rms weighted residual {result['rms_residual']:.3f}; at a bound: {', '.join(result['at_bound']) or 'none'};",
        f"#   condition number (range-scaled J) {ident['condition_number']:.1f}.",
        "",
    ]
    body = "\n".join(lines)
    body = body.replace(f'source = "{base.source}"',
                        f'source = "{base.source}; open points decided (biofidelic, docs/vertebra_model.md)"')
    write_atomic(path, lambda tmp: Path(tmp).write_text("\n".join(head) + body + "\n"))


# ------------------------------------------------------------ sensitivity

def sensitivity_variations(base: SegmentParams | None = None) -> list[tuple[str, str, dict[str, Any]]]:
    """(unknown, value label, overrides) for each open point at its plausible extremes around ``base``
    (default: the default set)."""
    base = base or load_params()
    L = neutral_ligament_lengths(base)
    h = base.facets["left"]["C5"].half_height * 1e3

    def strain(group, eps):
        return {f"ligaments.{n}.l0 [mm]": L[n] * 1e3 / (1 + eps) for n in LIGAMENT_GROUPS[group]}

    return [
        ("disc centre o_x", "-2 mm", {"disc_centre.o_K5_x [mm]": -2.0}),
        ("disc centre o_x", "+2 mm", {"disc_centre.o_K5_x [mm]": 2.0}),
        ("disc centre o_z", "-6.5 mm", {"disc_centre.o_K5_z [mm]": -6.5}),
        ("disc centre o_z", "-11 mm", {"disc_centre.o_K5_z [mm]": -11.0}),
        ("cylinder radii", "x 0.8", facet_radius_scale_overrides(0.8, base)),
        ("cylinder radii", "x 1.2", facet_radius_scale_overrides(1.2, base)),
        ("blending C", "20", {"facet_contact.blending_C": 20.0}),
        ("blending C", "200", {"facet_contact.blending_C": 200.0}),
        ("facet half-height", f"{h - 0.05:.2f} mm (-0.05 mm)", facet_half_height_overrides(h - 0.05)),
        ("facet half-height", f"{h + 0.05:.2f} mm (+0.05 mm)", facet_half_height_overrides(h + 0.05)),
        ("midline neutral strain", "-0.05", strain("midline", -0.05)),
        ("midline neutral strain", "+0.00", strain("midline", 0.0)),
        ("capsular neutral strain", "-0.10", strain("capsular", -0.10)),
        ("capsular neutral strain", "+0.00", strain("capsular", 0.0)),
        ("ligament damping", "strain rate", {"ligament_damping.convention": "strain_rate"}),
    ]


def sensitivity(facets: str = "cylinder", params: str | Path | None = None) -> dict[str, Any]:
    """How far each open point moves the validation results (model main motions) around a set."""
    name = params if params is not None else load_params().path

    def run(ov):
        res = validate(Segment(load_params(name, overrides=ov), facets=facets))
        return {c["name"]: c["model"] for c in res["cases"]}

    base = run({})
    variations = sensitivity_variations(load_params(name))
    rows = [{"unknown": u, "value": label, "results": run(ov)}
            for u, label, ov in bar(variations, total=len(variations), desc="sensitivity", unit="variation")]
    return {"facets": facets, "parameters": str(name), "baseline": base, "rows": rows,
            "units": {c.name: ("mm" if c.main in ("x", "y", "z") else "deg")
                      for c in load_cases().cases},
            "reference": {k: v.get("mean") for k, v in load_reference().items()}}


def sensitivity_markdown(s: dict[str, Any]) -> str:
    names = list(s["baseline"])
    head = "| unknown | value | " + " | ".join(f"{n} [{s['units'][n]}]" for n in names) + " |"
    sep = "|---|---|" + "---|" * len(names)
    lines = [head, sep, "| baseline | file values | "
             + " | ".join(f"{s['baseline'][n]:.3f}" for n in names) + " |"]
    for r in s["rows"]:
        cells = []
        for n in names:
            v, b = r["results"][n], s["baseline"][n]
            cells.append(f"{v:.3f} ({(v - b) / b * 100:+.0f} %)")
        lines.append(f"| {r['unknown']} | {r['value']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
