"""The controller's model of one actuator: what identification (thesis 4.3) delivers.

:class:`ActuatorModel` holds, in SI units:

* the force polynomial Q = g(s, p) of eq. 4.28 (:class:`ForcePolynomial`);
* dV/ds as a polynomial in s (4.3.2, 7th order) and V(s), its integral with
  the volume at s = 0;
* the exponential step-response parameters per valve voltage (4.3.3):
  k1, k2, k3 for pressure increases (eq. 4.31) and l1, l2, l3 for decreases
  (eq. 4.33), as lookup tables over u with linear interpolation.

From them the controller's relations: the inverse force characteristic
p^T = g_s^-1(F^T) (eq. 4.38), the fixed-stroke pressure rate f~1(u, p) of eqs.
4.17/4.20, its inverse in u (eq. 4.36), and f2 (eq. 4.21).

Parameter files are TOML with units in the keys (``save``/``load``), one per
actuator, written by ``spinehil identify``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numba import njit

from platform_ctrl import IDENTIFIED_DIR
from spinehil.core.errors import ParameterError
from spinehil.core.files import write_text
from spinehil.core.units import UNITS, split_key, to_si

GAMMA = 1.26
S_SCALE_M = 0.02      # the polynomials use s / 20 mm and p / 5 bar (conditioning)
P_SCALE_PA = 5e5


# ------------------------------------------------------------------ compiled relations
# (one home: the methods below and the improved controller's step call these)

FILL, VENT, EITHER = 1, -1, 0     # valve_rate's branch: eq. 4.17, eq. 4.20, the one the valve follows


@njit(cache=True)
def valve_rate(k1, k2, k3, l2, l3, p, branch=EITHER, fill_gain=1.0):
    """The fixed-stroke pressure rate f~1 [Pa/s] of eqs. 4.17/4.20 at pressure p [Pa].

    k1 [Pa], k2 [1/s], k3 [Pa]: the increase family (eq. 4.31) and l2 [1/s],
    l3 [Pa] the decrease family (eq. 4.33) at the valve's voltage. ``branch``
    FILL: eq. 4.17, k2 (k1 + k3 - p); VENT: eq. 4.20, l2 (l3 - p); EITHER:
    the one the valve follows, eq. 4.17 while its rate is positive, else eq.
    4.20. ``fill_gain`` scales a positive rate (air from the supply: a supply
    pressure other than the identification's); 1 leaves the law as identified.
    """
    if branch == FILL:
        r = k2 * (k1 + k3 - p)
    elif branch == VENT:
        r = l2 * (l3 - p)
    else:
        r = k2 * (k1 + k3 - p)
        if not r > 0.0:
            r = l2 * (l3 - p)
    return r * fill_gain if r > 0.0 else r


@njit(cache=True)
def grid_cell(Qg, npp, s0, ds, p0, dp, s, p):
    """Bilinear g(s, p) [N] and dg/dp [N/Pa] (at most -1e-9) on the grid Qg
    (rows: strokes from s0 by ds; the first npp columns: pressures from p0 by dp)."""
    ns = Qg.shape[0]
    x = min(max((s - s0) / ds, 0.0), ns - 1.000001)
    y = min(max((p - p0) / dp, 0.0), npp - 1.000001)
    i, j = int(x), int(y)
    wx, wy = x - i, y - j
    a = Qg[i, j] + wx * (Qg[i + 1, j] - Qg[i, j])
    b = Qg[i, j + 1] + wx * (Qg[i + 1, j + 1] - Qg[i, j + 1])
    d = (b - a) / dp
    return a + wy * (b - a), (d if d < -1e-9 else -1e-9)


@njit(cache=True)
def pressure_for_force_k(Qg, npp, s0, ds, p0, dp, lo, hi, s, F):
    """Eq. 4.38 on the grid: the pressure [Pa] in [lo, hi] where g(s, p) = F."""
    g_lo = grid_cell(Qg, npp, s0, ds, p0, dp, s, lo)[0]
    g_hi = grid_cell(Qg, npp, s0, ds, p0, dp, s, hi)[0]
    if F >= g_lo:
        return lo
    if F <= g_hi:
        return hi
    p = lo + (F - g_lo) / (g_hi - g_lo) * (hi - lo)
    for _ in range(30):
        g, d = grid_cell(Qg, npp, s0, ds, p0, dp, s, p)
        step = (F - g) / d
        p = min(hi, max(lo, p + step))
        if abs(step) < 0.1:          # 1 mPa
            break
    return p


@njit(cache=True)
def inverse_f1_k(ug, k, l, pdot, p):
    """Eq. 4.36 on the step tables: the voltage [V] whose rate (eq. 4.17 if pdot >= 0,
    else 4.20) reaches pdot [Pa/s] first; saturates at the table's ends."""
    n = len(ug)
    r = np.empty(n)
    branch = FILL if pdot >= 0.0 else VENT
    for j in range(n):
        r[j] = valve_rate(k[0, j], k[1, j], k[2, j], l[1, j], l[2, j], p, branch, 1.0)
    if pdot <= r[0]:
        return ug[0]
    if pdot >= r[n - 1]:
        return ug[n - 1]
    best = r[0]
    for j in range(1, n):
        best = max(best, r[j])
        if best >= pdot:
            r0, r1 = r[j - 1], r[j]
            w = 0.0 if r1 == r0 else (pdot - r0) / (r1 - r0)
            return ug[j - 1] + w * (ug[j] - ug[j - 1])
    return ug[n - 1]


@njit(cache=True)
def predict_pressure_k(ug, k, l, dvds_rev, vint_rev, V0, u, s, p0, dt, f1_gain, n_sub):
    """Eq. 4.21 integrated: p[k+1] = p[k] + dt (f~1(u[k], p) + f2(s, p) ds/dt) [Pa], explicit
    Euler in ``n_sub`` substeps per sample of dt [s], s [m] linear within a sample;
    f~1 of eqs. 4.17/4.20 on the step tables (:func:`valve_rate`; a rising rate scaled by f1_gain[k]),
    f2 = gamma p / V(s) dV/ds. Returns p at every sample (p[0] = p0)."""
    n = len(u)
    out = np.empty(n)
    p = p0
    h = dt / n_sub
    m = len(ug)
    for i in range(n):
        out[i] = p
        if i == n - 1:
            break
        ui = min(max(u[i], ug[0]), ug[m - 1])
        j = 0
        while j < m - 2 and ug[j + 1] < ui:
            j += 1
        w = (ui - ug[j]) / (ug[j + 1] - ug[j])
        k1 = k[0, j] + w * (k[0, j + 1] - k[0, j])
        k2 = k[1, j] + w * (k[1, j + 1] - k[1, j])
        k3 = k[2, j] + w * (k[2, j + 1] - k[2, j])
        l2 = l[1, j] + w * (l[1, j + 1] - l[1, j])
        l3 = l[2, j] + w * (l[2, j + 1] - l[2, j])
        sdot = (s[i + 1] - s[i]) / dt
        for q in range(n_sub):
            sq = s[i] + (q + 0.5) / n_sub * (s[i + 1] - s[i])
            x = sq / S_SCALE_M
            d = 0.0
            for c in dvds_rev:
                d = d * x + c
            v = 0.0
            for c in vint_rev:
                v = v * x + c
            f1 = valve_rate(k1, k2, k3, l2, l3, p, EITHER, f1_gain[i])
            p = p + h * (f1 + GAMMA * p / (V0 + v) * d * sdot)
    return out


def _design(s, p, exps):
    S, P = np.asarray(s, float) / S_SCALE_M, np.asarray(p, float) / P_SCALE_PA
    return np.stack([S ** i * P ** j for i, j in exps], axis=-1)


@dataclass
class ForcePolynomial:
    """Q(s, p) = sum a_ij (s/S)^i (p/P)^j over i + j <= degree (eq. 4.28, scaled variables)."""

    degree: int
    exponents: list[tuple[int, int]]
    coefficients: np.ndarray      # [N]
    max_error_N: float = float("nan")
    rms_error_N: float = float("nan")
    max_error_percent: float = float("nan")   # of the largest |Q| measured (as Figure 4.11)

    def __call__(self, s, p) -> np.ndarray:
        """Actuator force [N] at stroke s [m] and relative pressure p [Pa]."""
        return _design(s, p, self.exponents) @ self.coefficients

    def dQ_dp(self, s, p) -> np.ndarray:
        """dQ/dp [N/Pa] (negative: pressure pulls)."""
        S, P = np.asarray(s, float) / S_SCALE_M, np.asarray(p, float) / P_SCALE_PA
        cols = [j * S ** i * P ** (j - 1) / P_SCALE_PA if j > 0 else 0.0 * S for i, j in self.exponents]
        return np.stack(cols, axis=-1) @ self.coefficients


@dataclass
class ActuatorModel:
    """One actuator's identified model (see the module docstring). SI units."""

    name: str
    force: ForcePolynomial
    dVds_coef: np.ndarray           # dV/ds = sum c_k (s/S)^k [m^2]
    V0: float                       # V(s = 0) [m^3]
    u_grid: np.ndarray              # valve voltages of the step tables [V]
    k: np.ndarray                   # (3, n_u): k1 [Pa], k2 [1/s], k3 [Pa] (eq. 4.31)
    l: np.ndarray                   # (3, n_u): l1 [Pa], l2 [1/s], l3 [Pa] (eq. 4.33)
    p_range: tuple[float, float] = (0.0, 6e5)   # where g is trusted [Pa]
    fit_report: dict = field(default_factory=dict)
    # (s [m], increasing; p_offs [Pa]): the lowest measured pressure on the
    # unbuckled branch per stroke (4.3.1); below it g is extrapolated. None: p_range only.
    p_min_table: tuple[np.ndarray, np.ndarray] | None = None
    # the force's hysteresis identified (``[force_hysteresis]``, spinehil identify --hysteresis)
    # or added by the residual analysis (``[[augment]]`` effect "hysteresis" on the force
    # channel): ((input "stroke" [m] | "pressure" [Pa], Dahl width, amplitude [N]), ...),
    # Q = g(s, p) + amplitude z with dz/dx = (1 - z sgn dx) / width (spinehil residual); () none
    force_hysteresis: tuple = ()
    _grid: tuple | None = field(default=None, repr=False, compare=False)
    _vcache: tuple | None = field(default=None, repr=False, compare=False)

    # ------------------------------------------------------------ volume (4.3.2)
    def dVds(self, s) -> np.ndarray:
        """dV/ds [m^2] (< 0, eq. 4.25)."""
        return np.polynomial.polynomial.polyval(np.asarray(s, float) / S_SCALE_M, self.dVds_coef)

    def volume(self, s) -> np.ndarray:
        """V(s) = V0 + integral_0^s dV/ds [m^3]."""
        integ = np.polynomial.polynomial.polyint(self.dVds_coef) * S_SCALE_M
        return self.V0 + np.polynomial.polynomial.polyval(np.asarray(s, float) / S_SCALE_M, integ)

    # ------------------------------------------------------------ force (4.3.1, 4.38)
    def p_min(self, s: float) -> float:
        """Lowest pressure [Pa] where g is measured at stroke s [m]: p_range's lower end,
        raised to the buckling offset p_offs(s) of 4.3.1 (linear in s) where identified."""
        lo = self.p_range[0]
        if self.p_min_table is not None:
            lo = max(lo, float(np.interp(s, *self.p_min_table)))
        return lo

    def pressure_for_force(self, s: float, F: float) -> float:
        """Eq. 4.38: p^T = g_s^-1(F^T) [Pa] at stroke s [m]; clipped to [p_min(s), p_max].

        Inverts the bilinear interpolation of g on a grid built once (0.5 mm x
        0.01 bar: below 0.01 N from the smooth eq. 4.28 polynomial) by Newton
        from the secant guess (:func:`pressure_for_force_k`); g_s falls
        monotonically with p on the grid.
        """
        if self._grid is None:
            self._build_grid()
        s0, ds, p0, dp, Qg = self._grid
        return float(pressure_for_force_k(Qg, Qg.shape[1], s0, ds, p0, dp, self.p_min(s), self.p_range[1], s, F))

    def force_at(self, s: float, p: float) -> float:
        """g(s, p) [N], bilinear on the grid (fast scalar evaluation for controllers)."""
        return self._cell(s, p)[0]

    def dQdp_at(self, s: float, p: float) -> float:
        """dg/dp [N/Pa] on the grid cell (negative)."""
        return self._cell(s, p)[1]

    def _cell(self, s: float, p: float) -> tuple[float, float]:
        if self._grid is None:
            self._build_grid()
        s0, ds, p0, dp, Qg = self._grid
        return grid_cell(Qg, Qg.shape[1], s0, ds, p0, dp, s, p)

    def _build_grid(self) -> None:
        sg = np.arange(-0.022, 0.02201, 0.0005)
        pg = np.arange(self.p_range[0], self.p_range[1] + 1.0, 1e3)
        S, P = np.meshgrid(sg, pg, indexing="ij")
        Qg = self.force(S, P)
        # below the measured range (the buckling offset p_min(s)) the polynomial
        # is extrapolation: continue it linearly from p_min instead
        for r, s_r in enumerate(sg):
            pm = self.p_min(float(s_r))
            if pm > pg[0]:
                Qm = float(self.force(s_r, pm))
                dm = float(self.force.dQ_dp(s_r, pm))
                below = pg < pm
                Qg[r, below] = Qm + min(dm, -1e-4) * (pg[below] - pm)
        Qg = np.minimum.accumulate(Qg, axis=1)       # enforce monotone fall in p
        self._grid = (float(sg[0]), float(sg[1] - sg[0]), float(pg[0]), float(pg[1] - pg[0]),
                      np.ascontiguousarray(Qg))

    # ------------------------------------------------------------ gas dynamics (4.17, 4.20)
    def table(self, u: float) -> tuple[float, float, float, float, float, float]:
        """(k1, k2, k3, l1, l2, l3) at voltage u [V] by linear interpolation (clamped)."""
        ug = self.u_grid
        return tuple(float(np.interp(u, ug, row)) for row in (*self.k, *self.l))

    def f1(self, u: float, p: float) -> float:
        """Fixed-stroke pressure rate [Pa/s] at voltage u [V], pressure p [Pa]: eq. 4.17 if it
        rises (k2 (k1 + k3 - p) > 0), else eq. 4.20 (l2 (l3 - p)); :func:`valve_rate`."""
        k1, k2, k3, l1, l2, l3 = self.table(u)
        return float(valve_rate(k1, k2, k3, l2, l3, float(p)))

    def f2(self, s: float, p: float) -> float:
        """Eq. 4.21's f2 / s_dot: gamma p / V(s) dV/ds [Pa/m] (relative p, as the thesis).

        Scalar Horner evaluation (the controllers call it every sample)."""
        V, d = self._volume_slope(s)
        return GAMMA * p / V * d

    def volume_at(self, s: float) -> float:
        """V(s) [m^3], scalar (the controllers' fast path of :meth:`volume`)."""
        return self._volume_slope(s)[0]

    def _volume_slope(self, s: float) -> tuple[float, float]:
        if self._vcache is None:
            integ = np.polynomial.polynomial.polyint(self.dVds_coef) * S_SCALE_M
            self._vcache = (list(self.dVds_coef[::-1]), list(integ[::-1]))
        x = s / S_SCALE_M
        d = 0.0
        for c in self._vcache[0]:
            d = d * x + c
        v = 0.0
        for c in self._vcache[1]:
            v = v * x + c
        return self.V0 + v, d

    def predict_pressure(self, u_V, s_m, p0_Pa: float, dt_s: float, f1_gain=None, n_sub: int = 4) -> np.ndarray:
        """Pressure [Pa] the model predicts from the valve voltage u [V] and the stroke s [m]
        sampled every dt [s], from p0 [Pa]: eq. 4.21 (f~1 of eqs. 4.17/4.20 + f2 ds/dt)
        integrated open loop (:func:`predict_pressure_k`). ``f1_gain`` (per sample) scales
        a rising rate (air from the supply: a supply-pressure change); default 1."""
        u = np.ascontiguousarray(u_V, dtype=float)
        s = np.ascontiguousarray(s_m, dtype=float)
        g = np.ones(len(u)) if f1_gain is None else np.ascontiguousarray(f1_gain, dtype=float)
        if self._vcache is None:
            self._volume_slope(0.0)
        d_rev, v_rev = (np.array(c, dtype=float) for c in self._vcache)
        return predict_pressure_k(np.asarray(self.u_grid, float), np.asarray(self.k, float),
                                  np.asarray(self.l, float), d_rev, v_rev, float(self.V0), u, s,
                                  float(p0_Pa), float(dt_s), g, int(n_sub))

    def force_series(self, s_m, p_Pa) -> np.ndarray:
        """g(s, p) [N] (eq. 4.28 on the grid, as :meth:`force_at`) for arrays of s [m], p [Pa]."""
        s, p = np.asarray(s_m, float), np.asarray(p_Pa, float)
        return np.array([self.force_at(float(a), float(b)) for a, b in zip(s, p)])

    def inverse_f1(self, pdot: float, p: float) -> float:
        """Eq. 4.36: the voltage u [V] with f~1(u, p) = pdot, on the identified u range.

        Rising rates use the increase family (4.17), falling ones the decrease
        family (4.20); unreachable rates saturate at the table's end voltage.
        """
        return float(inverse_f1_k(self.u_grid, self.k, self.l, pdot, p))

    def steady_pressure(self, u: float) -> float:
        """Pressure [Pa] a closed muscle settles at for voltage u (k1 + k3, eq. 4.31)."""
        k1, k2, k3, l1, l2, l3 = self.table(u)
        return k1 + k3

    # ------------------------------------------------------------ files
    def save(self, path: str | Path) -> None:
        """Write the model as TOML (units in keys) atomically."""
        f = self.force
        lines = [
            f"# Identified actuator model ({self.name}), written by spinehil identify.",
            "# Thesis 4.3: eq. 4.28 force polynomial in (s / 20 mm)^i (p / 5 bar)^j [N];",
            "# dV/ds polynomial in (s / 20 mm)^k [cm^2]; step-response tables (eqs. 4.31, 4.33).",
            "[meta]", f'name = "{self.name}"', "",
            "[force_polynomial]", f"degree = {f.degree}",
            "exponents = [" + ", ".join(f"[{i}, {j}]" for i, j in f.exponents) + "]",
            '"coefficients [N]" = [' + ", ".join(repr(float(c)) for c in f.coefficients) + "]",
            f'"max_error [N]" = {f.max_error_N!r}', f'"rms_error [N]" = {f.rms_error_N!r}',
            f"max_error_percent = {f.max_error_percent!r}",
            f'"p_min [bar]" = {self.p_range[0] / 1e5!r}', f'"p_max [bar]" = {self.p_range[1] / 1e5!r}',
            *([] if self.p_min_table is None else [
                '"p_offs_s [mm]" = [' + ", ".join(repr(float(x) * 1e3) for x in self.p_min_table[0]) + "]",
                '"p_offs [bar]" = [' + ", ".join(repr(float(x) / 1e5) for x in self.p_min_table[1]) + "]"]),
            "",
            "[volume]",
            '"dVds_coefficients [cm^2]" = [' + ", ".join(repr(float(c) * 1e4) for c in self.dVds_coef) + "]",
            f'"V0 [cm^3]" = {self.V0 * 1e6!r}', "",
            "[valve_steps]",
            '"u [V]" = [' + ", ".join(repr(float(u)) for u in self.u_grid) + "]",
            '"k1 [bar]" = [' + ", ".join(repr(float(x) / 1e5) for x in self.k[0]) + "]",
            '"k2 [1/s]" = [' + ", ".join(repr(float(x)) for x in self.k[1]) + "]",
            '"k3 [bar]" = [' + ", ".join(repr(float(x) / 1e5) for x in self.k[2]) + "]",
            '"l1 [bar]" = [' + ", ".join(repr(float(x) / 1e5) for x in self.l[0]) + "]",
            '"l2 [1/s]" = [' + ", ".join(repr(float(x)) for x in self.l[1]) + "]",
            '"l3 [bar]" = [' + ", ".join(repr(float(x) / 1e5) for x in self.l[2]) + "]",
        ]
        pressure_terms = [(w, a) for inp, w, a in self.force_hysteresis if inp == "pressure"]
        if pressure_terms:                     # the controller uses one (control_kernels.pack)
            w, a = pressure_terms[-1]
            lines += ["", "[force_hysteresis]",
                      "# Q = g(s, p) + amplitude z, z the Dahl state of the pressure: dz/dp = (1 - z sgn dp) / width",
                      f'"pressure_width [bar]" = {w / 1e5!r}', f'"amplitude [N]" = {float(a)!r}']
        write_text(path, "\n".join(lines) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> "ActuatorModel":
        """Read a file written by :meth:`save`; errors name the file and the key."""
        from spinehil.core.paramfile import load_toml
        path = Path(path)
        where = str(path)
        tree = load_toml(path)

        def get(section, name, dim, vec=False):
            table = tree.get(section)
            if not isinstance(table, dict):
                raise ParameterError(f"{where}: missing section [{section}]")
            for key, val in table.items():
                n, unit = split_key(key)
                if n == name:
                    if dim is None:
                        return val
                    vals = val if vec else [val]
                    if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in vals):
                        raise ParameterError(f"{where}: [{section}] {key!r} must be finite numbers")
                    si = [to_si(float(v), unit, dim, f"{where}: [{section}] {key!r}") for v in vals]
                    return np.array(si) if vec else si[0]
            raise ParameterError(f"{where}: [{section}] missing key {name!r}")

        exps = [tuple(e) for e in get("force_polynomial", "exponents", None)]
        coef = get("force_polynomial", "coefficients", "force", vec=True)
        if len(exps) != len(coef):
            raise ParameterError(f"{where}: {len(exps)} exponents but {len(coef)} coefficients")
        fp = ForcePolynomial(int(get("force_polynomial", "degree", None)), exps, coef,
                             get("force_polynomial", "max_error", "force"),
                             get("force_polynomial", "rms_error", "force"),
                             float(get("force_polynomial", "max_error_percent", None)))
        u = get("valve_steps", "u", "voltage", vec=True)
        k = np.array([get("valve_steps", n, d, vec=True) for n, d in
                      (("k1", "pressure"), ("k2", "frequency"), ("k3", "pressure"))])
        l = np.array([get("valve_steps", n, d, vec=True) for n, d in
                      (("l1", "pressure"), ("l2", "frequency"), ("l3", "pressure"))])
        if k.shape[1] != len(u) or l.shape[1] != len(u) or np.any(np.diff(u) <= 0):
            raise ParameterError(f"{where}: [valve_steps] tables must match an increasing u grid")
        p_min_table = None
        if any(split_key(key)[0] == "p_offs" for key in tree["force_polynomial"]):
            s_off = get("force_polynomial", "p_offs_s", "length", vec=True)
            p_off = get("force_polynomial", "p_offs", "pressure", vec=True)
            if len(s_off) != len(p_off) or np.any(np.diff(s_off) <= 0):
                raise ParameterError(f"{where}: [force_polynomial] p_offs must match an increasing p_offs_s")
            p_min_table = (s_off, p_off)
        return cls(str(tree.get("meta", {}).get("name", path.stem)), fp,
                   get("volume", "dVds_coefficients", "area", vec=True),
                   get("volume", "V0", "volume"), u, k, l,
                   (get("force_polynomial", "p_min", "pressure"), get("force_polynomial", "p_max", "pressure")),
                   p_min_table=p_min_table,
                   force_hysteresis=_identified_hysteresis(tree, get, where) + _force_hysteresis(tree, where))


def _identified_hysteresis(tree: dict, get, where: str) -> tuple:
    """The force's pressure hysteresis ``spinehil identify --hysteresis`` found (section
    ``[force_hysteresis]``: ``"pressure_width [bar]"``, ``"amplitude [N]"``), as a
    :attr:`ActuatorModel.force_hysteresis` term; () without the section."""
    if "force_hysteresis" not in tree:
        return ()
    w = get("force_hysteresis", "pressure_width", "pressure")
    a = get("force_hysteresis", "amplitude", "force")
    if not w > 0:
        raise ParameterError(f"{where}: [force_hysteresis] 'pressure_width': must be > 0, got {w / 1e5} bar")
    return (("pressure", float(w), float(a)),)


def _force_hysteresis(tree: dict, where: str) -> tuple:
    """The force-hysteresis terms of a residual-augmented model file: its ``[[augment]]`` tables
    with effect "hysteresis" on a force channel (``Q`` and the actuator's number) as output,
    each ``"width [m]"`` (of the stroke) or ``"width [<pressure unit>]"`` and ``coefficients =
    [amplitude (N)]`` (spinehil.residual.augmented writes them)."""
    out = []
    items = tree.get("augment", [])
    for n, it in enumerate(items if isinstance(items, list) else [], start=1):
        if not isinstance(it, dict) or it.get("effect") != "hysteresis" or it.get("role") != "output":
            continue
        ch = str(it.get("channel", ""))
        if not (ch[:1] == "Q" and ch[1:].isdigit()):
            continue
        label = f"{where}: [[augment]] #{n} (hysteresis on {ch})"
        widths = [(k, v) for k, v in it.items() if split_key(k)[0] == "width"]
        coef = it.get("coefficients")
        if len(widths) != 1 or not isinstance(coef, list) or len(coef) != 1:
            raise ParameterError(f"{label}: needs one 'width [unit]' and coefficients = [amplitude in N]")
        (key, w), unit = widths[0], split_key(widths[0][0])[1]
        if unit not in UNITS or UNITS[unit][0] not in ("length", "pressure"):
            raise ParameterError(f"{label}: {key!r}: the width is a stroke [m, mm] or a pressure [Pa, bar]")
        dim = UNITS[unit][0]
        w = to_si(float(w), unit, dim, f"{label} {key!r}")
        if not (math.isfinite(w) and w > 0 and math.isfinite(float(coef[0]))):
            raise ParameterError(f"{label}: the width must be > 0 and the amplitude finite")
        out.append(("stroke" if dim == "length" else "pressure", w, float(coef[0])))
    return tuple(out)


def load_identified(folder: str | Path | None = None) -> list[ActuatorModel]:
    """The six identified actuator models DIR/actuator_{1..6}.toml (``spinehil identify``);
    default the shipped set identified on the simulated rig (``platform_ctrl/params/identified``)."""
    base = Path(folder) if folder else IDENTIFIED_DIR
    missing = [i for i in range(1, 7) if not (base / f"actuator_{i}.toml").exists()]
    if missing:
        raise ParameterError(f"{base}: no identified model for actuator(s) {missing}; "
                             f"run `spinehil identify --all --out {base}` first")
    return [ActuatorModel.load(base / f"actuator_{i}.toml") for i in range(1, 7)]
