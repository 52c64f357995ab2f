"""Hexaspine platform geometry: parameter file -> frozen SI dataclass (thesis 3.3-3.5, 5.1).

Frames (thesis 5.1): K0 base (origin at the centre of the base joint circle,
z up), KP platform (origin at the centre of the platform joint circle, in its
plane), KEE the tool-centre point h_EE above KP with the orientation of KP.
Legs are numbered 0..5; leg i joins the base joint A_i to the platform joint
B_i, k = i // 2, s = +1 (i even) or -1 (i odd):
theta_A,i = 120 deg k + s alpha_A, theta_B,i = 120 deg k + s alpha_B
(SSM layout, Fig. 3.21). alpha_A = alpha_B makes base and platform similar
hexagons joined vertex to vertex: architecturally singular (3.4).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from platform_ctrl import params_path
from spinehil.core.errors import ParameterError
from spinehil.core.paramfile import read_tables

DEFAULT_SET = "hexaspine_2010"
GRAVITY = 9.81                  # [m/s^2] standard gravity, along -z of K0
WRENCH_KEYS = ("Fx", "Fy", "Fz", "Mx", "My", "Mz")
POSE_KEYS = ("x", "y", "z", "phix", "phiy", "phiz")

_SCHEMA: dict[str, dict[str, Any]] = {
    "meta": {"name": str, "source": str, "layout": str},
    "layouts.*": {"alpha_A": "angle", "alpha_B": "angle"},
    "geometry": {"r_A": "length", "r_B": "length", "h_EE": "length", "rho_min": "length",
                 "rho_max": "length", "joint_limit": "angle"},
    "actuator": {"spring_slope": "stiffness", "spring_offset": "force",
                 "pull_a": "quadratic_stiffness", "pull_b": "stiffness", "pull_c": "force",
                 "leg_stiffness": "stiffness", "load_cell_max": "force"},
    "platform_body": {"mass": "mass", "I_xx": "inertia", "I_yy": "inertia", "I_zz": "inertia",
                      "com_z": "length"},
    "target_workspace": {"x": "length", "y": "length", "z": "length",
                         "phix": "angle", "phiy": "angle", "phiz": "angle"},
    "target_wrench": {"Fx": "force", "Fy": "force", "Fz": "force",
                      "Mx": "moment", "My": "moment", "Mz": "moment"},
    "thesis_table_3_6": {"Fx": ("vec", "force", 2), "Fy": ("vec", "force", 2),
                         "Fz": ("vec", "force", 2), "Mx": ("vec", "moment", 2),
                         "My": ("vec", "moment", 2), "Mz": ("vec", "moment", 2)},
}


@dataclass(frozen=True, eq=False)
class PlatformGeometry:
    """The platform in SI units. a: base joints in K0 (6, 3); b: platform joints in KP."""

    name: str
    layout: str
    alpha_A: float
    alpha_B: float
    r_A: float
    r_B: float
    h_EE: float
    rho_min: float
    rho_max: float
    joint_limit: float
    a: np.ndarray
    b: np.ndarray
    z_P0: float                 # neutral height of KP above K0: mid-stroke legs [m]
    u0: np.ndarray              # neutral unit leg vectors A_i -> B_i (6, 3), K0 = KP axes
    actuator: np.ndarray        # spring_slope, spring_offset, pull_a, pull_b, pull_c
    leg_stiffness: float
    load_cell_max: float
    mass: float
    inertia: np.ndarray         # about the COM, KP axes
    com_P: np.ndarray
    target_pose: np.ndarray     # half-widths of the Table 3.1 box about the neutral TCP
    target_wrench: np.ndarray   # half-widths of the Table 3.1 wrench box
    thesis_table_3_6: np.ndarray  # (6, 2) min, max
    layouts: dict

    @property
    def rho_mid(self) -> float:
        return 0.5 * (self.rho_min + self.rho_max)

    @property
    def p_EE0(self) -> np.ndarray:
        """Neutral TCP position in K0 [m]."""
        return np.array([0.0, 0.0, self.z_P0 + self.h_EE])

    @property
    def inertia_diag(self) -> np.ndarray:
        """The platform's principal moments of inertia about its COM [kg m^2] (I_xx, I_yy,
        I_zz of the parameter file, KP axes)."""
        return np.diag(self.inertia).copy()

    @property
    def mass_diag(self) -> np.ndarray:
        """The platform's mass and inertia on the six pose coordinates [kg x3, kg m^2 x3]
        (m, m, m, I_xx, I_yy, I_zz): the scale of a damper's critical value."""
        return np.concatenate([np.full(3, self.mass), self.inertia_diag])

    def weight_wrench(self, R: np.ndarray, p: np.ndarray | None = None) -> np.ndarray:
        """The wrench the legs add to carry the platform's weight [N, Nm]: at the TCP, K0 axes.

        F = (0, 0, m g) and M = r x F with r = R (com_P - h_EE e_z) the arm
        from the TCP to the centre of mass (thesis 3.3: the TCP wrench is J^-T Q
        minus this). ``R``: the platform's orientation in K0; ``p``: the TCP
        position [m], which does not change the wrench about the TCP (accepted so
        that a pose (R, p) can be passed as it is).
        """
        r = np.asarray(R, float) @ (self.com_P - np.array([0.0, 0.0, self.h_EE]))
        W = self.mass * GRAVITY
        return np.array([0.0, 0.0, W, r[1] * W, -r[0] * W, 0.0])

    def with_layout(self, layout: str) -> "PlatformGeometry":
        """The same platform with another offset-angle layout of the parameter file."""
        if layout not in self.layouts:
            raise ParameterError(f"layout {layout!r}: expected one of {', '.join(self.layouts)}")
        aA, aB = self.layouts[layout]
        return build(self, layout, aA, aB)

    def with_angles(self, alpha_A: float, alpha_B: float) -> "PlatformGeometry":
        """The same platform with offset angles [rad] (for the manipulability map)."""
        return build(self, f"alpha_A={math.degrees(alpha_A):.1f},alpha_B={math.degrees(alpha_B):.1f}",
                     alpha_A, alpha_B)


def joint_circle(radius: float, alpha: float) -> np.ndarray:
    """The six joint centres of one circle (SSM layout), (6, 3) [m]."""
    ang = [2.0 * math.pi / 3.0 * (i // 2) + (alpha if i % 2 == 0 else -alpha) for i in range(6)]
    return np.array([[radius * math.cos(t), radius * math.sin(t), 0.0] for t in ang])


def build(g: "PlatformGeometry", layout: str, alpha_A: float, alpha_B: float) -> "PlatformGeometry":
    a = joint_circle(g.r_A, alpha_A)
    b = joint_circle(g.r_B, alpha_B)
    d2 = float(np.sum((b[0] - a[0])[:2] ** 2))  # the same for all six legs
    if g.rho_mid ** 2 <= d2:
        raise ParameterError(f"layout {layout}: mid-stroke legs ({g.rho_mid * 1e3:.1f} mm) cannot "
                             f"reach the horizontal joint distance {math.sqrt(d2) * 1e3:.1f} mm")
    z_P0 = math.sqrt(g.rho_mid ** 2 - d2)
    u0 = (b + [0.0, 0.0, z_P0] - a) / g.rho_mid
    return PlatformGeometry(**{**g.__dict__, "layout": layout, "alpha_A": alpha_A,
                               "alpha_B": alpha_B, "a": a, "b": b, "z_P0": z_P0, "u0": u0})


def load_platform(name_or_path: str | Path = DEFAULT_SET, layout: str | None = None,
                  overrides: Mapping[str, Any] | None = None) -> PlatformGeometry:
    """Load the platform parameter file (default ``hexaspine_2010``); SI units.

    ``layout``: "text_3_4" or "table_3_5" (open point 4, docs/open_points.md), default the
    file's ``meta.layout``.
    """
    path = Path(name_or_path)
    if not path.suffix:
        path = params_path(str(name_or_path))
    v = read_tables(path, _SCHEMA, overrides)
    layouts = {sec.split(".", 1)[1]: (t["alpha_A"], t["alpha_B"])
               for sec, t in v.items() if sec.startswith("layouts.")}
    chosen = layout or v["meta"]["layout"]
    if chosen not in layouts:
        raise ParameterError(f"{path}: layout {chosen!r} not in [layouts.*] ({', '.join(layouts)})")
    g, act, body = v["geometry"], v["actuator"], v["platform_body"]
    if not g["rho_min"] < g["rho_max"]:
        raise ParameterError(f"{path}: [geometry] rho_min must be below rho_max")
    base = PlatformGeometry(
        name=v["meta"]["name"], layout="", alpha_A=0.0, alpha_B=0.0,
        r_A=g["r_A"], r_B=g["r_B"], h_EE=g["h_EE"], rho_min=g["rho_min"], rho_max=g["rho_max"],
        joint_limit=g["joint_limit"], a=np.zeros((6, 3)), b=np.zeros((6, 3)), z_P0=0.0,
        u0=np.zeros((6, 3)),
        actuator=np.array([act["spring_slope"], act["spring_offset"], act["pull_a"],
                           act["pull_b"], act["pull_c"]]),
        leg_stiffness=act["leg_stiffness"], load_cell_max=act["load_cell_max"],
        mass=body["mass"], inertia=np.diag([body["I_xx"], body["I_yy"], body["I_zz"]]),
        com_P=np.array([0.0, 0.0, body["com_z"]]),
        target_pose=np.array([v["target_workspace"][k] for k in POSE_KEYS]),
        target_wrench=np.array([v["target_wrench"][k] for k in WRENCH_KEYS]),
        thesis_table_3_6=np.array([v["thesis_table_3_6"][k] for k in WRENCH_KEYS]),
        layouts=layouts,
    )
    return build(base, chosen, *layouts[chosen])
