"""The residual of measured static tables against a model (``spinehil residual --table``).

A static table (points, no time: a settled force at a stroke and pressure) is too short
for the time-series analysis (:mod:`spinehil.residual.analysis` needs 1000 samples and
5 s), and has no time to split: here each candidate effect is a set of columns fitted by
least squares jointly with those already found, scored by its leave-one-out prediction
error (PRESS, from the hat matrix, exact for least squares) and BIC; the best is
accepted while it lowers both the BIC (by more than 2: positive evidence) and the
leave-one-out RMS (by at least 5 %). Coefficients carry least-squares standard errors
(the residual variance of the final fit).

Tables (docs/residual.md "Real measurements"):

- ``table_4_2``: the thesis's Table 4.2 (Singh 2010, 4.3.1: force over pressure at
  s = -8 mm on the real rig) against the identified actuator model's force g(s, p)
  (eq. 4.28) of ``actuator_1.toml``;
- ``dmsp20``: a measured force-pressure-contraction map of a DMSP-20-300 (Martens and
  Boblan 2017, ``platform_ctrl/data/dmsp20_force_map.csv``) against (a) the identified
  model's muscle force F_s(s) - g(s, p) (eq. 4.27 with the thesis's spring, eq. 4.26)
  where the model was identified (its stroke and pressure ranges), and (b) the muscle law
  of eqs. 4.24-4.25 calibrated to the thesis (``platform_ctrl.muscle``, the parameters of
  the simulated rig's truth file), by relative contraction (the same 20 mm bore; the
  MAS-20 of the rig is 250 mm long: s = +20 mm at nominal length, thesis 3.6).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from spinehil.core.errors import InputError

MIN_BIC_DROP = 2.0          # positive evidence (Kass and Raftery 1995)
MIN_IMPROVEMENT = 0.05      # of the leave-one-out RMS


def _press(X: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(coefficients, leave-one-out residuals, residual sum of squares) of r ~ X."""
    if X.shape[1] == 0:
        return np.zeros(0), r.copy(), float(r @ r)
    c, *_ = np.linalg.lstsq(X, r, rcond=None)
    e = r - X @ c
    H = X @ np.linalg.pinv(X)
    h = np.clip(np.diag(H), 0.0, 1.0 - 1e-9)
    return c, e / (1.0 - h), float(e @ e)


def _bic(rss: float, n: int, k: int) -> float:
    return n * math.log(max(rss / n, 1e-300)) + k * math.log(n)


def select(y: np.ndarray, yhat: np.ndarray, candidates: dict[str, tuple[np.ndarray, tuple[str, ...], str]],
           unit: str) -> dict:
    """Forward selection of effects on the residual y - yhat (module docstring).

    ``candidates``: {name: (columns (n, k), coefficient names, meaning)}. Returns the
    report: RMS and leave-one-out RMS before and after, the effects accepted (with
    coefficients and standard errors) and every round's ranking."""
    y, yhat = np.asarray(y, float), np.asarray(yhat, float)
    r = y - yhat
    n = len(r)
    if n < 4:
        raise InputError(f"{n} points: too few for a residual analysis (4 at least)")
    chosen: list[str] = []
    X = np.zeros((n, 0))
    _, loo, rss = _press(X, r)
    rounds, found = [], []
    before = {"rms": float(np.sqrt(rss / n)), "loo_rms": float(np.sqrt(np.mean(loo ** 2)))}
    cur_bic, cur_loo = _bic(rss, n, 0), before["loo_rms"]
    while True:
        ranking = []
        for name, (cols, names, meaning) in candidates.items():
            if name in chosen:
                continue
            Xc = np.column_stack([X, cols])
            if Xc.shape[1] >= n - 1 or np.linalg.matrix_rank(Xc) < Xc.shape[1]:
                continue                             # no degrees of freedom left, or collinear with those found
            c, l, rs = _press(Xc, r)
            ranking.append({"name": name, "bic": _bic(rs, n, Xc.shape[1]),
                            "loo_rms": float(np.sqrt(np.mean(l ** 2))), "rms": float(np.sqrt(rs / n))})
        ranking.sort(key=lambda d: d["bic"])
        rounds.append(ranking)
        if not ranking:
            break
        best = ranking[0]
        if not (best["bic"] < cur_bic - MIN_BIC_DROP and best["loo_rms"] < (1 - MIN_IMPROVEMENT) * cur_loo):
            break
        chosen.append(best["name"])
        X = np.column_stack([X, candidates[best["name"]][0]])
        cur_bic, cur_loo = best["bic"], best["loo_rms"]
    c, loo, rss = _press(X, r)
    dof = max(n - X.shape[1], 1)
    se = (np.sqrt(np.maximum(np.diag(np.linalg.pinv(X.T @ X)) * rss / dof, 0.0)) if X.shape[1]
          else np.zeros(0))
    k = 0
    for name in chosen:
        cols, names, meaning = candidates[name]
        m = cols.shape[1] if cols.ndim == 2 else 1
        found.append({"name": name, "meaning": meaning,
                      "coefficients": {nm: float(v) for nm, v in zip(names, c[k:k + m])},
                      "stderr": {nm: float(v) for nm, v in zip(names, se[k:k + m])}})
        k += m
    after = {"rms": float(np.sqrt(rss / n)), "loo_rms": float(np.sqrt(np.mean(loo ** 2)))}
    return {"points": n, "unit": unit, "before": before, "after": after, "effects": found,
            "verdict": "effect found" if found else "no missing effect the table can show",
            "residual": (r - X @ c if X.shape[1] else r).tolist(), "rounds": rounds}


def _read_map(path: Path) -> np.ndarray:
    with open(path, newline="", encoding="utf-8") as f:
        rows = [r for r in csv.reader(f) if r and not r[0].lstrip().startswith("#")]
    head = [h.strip() for h in rows[0]]
    if head != ["contraction [%]", "p [kPa]", "F [N]"]:
        raise InputError(f"{path}: header {head}; expected contraction [%], p [kPa], F [N]")
    return np.array([[float(v) for v in r] for r in rows[1:]])


def table_4_2(models: str | Path | None = None) -> dict:
    """Table 4.2 against the identified model of actuator 1 (module docstring)."""
    from platform_ctrl import data_path
    from platform_ctrl.actuator_model import ActuatorModel
    from platform_ctrl import IDENTIFIED_DIR
    from spinehil.core.channels import read_csv
    path = data_path("table_4_2.csv")
    ch = read_csv(path)
    s, p, Q = (np.asarray(ch[k], float) for k in ("s1", "p1", "Q1"))
    mfile = Path(models) / "actuator_1.toml" if models and Path(models).is_dir() else Path(models or IDENTIFIED_DIR / "actuator_1.toml")
    m = ActuatorModel.load(mfile)
    Qhat = m.force_series(s, p)
    pc = (p - p.mean()) / 1e5                  # [bar] from the table's mean pressure
    cands = {
        "offset": (np.ones((len(p), 1)), ("offset [N]",),
                   "a constant force: a load-cell offset, or the threshold pressure p0(s) of eq. 4.24 off"),
        "sensor_gain": (np.column_stack([np.ones_like(p), Qhat]), ("offset [N]", "gain_error"),
                        "force proportional to the model's: a load-cell gain, or the force law's scale"),
        "area": (np.column_stack([np.ones_like(p), p / 1e5]), ("offset [N]", "dA [N/bar]"),
                 "force linear in pressure: the effective area A(s) of eq. 4.24 off (at one stroke, the "
                 "same columns as a gain of the pressure part)"),
        "pressure_curvature": (np.column_stack([np.ones_like(p), pc, pc ** 2]),
                               ("offset at the mean pressure [N]", "linear [N/bar]", "quadratic [N/bar^2]"),
                               "force curved in pressure: an area that changes with pressure (the braid's "
                               "angle), which eq. 4.24's A(s) lacks"),
    }
    rep = select(Q, Qhat, cands, "N")
    rep.update({"table": "thesis Table 4.2 (Singh 2010, 4.3.1), real rig, s = -8 mm",
                "data": str(path), "model": str(mfile),
                "points_detail": [{"p_bar": float(a / 1e5), "Q_N": float(b), "model_N": float(c)}
                                  for a, b, c in zip(p, Q, Qhat)]})
    return rep


def dmsp20_map(models: str | Path | None = None) -> dict:
    """The DMSP-20 force map against the identified model and the thesis's muscle law."""
    from platform_ctrl import IDENTIFIED_DIR, data_path
    from platform_ctrl import muscle as mu
    from platform_ctrl.actuator_model import ActuatorModel
    from platform_ctrl.plant import load_truth, nominal_muscle
    path = data_path("dmsp20_force_map.csv")
    a = _read_map(path)
    kappa, p, F = a[:, 0] / 100.0, a[:, 1] * 1e3, a[:, 2]
    s = mu.MUSCLE_NOMINAL_LENGTH_M * (0.08 - kappa)       # s = +20 mm at the nominal length
    mp = nominal_muscle(load_truth())
    mfile = Path(models) / "actuator_1.toml" if models and Path(models).is_dir() else Path(models or IDENTIFIED_DIR / "actuator_1.toml")
    m = ActuatorModel.load(mfile)
    p_lo, p_hi = m.p_range
    inside = (np.abs(s) <= 0.020 + 1e-9) & (p >= p_lo) & (p <= p_hi) & (F > 0)
    out: dict = {"table": "DMSP-20-300 force map (Martens and Boblan 2017, appendix A1)", "data": str(path),
                 "mapping": "relative contraction; s = 20 mm - contraction x 250 mm (MAS-20 at nominal length "
                            "at s = +20 mm)"}
    Fm_id = mu.spring_force(mp, s[inside]) - m.force_series(s[inside], p[inside])
    out["identified_model"] = {
        "model": str(mfile), "points": int(inside.sum()),
        "range": {"stroke_mm": [-20.0, 20.0], "p_bar": [p_lo / 1e5, p_hi / 1e5]},
        "points_detail": [{"contraction_percent": float(k * 100), "p_kPa": float(q / 1e3), "F_N": float(f),
                           "model_N": float(g)} for k, q, f, g in zip(kappa[inside], p[inside], F[inside], Fm_id)],
        "rms_N": float(np.sqrt(np.mean((F[inside] - Fm_id) ** 2))) if inside.any() else None}
    # the muscle law over the points it covers: contraction up to 16.7 % (s >= -21.75 mm,
    # the law's quadratics through -20, 0, +20 mm), force above zero
    law = (s >= -0.022) & (F > 0)
    k_, p_, F_, s_ = kappa[law], p[law], F[law], s[law]
    Fhat = mu.muscle_force(mp, s_, p_)
    pb = p_ / 1e5
    cands = {
        "sensor_gain": (np.column_stack([np.ones_like(F_), Fhat]), ("offset [N]", "gain_error"),
                        "force proportional to the law's: a scale of the effective area"),
        # corrections of the law's own quadratics in the stroke (eq. 4.24: A(s), p0(s) through
        # -20, 0, +20 mm): the effective area's, and the pressure-independent force's
        "area_contraction": (np.column_stack([pb, pb * k_, pb * k_ ** 2]),
                             ("dA [N/bar]", "dA/dk [N/bar]", "d2A/dk2 [N/bar]"),
                             "an effective area A(s) off, quadratic in the contraction as eq. 4.24's"),
        "threshold": (np.column_stack([np.ones_like(F_), k_, k_ ** 2]),
                      ("offset [N]", "per contraction [N]", "per contraction^2 [N]"),
                      "a pressure-independent force: the rubber's threshold p0(s) x A(s) off, quadratic in "
                      "the contraction as eq. 4.24's"),
        "pressure_curvature": (np.column_stack([pb ** 2]), ("quadratic [N/bar^2]",),
                               "force curved in pressure (the braid), which eq. 4.24 lacks"),
    }
    rep = select(F_, Fhat, cands, "N")
    rep.update({"table": out["table"], "model": "muscle law eqs. 4.24-4.25 (platform_ctrl.muscle), parameters calibrated to the "
                         "thesis (the simulated rig's truth file)",
                "points_detail": [{"contraction_percent": float(k * 100), "p_kPa": float(q / 1e3), "F_N": float(f),
                                   "model_N": float(g)} for k, q, f, g in zip(k_, p_, F_, Fhat)]})
    res = np.asarray(rep["residual"])
    rep["located"] = {"mean_residual_by_contraction_N": {f"{100 * k:g} %": float(res[k_ == k].mean())
                                                         for k in np.unique(k_)},
                      "mean_residual_by_pressure_N": {f"{q / 1e3:g} kPa": float(res[p_ == q].mean())
                                                      for q in np.unique(p_)}}
    out["muscle_law"] = rep
    return out


def format_table(rep: dict) -> str:
    L = [f"{rep['table']}: {rep['points']} points against {rep['model']}",
         f"  RMS before {rep['before']['rms']:.3g} {rep['unit']} (leave-one-out {rep['before']['loo_rms']:.3g}), "
         f"after {rep['after']['rms']:.3g} (leave-one-out {rep['after']['loo_rms']:.3g}); {rep['verdict']}"]
    for e in rep["effects"]:
        L.append(f"  effect: {e['name']} " + ", ".join(f"{k} {v:.4g} +- {e['stderr'][k]:.2g}"
                                                   for k, v in e["coefficients"].items()) + f" ({e['meaning']})")
    return "\n".join(L)
