"""Population studies: N virtual specimens, each its own C5-C6 parameter set drawn from a
spread file, run on Dask ``distributed`` (``spinehil population``, docs/population.md).

Per specimen (one task, :func:`run_specimen`: a plain dict in, a plain dict out):

- its parameter set: the base set with every factor of the spread applied
  (:func:`load_spread`, :func:`sample_factors`, :func:`specimen_overrides`), loaded through
  :func:`vertebra_model.parameters.load_params`, whose validation accepts or refuses it;
- the Moroney validation (:func:`vertebra_model.validation.validate`: the nine load cases by
  continuation from the 49 N preload): main motion per case and its load-motion curve;
- with a protocol: the protocol in lockstep on the simulated rig (:mod:`spinehil.hil.lockstep`),
  the specimen's tissues in the model node. Implant mode: a model implant at the specimen's
  unloaded pose, the tissues without the disc; at each moment extreme the rig's measured
  rotation and the implant's load share (from the load cells) beside the intact specimen's
  statics at the same load. Virtual mode: the rendered whole segment against its statics.

Across specimens: corridors (5 %, median, 95 % of the main motion at each load step of each
Moroney case) and the implant's range of motion and load share against the intact specimens.
Units: SI inside; the table and reports in mm, deg, N, Nm with the unit in the column name.
"""

from __future__ import annotations

import csv
import fnmatch
import io
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from spinehil.core.errors import InputError, ParameterError, SpinehilError
from spinehil.core.paramfile import load_toml, suggest
from spinehil.core.units import split_key
from vertebra_model import params_path

SPREAD_FILE = params_path("population_spread")
PERCENTILES = (5.0, 50.0, 95.0)
MOMENT_AXES = ("Mx", "My", "Mz")
_FACTOR_KEYS = {"distribution", "cv", "sd", "min", "max", "keys", "source"}


# ------------------------------------------------------------------ the spread

@dataclass(frozen=True)
class Factor:
    """One random factor of a spread: a dimensionless multiplier of the base parameters
    ``targets`` ((section, key with unit) of the base file) drawn from ``distribution``
    (lognormal: median 1, coefficient of variation ``spread``; normal: mean 1, SD ``spread``)
    and clipped to [lo, hi]."""

    name: str
    distribution: str
    spread: float
    lo: float
    hi: float
    targets: tuple[tuple[str, str], ...]
    source: str


@dataclass(frozen=True)
class Spread:
    name: str
    base: str
    source: str
    factors: tuple[Factor, ...]
    path: str

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.factors)


def _base_keys(base_path: Path) -> dict[str, tuple[str, str, Any]]:
    """{"section.key" (no unit): (section, key as written, value)} of a parameter file's leaves."""
    out: dict[str, tuple[str, str, Any]] = {}

    def walk(tree, prefix):
        for k, v in tree.items():
            if isinstance(v, dict):
                walk(v, f"{prefix}.{k}" if prefix else k)
            else:
                out[f"{prefix}.{split_key(k)[0]}"] = (prefix, k, v)
    walk(load_toml(base_path, "parameter set"), "")
    return out


def _number(tbl: dict, name: str, where: str) -> float:
    """The dimensionless number ``name`` (written ``"name [-]"`` or ``name``) of a factor table."""
    keys = [k for k in tbl if split_key(k)[0] == name]
    if not keys:
        raise ParameterError(f"{where}: missing '{name} [-]'")
    key = keys[0]
    unit = split_key(key)[1]
    if unit not in (None, "", "-"):
        raise ParameterError(f"{where}: {key!r} is dimensionless (a factor); write '{name} [-]'")
    v = tbl[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ParameterError(f"{where}: {key!r} = {v!r} is not a finite number")
    return float(v)


def load_spread(path: str | Path = SPREAD_FILE) -> Spread:
    """Read and check a spread file (``vertebra_model/params/population_spread.toml`` by
    default); a bad field raises :class:`ParameterError` naming the file, factor and field."""
    path = Path(path)
    if not path.suffix:
        path = params_path(str(path))
    where = str(path)
    tree = load_toml(path, "spread file")
    for k in tree:
        if k not in ("meta", "factors"):
            raise ParameterError(f"{where}: unknown section [{k}]" + suggest(k, ("meta", "factors")))
    from vertebra_model.parameters import DEFAULT_SET
    meta = tree.get("meta", {})
    for k in meta:
        if k not in ("name", "base", "source"):
            raise ParameterError(f"{where}: [meta] unknown field {k!r}" + suggest(k, ("name", "base", "source")))
    base = meta.get("base", DEFAULT_SET)
    if not isinstance(base, str) or not base:
        raise ParameterError(f"{where}: [meta] base must name the parameter set the factors multiply")
    base_path = Path(base) if Path(base).suffix else params_path(base)
    if not base_path.is_file():
        raise ParameterError(f"{where}: [meta] base = {base!r}: no parameter set {base_path}")
    keys = _base_keys(base_path)
    tables = tree.get("factors")
    if not isinstance(tables, dict) or not tables:
        raise ParameterError(f"{where}: no [factors.<name>] tables")
    factors, owner = [], {}
    for name, tbl in tables.items():
        fw = f"{where}: [factors.{name}]"
        if not isinstance(tbl, dict):
            raise ParameterError(f"{fw} must be a table")
        for k in tbl:
            if split_key(k)[0] not in _FACTOR_KEYS:
                raise ParameterError(f"{fw} unknown field {k!r}" + suggest(split_key(k)[0], _FACTOR_KEYS))
        dist = tbl.get("distribution")
        if dist not in ("lognormal", "normal"):
            raise ParameterError(f"{fw} distribution = {dist!r}: expected 'lognormal' or 'normal'")
        spread = _number(tbl, "cv" if dist == "lognormal" else "sd", fw)
        lo, hi = _number(tbl, "min", fw), _number(tbl, "max", fw)
        if spread < 0:
            raise ParameterError(f"{fw} {'cv' if dist == 'lognormal' else 'sd'} = {spread} must not be negative")
        if not 0.0 < lo <= 1.0 <= hi:
            raise ParameterError(f"{fw} bounds [{lo}, {hi}] must hold 1 and stay positive (min > 0)")
        source = tbl.get("source")
        if not isinstance(source, str) or not source.strip():
            raise ParameterError(f"{fw} source: say where the number comes from")
        pats = tbl.get("keys")
        if not isinstance(pats, list) or not pats or not all(isinstance(p, str) for p in pats):
            raise ParameterError(f"{fw} keys must be a list of 'section.key' names of {base_path.name}")
        targets = []
        for pat in pats:
            hit = [k for k in keys if fnmatch.fnmatchcase(k, pat)]
            if not hit:
                raise ParameterError(f"{fw} keys: {pat!r} matches no parameter of {base_path.name}"
                                     + suggest(pat, keys))
            for k in hit:
                section, key, value = keys[k]
                vals = value if isinstance(value, list) else [value]
                if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
                    raise ParameterError(f"{fw} keys: {k!r} is not a number; a factor multiplies numbers")
                if k in owner:
                    raise ParameterError(f"{fw} keys: {k!r} is already multiplied by [factors.{owner[k]}]")
                owner[k] = name
                targets.append((section, key))
        factors.append(Factor(name, dist, spread, lo, hi, tuple(targets), source))
    return Spread(str(meta.get("name", path.stem)), str(base_path), str(meta.get("source", "")),
                  tuple(factors), where)


def sample_factors(spread: Spread, n: int, seed: int = 0) -> np.ndarray:
    """(n, factors) dimensionless factors: lognormal (median 1, log-SD sqrt(ln(1 + cv^2))) or
    normal (mean 1, SD sd), clipped to each factor's bounds; reproducible with ``seed``."""
    if int(n) != n or n < 1:
        raise InputError(f"n = {n!r}: expected a whole number of specimens >= 1")
    z = np.random.default_rng(seed).standard_normal((int(n), len(spread.factors)))
    out = np.empty_like(z)
    for j, f in enumerate(spread.factors):
        if f.distribution == "lognormal":
            x = np.exp(math.sqrt(math.log1p(f.spread ** 2)) * z[:, j])
        else:
            x = 1.0 + f.spread * z[:, j]
        out[:, j] = np.clip(x, f.lo, f.hi)
    return out


def specimen_overrides(spread: Spread, factors: np.ndarray) -> dict[str, Any]:
    """The base file's values times one specimen's factors, as ``load_params`` overrides
    (``{"section.key [unit]": value}`` in the file's units)."""
    base = {}
    raw = load_toml(spread.base, "parameter set")
    for f, x in zip(spread.factors, factors):
        for section, key in f.targets:
            t = raw
            for s in section.split("."):
                t = t[s]
            v = t[key]
            base[f"{section}.{key}"] = [float(e) * float(x) for e in v] if isinstance(v, list) else float(v) * float(x)
    return base


def specimen_params(spread: Spread, factors: np.ndarray, name: str = "specimen"):
    """One specimen's :class:`~vertebra_model.parameters.SegmentParams` (SI), validated."""
    from vertebra_model.parameters import load_params
    try:
        return load_params(spread.base, specimen_overrides(spread, factors))
    except ParameterError as exc:
        raise ParameterError(f"{name} (factors {dict(zip(spread.names, np.round(factors, 4)))}): {exc}") from None


# ------------------------------------------------------------------ one specimen

def _lockstep(proto, mode: str, implant: str | None, params, effects: str, seed: int) -> list[dict]:
    """The protocol in lockstep with this specimen; one row per moment extreme: the rig's
    measured rotation, the statics of the intact (and implanted) specimen at the same load,
    and, implant mode, the load shares of implant (load cells) and intact disc."""
    from platform_ctrl.geometry import load_platform
    from platform_ctrl.plant import Effects
    from spinehil.hil.assembly import build
    from spinehil.hil.lockstep import Lockstep
    from spinehil.hil.specimens import implant_at
    from spinehil.implant_run import AXES, ExtremeTap, _motion, run_to_end
    from vertebra_model.implants import (
        implanted_equilibrium,
        intact_equilibrium,
        intact_reference_pose,
    )
    from vertebra_model.model import Segment

    intact = Segment(params)
    g = load_platform()
    R, p = intact_reference_pose(intact)           # the specimen mounted at its own unloaded pose
    ls = Lockstep(build(mode, proto, implant=implant_at(implant, intact) if mode == "implant" else None,
                        effects=Effects.parse(effects), seed=seed, params=params, geometry=g,
                        T_0K5=(R, g.p_EE0 + p)))
    tap = ExtremeTap(proto, ls)
    run_to_end(ls, tap.t_end, tap, mode)
    if mode == "implant":
        # the chain of implanted equilibria starts at the implanted (reference) pose, unloaded
        tissues, pred = Segment(params, disc=False), implant_at(implant, intact)
        q_i, st, prev = None, pred.initial_state, None
    q_s, rows = None, []
    for (t, phase, j), k in zip(tap.inst, tap.todo):
        s = tap.samples[k]
        F, M = s["load"][:3], s["load"][3:]
        e_s = intact_equilibrium(intact, (F, M), q_s)
        q_s = e_s.q
        applied, comp = float(s["load"][j]), -float(F[2])
        row = {"t_s": t, "axis": AXES[j], "moment_Nm": applied, "compression_N": comp,
               "hil_deg": float(s["motion"][j]),
               "intact_deg": float(_motion(e_s.R, e_s.p, tap.R_ref, tap.p_ref)[j])}
        if mode == "implant":
            e_i = implanted_equilibrium(tissues, pred, (F, M), q_i, st, from_load=prev)
            q_i, st, prev = e_i.q, e_i.implant_state, e_i.load
            row["implanted_deg"] = float(_motion(e_i.R, e_i.p, tap.R_ref, tap.p_ref)[j])
            for who, w in (("implant", s["implant_wrench"]), ("disc", e_s.shares["disc"])):
                row[f"{who}_moment_share"] = -float(w[j]) / applied if abs(applied) > 1e-9 else math.nan
                row[f"{who}_compression_share"] = float(w[2]) / comp if comp > 0 else math.nan
        rows.append(row)
    return rows


def _axis_summary(rows: list[dict], mode: str) -> dict[str, float]:
    """Per moment axis: range of motion (rotation at the largest positive minus the largest
    negative moment extreme) of the rig and of the statics, their ratio, and (implant mode)
    the mean load shares over the axis's extremes."""
    out: dict[str, float] = {}
    for ax in MOMENT_AXES:
        rs = [r for r in rows if r["axis"] == ax]
        if not rs:
            continue
        hi, lo = max(rs, key=lambda r: r["moment_Nm"]), min(rs, key=lambda r: r["moment_Nm"])
        keys = ["hil", "intact"] + (["implanted"] if mode == "implant" else [])
        for k in keys:
            out[f"{k}_rom_{ax}_deg"] = hi[f"{k}_deg"] - lo[f"{k}_deg"]
        out[f"rom_ratio_{ax}"] = (out[f"hil_rom_{ax}_deg"] / out[f"intact_rom_{ax}_deg"]
                                  if out[f"intact_rom_{ax}_deg"] != 0 else math.nan)
        if mode == "implant":
            for k in ("implant_moment_share", "disc_moment_share", "implant_compression_share",
                      "disc_compression_share"):
                out[f"{k}_{ax}"] = float(np.nanmean([r[k] for r in rs]))
    return out


def run_specimen(task: dict) -> dict:
    """One specimen (the Dask task; a pure function of ``task``): its parameter set from the
    spread's factors, the Moroney validation and, with a protocol, the lockstep run.

    ``task``: {"index", "factors" (list, for the record), "params" (the specimen's
    :class:`~vertebra_model.parameters.SegmentParams`, validated in the client), "protocol"
    (its TOML text and name, or None), "mode", "implant", "effects", "seed"}: plain data, no
    path of the client's machine, so a worker of a remote cluster needs only the package.
    Returns {"index", "status" ("ok" or the error),
    "factors", "moroney": {case: main motion}, "z": {case: z}, "curves": {case: [motion]},
    "loads": {case: [load]}, "units", "lockstep": {...}, "rows": [...], "time_s"}.
    A specimen the solver or the run cannot finish is returned with its error, not raised:
    one specimen does not end the study.
    """
    from vertebra_model.model import Segment
    from vertebra_model.validation import validate

    t0 = time.perf_counter()
    out: dict[str, Any] = {"index": int(task["index"]), "factors": list(task["factors"]), "status": "ok"}
    try:
        params = task["params"]
        res = validate(Segment(params))
        out["moroney"] = {c["name"]: float(c["model"]) for c in res["cases"]}
        out["z"] = {c["name"]: (float(c["z"]) if c["z"] is not None else None) for c in res["cases"]}
        out["units"] = {c["name"]: c["unit"] for c in res["cases"]}
        out["curves"] = {c["name"]: [float(x) for x in c["curve"]["motion"]] for c in res["cases"]}
        out["loads"] = {c["name"]: [float(x) for x in c["curve"]["load"]] for c in res["cases"]}
        out["statics_s"] = time.perf_counter() - t0
        if task.get("protocol") is not None:
            from spinehil.hil.protocol import parse_protocol
            proto = parse_protocol(*task["protocol"])
            rows = _lockstep(proto, task["mode"], task.get("implant"), params, task.get("effects", "all"),
                             int(task.get("seed", 0)))
            out["rows"] = rows
            out["lockstep"] = _axis_summary(rows, task["mode"])
    except SpinehilError as exc:
        out["status"] = f"{type(exc).__name__}: {exc}"
    out["time_s"] = time.perf_counter() - t0
    return out


def warm_up() -> float:
    """Run once on every worker before the specimens: imports the model and loads (or
    compiles) its numba kernels and pinocchio/coal objects with one Moroney validation, so
    that no specimen pays for it. Returns the seconds it took there."""
    t0 = time.perf_counter()
    from vertebra_model.model import Segment
    from vertebra_model.validation import validate
    validate(Segment())
    import spinehil.hil.lockstep  # noqa: F401  (the HIL's modules, for a protocol run)
    return time.perf_counter() - t0


def noop(x):
    """A task that does nothing (the scheduler's own cost per task, :func:`scheduler_overhead`)."""
    return x


# ------------------------------------------------------------------ the engine

def client_for(scheduler: str | None = None, workers: int = 2, processes: bool = True):
    """(Dask client, local cluster or None): a ``LocalCluster`` of ``workers`` processes of one
    thread each (``processes=False``: threads in this process, for tests), or the scheduler
    at ``scheduler`` (``tcp://host:port``) of a real cluster."""
    from dask.distributed import Client, LocalCluster
    if scheduler:
        try:
            return Client(scheduler, timeout="20s"), None
        except (OSError, TimeoutError) as exc:
            raise InputError(f"--scheduler {scheduler}: cannot reach the Dask scheduler: {exc}") from None
    if int(workers) != workers or workers < 1:
        raise InputError(f"--workers {workers!r}: expected a whole number >= 1")
    cluster = LocalCluster(n_workers=int(workers), threads_per_worker=1, processes=processes,
                           dashboard_address=":0", silence_logs=50)
    return Client(cluster), cluster


def _run_tasks(client, tasks: list[dict], progress: Callable | None) -> list[dict]:
    from dask.distributed import as_completed
    futures = client.map(run_specimen, tasks, pure=False)
    out = []
    for fut in as_completed(futures):
        out.append(fut.result())
        if progress is not None:
            progress(out[-1])
    return sorted(out, key=lambda r: r["index"])


def scheduler_overhead(client, n: int = 200) -> float:
    """The scheduler's cost per task [s]: wall time of ``n`` empty tasks over ``n``."""
    from dask.distributed import wait
    t0 = time.perf_counter()
    wait(client.map(noop, range(n), pure=False))
    return (time.perf_counter() - t0) / n


# ------------------------------------------------------------------ the study

def population(protocol: str | None = None, n: int = 10, implant: str | None = None,
               spread: str | Path = SPREAD_FILE, seed: int = 0, workers: int = 2,
               scheduler: str | None = None, effects: str = "all", processes: bool = True,
               progress: Callable | None = None, client=None) -> dict:
    """N specimens of ``spread`` (seed ``seed``) on Dask: Moroney statics each, and the
    ``protocol`` in lockstep each (implant mode with ``implant``, else the protocol's mode;
    None: statics only). ``client``: an existing Dask client (else one is made, see
    :func:`client_for`). Returns the JSON-shaped study (``results`` per specimen,
    ``corridors``, ``implant``/``lockstep`` summaries, ``engine`` timings)."""
    sp = load_spread(spread)
    mode, proto_text = None, None
    if protocol is not None:
        from spinehil.hil.protocol import load_protocol, resolve_path
        from spinehil.hil.specimens import implant_name
        proto = load_protocol(protocol)
        where = str(resolve_path(protocol))
        proto_text = (Path(where).read_text(), where)
        mode = "implant" if implant is not None else proto.mode
        if mode not in ("virtual", "implant"):
            raise InputError(f"protocol {proto.name}: a {mode}-mode protocol has no specimen model; "
                             "give a virtual or implant one")
        implant = implant_name(proto, implant) if mode == "implant" else None
    elif implant is not None:
        raise InputError("--implant needs a PROTOCOL to run the implant under")
    F = sample_factors(sp, n, seed)
    # every specimen's parameter set, validated here: a bad spread is refused before any worker starts
    params = [specimen_params(sp, row, f"specimen {i}") for i, row in enumerate(F)]
    tasks = [{"index": i, "factors": F[i].tolist(), "params": params[i], "protocol": proto_text, "mode": mode,
              "implant": implant, "effects": effects, "seed": seed + i} for i in range(len(F))]
    own = client is None
    cluster = None
    if own:
        client, cluster = client_for(scheduler, workers, processes)
    try:
        t0 = time.perf_counter()
        warm = client.run(warm_up)
        t_warm = time.perf_counter() - t0
        t0 = time.perf_counter()
        results = _run_tasks(client, tasks, progress)
        wall = time.perf_counter() - t0
        n_workers = len(client.scheduler_info()["workers"])
    finally:
        if own:
            client.close()
            if cluster is not None:
                cluster.close()
    return {"spread": sp.name, "spread_file": sp.path, "base": Path(sp.base).stem, "seed": seed, "n": len(F),
            "protocol": protocol, "mode": mode, "implant": implant, "effects": effects,
            "factor_names": list(sp.names),
            "sources": {f.name: f.source for f in sp.factors},
            "results": results, "corridors": corridors(results), "lockstep": lockstep_summary(results),
            "moroney": moroney_summary(results),
            "engine": {"engine": "dask.distributed", "workers": n_workers, "scheduler": scheduler or "LocalCluster",
                       "warm_up_s": {str(k): float(v) for k, v in warm.items()}, "warm_up_wall_s": t_warm,
                       "wall_s": wall}}


def _ok(results: list[dict]) -> list[dict]:
    return [r for r in results if r["status"] == "ok"]


def _bands(x: np.ndarray) -> dict[str, float]:
    p = np.percentile(x, PERCENTILES)
    return {"p05": float(p[0]), "median": float(p[1]), "p95": float(p[2])}


def corridors(results: list[dict]) -> dict[str, dict]:
    """Per Moroney case: the load steps and the 5 %, median and 95 % of the specimens' main
    motion at each step (mm or deg), over the specimens that finished."""
    ok = _ok(results)
    if not ok:
        return {}
    out = {}
    for case, loads in ok[0]["loads"].items():
        curves = np.array([r["curves"][case] for r in ok])
        p = np.percentile(curves, PERCENTILES, axis=0)
        out[case] = {"load": loads, "unit": ok[0]["units"][case], "p05": p[0].tolist(),
                     "median": p[1].tolist(), "p95": p[2].tolist(), "n": len(ok)}
    return out


def moroney_summary(results: list[dict]) -> dict[str, dict]:
    """Per Moroney case: the population's main motion (bands, mean, SD) beside the reference."""
    from vertebra_model.validation import load_cases, load_reference, motion_units
    ok = _ok(results)
    if not ok:
        return {}
    ref, out = load_reference(), {}
    main = {c.name: c.main for c in load_cases().cases}
    for case in ok[0]["moroney"]:
        x = np.array([r["moroney"][case] for r in ok])
        d = {"unit": ok[0]["units"][case], **_bands(x), "mean": float(x.mean()),
             "sd": float(x.std(ddof=1)) if len(x) > 1 else math.nan}
        r = ref.get(case, {})
        if "mean" in r:
            _, f = motion_units(main[case])
            d["ref_mean"], d["ref_sd"] = r["mean"] * f, r["sd"] * f
        out[case] = d
    return out


def lockstep_summary(results: list[dict]) -> dict[str, dict]:
    """Per column of the specimens' lockstep summary (ranges of motion, ratios, shares): bands."""
    ok = [r for r in _ok(results) if "lockstep" in r]
    if not ok:
        return {}
    return {k: _bands(np.array([r["lockstep"][k] for r in ok])) for k in ok[0]["lockstep"]}


# ------------------------------------------------------------------ outputs

def table_rows(study: dict) -> tuple[list[str], list[list]]:
    """The per-specimen table: index, status, time, factors, Moroney motions and z, lockstep
    columns (header with units, rows)."""
    res = study["results"]
    ok = _ok(res)
    cases = list(ok[0]["moroney"]) if ok else []
    units = ok[0]["units"] if ok else {}
    lock = list(ok[0].get("lockstep", {})) if ok else []
    head = (["specimen", "status", "time_s"] + [f"factor_{n}" for n in study["factor_names"]]
            + [f"{c}_{units[c]}" for c in cases] + [f"{c}_z" for c in cases] + lock)
    rows = []
    for r in res:
        row = [r["index"], r["status"], round(r["time_s"], 4)] + [round(x, 6) for x in r["factors"]]
        if r["status"] == "ok":
            row += [r["moroney"][c] for c in cases] + ["" if r["z"][c] is None else r["z"][c] for c in cases]
            row += [r.get("lockstep", {}).get(k, "") for k in lock]
        else:
            row += [""] * (2 * len(cases) + len(lock))
        rows.append(row)
    return head, rows


def _csv(head: list[str], rows: list[list]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(head)
    w.writerows(rows)
    return buf.getvalue()


def corridor_rows(study: dict) -> tuple[list[str], list[list]]:
    head = ["case", "unit", "load", "p05", "median", "p95", "n"]
    rows = []
    for case, c in study["corridors"].items():
        for j, load in enumerate(c["load"]):
            rows.append([case, c["unit"], load, c["p05"][j], c["median"][j], c["p95"][j], c["n"]])
    return head, rows


def plot_corridors(study: dict, path: str | Path) -> None:
    """Moment-rotation (and force-displacement) corridors of the Moroney cases: median and
    5-95 % band over the specimens, the Moroney mean +- SD at the top load; implant mode:
    the rig's implanted and the intact specimens' ranges of motion per axis."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cor, mor = study["corridors"], study["moroney"]
    order = [c for c in ("LB", "FLX", "EXT", "AR", "AS", "PS", "LS", "TNS", "CMP") if c in cor]
    order += [c for c in cor if c not in order]
    lock = study["lockstep"]
    has_rom = any(k.startswith("hil_rom_") for k in lock)
    ncol = 5
    nrow = max(1, math.ceil((len(order) + (1 if has_rom else 0)) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.2 * ncol, 3.0 * nrow), squeeze=False)
    flat = list(axes.ravel())
    for ax, case in zip(flat, order):
        c = cor[case]
        load = np.array(c["load"])
        ax.fill_betweenx(load, c["p05"], c["p95"], alpha=0.3, label="5-95 %")
        ax.plot(c["median"], load, "-", label="median")
        m = mor.get(case, {})
        if "ref_mean" in m:
            ax.errorbar([m["ref_mean"]], [load[-1]], xerr=[m["ref_sd"]], fmt="o", color="k", capsize=3,
                        label="Moroney mean +- SD")
        unit = c["unit"]
        ax.set_title(f"{case} (n = {c['n']})", fontsize=9)
        ax.set_xlabel(f"motion [{unit}]", fontsize=8)
        ax.set_ylabel("moment [Nm]" if unit == "deg" else "force [N]", fontsize=8)
        ax.grid(alpha=0.3)
    if order:
        flat[0].legend(fontsize=7, loc="lower right")
    used = len(order)
    if has_rom:
        ax = flat[used]
        used += 1
        axes_ = [a for a in MOMENT_AXES if f"hil_rom_{a}_deg" in lock]
        xs = np.arange(len(axes_))
        for off, who, label in ((-0.2, "hil", "rig (HIL)"), (0.2, "intact", "intact statics")):
            b = [lock[f"{who}_rom_{a}_deg"] for a in axes_]
            med = [x["median"] for x in b]
            err = [[x["median"] - x["p05"] for x in b], [x["p95"] - x["median"] for x in b]]
            ax.bar(xs + off, med, 0.4, yerr=err, capsize=3, label=label)
        ax.set_xticks(xs, axes_)
        ax.set_ylabel("range of motion [deg]", fontsize=8)
        ax.set_title(f"{study.get('implant') or study['mode']}: median, 5-95 %", fontsize=9)
        ax.legend(fontsize=7)
    for ax in flat[used:]:
        ax.set_visible(False)
    fig.suptitle(f"population of {study['n']} C5-C6 specimens ({study['spread']}, seed {study['seed']})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_outputs(study: dict, out: str | Path) -> list[Path]:
    """specimens.csv, corridors.csv, population.json, corridors.png into ``out`` (each atomically)."""
    from spinehil.core.files import write_atomic, write_json, write_text
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "specimens.csv", out / "corridors.csv", out / "population.json", out / "corridors.png"]
    write_text(paths[0], _csv(*table_rows(study)))
    write_text(paths[1], _csv(*corridor_rows(study)))
    write_json(paths[2], _jsonable(study))
    write_atomic(paths[3], lambda tmp: plot_corridors(study, tmp))
    return paths


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return None if not math.isfinite(float(x)) else float(x)
    if isinstance(x, np.integer):
        return int(x)
    return x


def format_study(study: dict) -> str:
    """The command's report: specimens finished, the Moroney bands against the reference, the
    lockstep bands (range of motion, shares), the engine's timings."""
    ok = _ok(study["results"])
    bad = [r for r in study["results"] if r["status"] != "ok"]
    e = study["engine"]
    lines = [f"population: {study['n']} specimens of {study['spread']} (base {study['base']}, seed {study['seed']}); "
             f"{len(ok)} finished, {len(bad)} failed; protocol {study['protocol'] or '(statics only)'}"
             + (f", implant {study['implant']}" if study["implant"] else ""),
             (f"engine: dask.distributed, {e['workers']} worker(s) ({e['scheduler']}), warm-up "
              f"{e['warm_up_wall_s']:.1f} s, specimens {e['wall_s']:.1f} s wall"),
             "Moroney 1988 cases (49 N preload): main motion, median [5 %, 95 %], population SD | reference mean +- SD"]
    for case, m in study["moroney"].items():
        ref = f"{m['ref_mean']:6.2f} +- {m['ref_sd']:.2f}" if "ref_mean" in m else "     -"
        lines.append(f"  {case:4s} {m['median']:7.3f} [{m['p05']:7.3f}, {m['p95']:7.3f}] {m['unit']:3s} "
                     f"SD {m['sd']:6.3f} | {ref}")
    if study["lockstep"]:
        lines.append(f"lockstep ({study['mode']}, {study['protocol']}): median [5 %, 95 %] over the specimens")
        for k, b in study["lockstep"].items():
            lines.append(f"  {k:32s} {b['median']:8.3f} [{b['p05']:8.3f}, {b['p95']:8.3f}]")
    for r in bad:
        lines.append(f"  specimen {r['index']}: {r['status']}")
    return "\n".join(lines)
