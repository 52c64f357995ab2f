"""Calibration of what the thesis leaves open, and the sensitivity to it.

Only ARCHITECTURE.md items 1-3 and 9 may be calibrated, within physically
plausible ranges. To keep the judging data apart from the tuning data, the
calibration fits the *force* cases (AS, PS, LS, TNS, CMP against the
whole-segment stiffnesses of thesis Table 2.4) and the validation judges the
*moment* cases (LB, FLX, EXT, AR against Moroney's means and SDs).
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from vertebra_model.model import Segment
from vertebra_model import params_path
from vertebra_model.parameters import SIDES, load_params
from vertebra_model.validation import load_cases, load_reference, validate

CALIBRATION_FILE = params_path("calibration_moroney_forces")
TUNED_ON = ("AS", "PS", "LS", "TNS", "CMP")
JUDGED_ON = ("LB", "FLX", "EXT", "AR")


def facet_half_height_overrides(h_mm: float) -> dict[str, float]:
    """One facet plate half-height [mm] for all four facets (item 9)."""
    return {f"facets.{s}.{b}.half_height [mm]": h_mm for s in SIDES for b in ("C5", "C6")}


def facet_radius_scale_overrides(scale: float) -> dict[str, float]:
    """All four cylinder radii scaled from the parameter file (item 2)."""
    base = load_params()
    return {f"facets.{s}.{b}.radius [mm]": base.facets[s][b].radius * 1e3 * scale
            for s in SIDES for b in ("C5", "C6")}


# The calibrated unknowns: name -> (bounds, overrides builder). Bounds are
# the physically plausible ranges argued in docs/vertebra_model.md.
UNKNOWNS = {
    "o_K5_x_mm": ((-2.0, 2.0), lambda v: {"disc_centre.o_K5_x [mm]": v}),
    "o_K5_z_mm": ((-11.0, -6.5), lambda v: {"disc_centre.o_K5_z [mm]": v}),
    "facet_half_height_mm": ((0.7, 1.0), facet_half_height_overrides),
    "facet_radius_scale": ((0.8, 1.2), facet_radius_scale_overrides),
    "blending_C": ((20.0, 200.0), lambda v: {"facet_contact.blending_C": v}),
}


def overrides_from(values: dict[str, float]) -> dict[str, float]:
    out: dict[str, float] = {}
    for name, v in values.items():
        out.update(UNKNOWNS[name][1](v))
    return out


def load_calibration(path: Path = CALIBRATION_FILE) -> dict[str, Any]:
    """The stored calibration: {"values": {...}, "overrides": {...}, meta...}."""
    tree = tomllib.loads(path.read_text())
    values = {k: float(v) for k, v in tree["values"].items()}
    for k, v in values.items():
        if k not in UNKNOWNS:
            raise KeyError(f"{path}: unknown calibrated value {k!r}")
    return {"values": values, "overrides": overrides_from(values), "meta": tree.get("meta", {})}


def calibrated_params(path: Path = CALIBRATION_FILE):
    return load_params(overrides=load_calibration(path)["overrides"])


def _force_case_errors(values: dict[str, float]) -> np.ndarray:
    protocol = load_cases()
    protocol.cases = [c for c in protocol.cases if c.name in TUNED_ON]
    res = validate(Segment(load_params(overrides=overrides_from(values))), protocol)
    return np.array([math.log(c["model"] / c["ref_mean"]) for c in res["cases"]])


def calibrate() -> dict[str, Any]:
    """Least squares of log(model / reference) over the force cases, within the bounds."""
    from scipy.optimize import least_squares

    names = list(UNKNOWNS)
    lo = np.array([UNKNOWNS[n][0][0] for n in names])
    hi = np.array([UNKNOWNS[n][0][1] for n in names])
    x0 = np.array([0.0, -8.7, 1.0, 1.0, 60.0])
    x0 = np.clip(x0, lo, hi)
    fit = least_squares(lambda x: _force_case_errors(dict(zip(names, x))), x0, x_scale=hi - lo,
                        bounds=(lo, hi), diff_step=1e-2, max_nfev=80)
    values = {n: float(round(v, 3)) for n, v in zip(names, fit.x)}
    err0 = _force_case_errors(dict(zip(names, x0)))
    err1 = _force_case_errors(values)
    return {"values": values, "rms_log_error_before": float(np.sqrt(np.mean(err0 ** 2))),
            "rms_log_error_after": float(np.sqrt(np.mean(err1 ** 2))), "evaluations": int(fit.nfev)}


def write_calibration(result: dict[str, Any], path: Path = CALIBRATION_FILE) -> None:
    lines = [
        "# Calibration of the open points (ARCHITECTURE.md items 1, 2 and 9) written by",
        "# `spinehil calibrate moroney`. Tuned on the force cases only (whole-segment",
        "# stiffnesses, thesis Table 2.4); the moment cases judge the model.",
        "[meta]",
        f"tuned_on = {list(TUNED_ON)}",
        f"judged_on = {list(JUDGED_ON)}",
        f"rms_log_error_before = {result['rms_log_error_before']:.4f}",
        f"rms_log_error_after = {result['rms_log_error_after']:.4f}",
        "",
        "[values]",
    ]
    for name, (bounds, _) in UNKNOWNS.items():
        lines.append(f"{name} = {result['values'][name]}   # bounds {bounds}")
    path.write_text("\n".join(lines) + "\n")


# ------------------------------------------------------------ sensitivity

def sensitivity_variations() -> list[tuple[str, str, dict[str, Any]]]:
    """(unknown, value label, overrides) for each unknown at its plausible extremes."""
    return [
        ("disc centre o_x", "-2 mm", {"disc_centre.o_K5_x [mm]": -2.0}),
        ("disc centre o_x", "+2 mm", {"disc_centre.o_K5_x [mm]": 2.0}),
        ("disc centre o_z", "-6.5 mm", {"disc_centre.o_K5_z [mm]": -6.5}),
        ("disc centre o_z", "-11 mm", {"disc_centre.o_K5_z [mm]": -11.0}),
        ("cylinder radii", "x 0.8", facet_radius_scale_overrides(0.8)),
        ("cylinder radii", "x 1.2", facet_radius_scale_overrides(1.2)),
        ("blending C", "20", {"facet_contact.blending_C": 20.0}),
        ("blending C", "200", {"facet_contact.blending_C": 200.0}),
        ("facet half-height", "0.8 mm", facet_half_height_overrides(0.8)),
        ("ligament damping", "strain rate", {"ligament_damping.convention": "strain_rate"}),
    ]


def sensitivity(facets: str = "cylinder") -> dict[str, Any]:
    """How far each unknown moves the validation results (model main motions)."""
    def run(ov):
        res = validate(Segment(load_params(overrides=ov), facets=facets))
        return {c["name"]: c["model"] for c in res["cases"]}

    base = run({})
    rows = [{"unknown": u, "value": label, "results": run(ov)}
            for u, label, ov in sensitivity_variations()]
    return {"facets": facets, "baseline": base, "rows": rows,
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
