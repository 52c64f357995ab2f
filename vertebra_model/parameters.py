"""C5-C6 parameter sets: TOML files with units in the keys -> frozen SI dataclasses.

A parameter set is data (``vertebra_model/params/<name>.toml``); every number
there cites its thesis table. Loading validates against a schema: an unknown or
misspelled key, a missing or wrong unit, a non-finite number raise
:class:`~spinehil.core.errors.ParameterError` naming the key and the file.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from spinehil.core.errors import ParameterError
from spinehil.core.spatial import rot_x, rot_y
from vertebra_model import params_path
from spinehil.core.paramfile import read_tables

# The default set: the thesis tables with the open points decided (vertebra_model.calibration,
# docs/vertebra_model.md). THESIS_SET: the tables and decisions as the thesis prints them.
DEFAULT_SET = "biofidelic"
THESIS_SET = "de_jager_1996"
LIGAMENT_NAMES = ("ALL", "PLL", "FL", "ISL", "CL_left", "CL_right")
SIDES = ("left", "right")

# Schema (spinehil.core.paramfile): section -> key -> dimension. None: dimensionless
# number (no unit allowed); ("vec", dim): 3-vector; tuple of str: one of these
# strings; str: any string.
_LIGAMENT = {
    "eps_A_rel": None, "F_A_rel": None, "eps_B_rel": None, "F_B_rel": None,
    "eps_max": None, "F_max": "force", "p_K5": ("vec", "length"),
    "p_K6": ("vec", "length"), "l0": "length",
}
_FACET_BODY = {
    "centre": ("vec", "length"), "a": "length", "b": "length", "c": "length",
    "phi_x": "angle", "phi_y": "angle", "radius": "length", "half_height": "length",
}
_SCHEMA: dict[str, dict[str, Any]] = {
    "meta": {"name": str, "source": str},
    "frames": {"r_K6_K5_x": "length", "r_K6_K5_z": "length", "phi_y_K6_K5": "angle"},
    "disc_centre": {"o_K5_x": "length", "o_K5_z": "length"},
    "c5": {"mass": "mass", "I_xx": "inertia", "I_yy": "inertia", "I_zz": "inertia",
           "s_x": "length"},
    "disc": {
        "k_x_plus": "stiffness", "k_x_minus": "stiffness", "k_y": "stiffness",
        "k_z_plus": "stiffness", "k_z_minus": "stiffness",
        "k_phix": "rotational_stiffness", "k_phiy_plus": "rotational_stiffness",
        "k_phiy_minus": "rotational_stiffness", "k_phiz": "rotational_stiffness",
        "b_r": "damping", "b_phi": "rotational_damping",
    },
    "ligament_damping": {"b_l": "damping", "convention": ("elongation_rate", "strain_rate")},
    "ligament_curve": {"past_failure": ("plateau",), "toe_strain": None},
    "facet_contact": {"k_quadratic": "quadratic_stiffness", "u_transition": "length",
                      "k_linear": "stiffness", "b_f": "damping", "blending_C": None,
                      "hyperellipsoid_order": None},
}
_SCHEMA.update({f"ligaments.{n}": _LIGAMENT for n in LIGAMENT_NAMES})
_SCHEMA.update({f"facets.{s}.{b}": _FACET_BODY for s in SIDES for b in ("C5", "C6")})


@dataclass(frozen=True, eq=False)
class DiscParams:
    """Bilinear disc spring-dampers, thesis 2.2.1 equations and Table 2.4 (SI)."""

    k_x_plus: float
    k_x_minus: float
    k_y: float
    k_z_plus: float
    k_z_minus: float
    k_phix: float
    k_phiy_plus: float
    k_phiy_minus: float
    k_phiz: float
    b_r: float
    b_phi: float


@dataclass(frozen=True, eq=False)
class LigamentParams:
    """One ligament: Table 2.5 curve (absolute strains, forces in N), Table 2.6 points (m)."""

    name: str
    p_K5: np.ndarray
    p_K6: np.ndarray
    l0: float
    eps_A: float
    F_A: float
    eps_B: float
    F_B: float
    eps_max: float
    F_max: float


@dataclass(frozen=True, eq=False)
class FacetBody:
    """One articular facet, Table 2.7 (SI): centre in its vertebra frame, Bryant x-y-z."""

    centre: np.ndarray
    a: float
    b: float
    c: float
    phi_x: float
    phi_y: float
    radius: float
    half_height: float

    @property
    def rotation(self) -> np.ndarray:
        """Orientation of the facet frame in its vertebra frame, R = Rx(phi_x) Ry(phi_y)."""
        return rot_x(self.phi_x) @ rot_y(self.phi_y)


@dataclass(frozen=True, eq=False)
class FacetContactParams:
    """Contact law of eqs. 2.3/2.5 and blending constant C of eq. 2.6 (SI)."""

    k_quadratic: float
    u_transition: float
    k_linear: float
    b_f: float
    blending_C: float
    hyperellipsoid_order: float


@dataclass(frozen=True, eq=False)
class SegmentParams:
    """A complete C5-C6 parameter set in SI units."""

    name: str
    source: str
    r_K6_K5: np.ndarray          # origin of K5 in K6 at the neutral pose [m]
    phi_y_K6_K5: float           # neutral orientation of K5 about y of K6 [rad]
    o_K5: np.ndarray             # disc centre D in K5 [m]
    mass: float                  # C5 [kg]
    inertia_com: np.ndarray      # C5 inertia about its COG, K5 axes [kg m^2]
    com_K5: np.ndarray           # C5 COG in K5 [m]
    disc: DiscParams
    ligaments: tuple[LigamentParams, ...]
    b_l: float
    ligament_damping_convention: str
    past_failure: str
    toe_strain: float
    contact: FacetContactParams
    facets: dict[str, dict[str, FacetBody]] = field(default_factory=dict)
    path: str = ""

    @property
    def R_K6_K5(self) -> np.ndarray:
        """Neutral orientation of K5 in K6 (Table 2.3): Ry(phi_y)."""
        return rot_y(self.phi_y_K6_K5)


# ---------------------------------------------------------------- loading

def resolve_params(params: "SegmentParams | str | Path | None") -> "SegmentParams | None":
    """A parameter set given as a loaded set, a set name or a TOML path, loaded
    (:func:`load_params`); None stays None (the caller's default set)."""
    if params is None or isinstance(params, SegmentParams):
        return params
    return load_params(params)


def load_params(name_or_path: str | Path = DEFAULT_SET,
                overrides: Mapping[str, Any] | None = None) -> SegmentParams:
    """Load and validate a C5-C6 parameter set; return it in SI units.

    ``name_or_path``: a set name in ``vertebra_model/params`` or a TOML path.
    ``overrides``: ``{"disc_centre.o_K5_z [mm]": -7.0, ...}`` in file units.
    """
    path = Path(name_or_path)
    if not path.suffix:
        path = params_path(str(name_or_path))
    where = str(path)
    vals = read_tables(path, _SCHEMA, overrides)

    ligaments = []
    for n in LIGAMENT_NAMES:
        g = vals[f"ligaments.{n}"]
        lig = LigamentParams(
            name=n, p_K5=g["p_K5"], p_K6=g["p_K6"], l0=g["l0"],
            eps_A=g["eps_A_rel"] * g["eps_max"], F_A=g["F_A_rel"] * g["F_max"],
            eps_B=g["eps_B_rel"] * g["eps_max"], F_B=g["F_B_rel"] * g["F_max"],
            eps_max=g["eps_max"], F_max=g["F_max"],
        )
        if not (0.0 < lig.eps_A < lig.eps_B < lig.eps_max and 0.0 < lig.F_A < lig.F_B < lig.F_max):
            raise ParameterError(f"{where}: [ligaments.{n}] points A, B, C must increase in strain and force")
        if lig.l0 <= 0:
            raise ParameterError(f"{where}: [ligaments.{n}] l0 must be positive")
        ligaments.append(lig)
    if not 0.0 <= vals["ligament_curve"]["toe_strain"] < min(g.eps_A for g in ligaments):
        raise ParameterError(f"{where}: [ligament_curve] toe_strain must lie in [0, eps_A)")
    for section in ("disc", "c5"):
        for k, v in vals[section].items():
            if k != "s_x" and v <= 0:
                raise ParameterError(f"{where}: [{section}] {k} = {v!r} must be positive")
    fr, dc, c5 = vals["frames"], vals["disc_centre"], vals["c5"]
    return SegmentParams(
        name=vals["meta"]["name"], source=vals["meta"]["source"],
        r_K6_K5=np.array([fr["r_K6_K5_x"], 0.0, fr["r_K6_K5_z"]]),
        phi_y_K6_K5=fr["phi_y_K6_K5"],
        o_K5=np.array([dc["o_K5_x"], 0.0, dc["o_K5_z"]]),
        mass=c5["mass"], inertia_com=np.diag([c5["I_xx"], c5["I_yy"], c5["I_zz"]]),
        com_K5=np.array([c5["s_x"], 0.0, 0.0]),
        disc=DiscParams(**vals["disc"]),
        ligaments=tuple(ligaments),
        b_l=vals["ligament_damping"]["b_l"],
        ligament_damping_convention=vals["ligament_damping"]["convention"],
        past_failure=vals["ligament_curve"]["past_failure"],
        toe_strain=vals["ligament_curve"]["toe_strain"],
        contact=FacetContactParams(**vals["facet_contact"]),
        facets={s: {b: FacetBody(**vals[f"facets.{s}.{b}"]) for b in ("C5", "C6")} for s in SIDES},
        path=where,
    )


def with_facet_gap(params: SegmentParams, gap_m: float) -> SegmentParams:
    """``params`` with every facet joint's gap widened by ``gap_m`` [m] (negative: closed): each
    plate gap_m / 2 thinner (the cylinders' half-height, the hyperellipsoids' c; Table 2.7), so
    a rim-on-face contact's depth (eq. 2.4) falls by gap_m (1 + cos alpha) / 2, alpha the
    plates' angle. The residual analysis's facet-gap
    term (:mod:`spinehil.residual.space`) and its parameter-file export change the set so."""
    gap_m = float(gap_m)
    if not math.isfinite(gap_m):
        raise ParameterError(f"facet gap {gap_m!r} m: expected a finite number")
    facets = {s: {b: dataclasses.replace(fb, half_height=fb.half_height - 0.5 * gap_m, c=fb.c - 0.5 * gap_m)
                  for b, fb in bodies.items()} for s, bodies in params.facets.items()}
    for s, bodies in facets.items():
        for b, fb in bodies.items():
            if fb.half_height <= 0.0 or fb.c <= 0.0:
                raise ParameterError(f"facet gap {gap_m * 1e3:+.3g} mm leaves the {s} {b} facet no thickness")
    return dataclasses.replace(params, facets=facets)
