"""The augmented model: the base model plus the effects the residual analysis added.

Saved as TOML (units in the keys). For an actuator it is a copy of the
identified model's file (``actuator_N.toml``) with ``[[augment]]`` tables
appended, so :meth:`ActuatorModel.load` (identification, control,
``platform_ctrl.actuator_model.load_identified``) reads it as before, and the residual analysis (``spinehil
residual --models FILE``) predicts with the effects applied. For the
vertebra and the platform it is a file of ``[[augment]]`` tables beside a
``[meta] base`` naming the model.

Each ``[[augment]]``: ``effect`` (a name of :data:`spinehil.residual.effects.EFFECTS`),
``channel``, ``role`` (``input``: re-simulate the model with the valve input
transformed; ``output``: add the effect's features times ``coefficients``),
the hyper-parameter with its unit in the key (e.g. ``"delay [s]"``), and
``coefficients`` (SI, in the order of the effect's ``coef_names``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from spinehil.core.errors import InputError, ParameterError, SpinehilError
from spinehil.core.files import write_text
from spinehil.residual.effects import EFFECTS, input_transform
from spinehil.core.units import split_key


# input effects of the hypothesis space that are no member of the first library: their
# hyper-parameters (SI, in this order; spinehil.residual.effects.input_transform)
INPUT_ONLY = {"dead_band": ("centre", "width"), "valve_lag": ("tau",), "saturation_high": ("u_max",),
              "saturation_low": ("u_min",)}


def apply_input(transforms: list, u: np.ndarray, dt: float, channels: dict) -> tuple[np.ndarray, np.ndarray | None]:
    """Apply input effects [(name, h), ...] in order to the valve voltage u [V]."""
    gain = None
    for name, h in transforms:
        u, g = input_transform(name, h, u, dt, channels)
        if g is not None:
            gain = g if gain is None else gain * g
    return u, gain


def apply_output(corrections: list, yhat: np.ndarray, ctx: dict) -> np.ndarray:
    """yhat + sum of each output effect's features x coefficients [(name, h, coef), ...], every
    feature taken on the base prediction (as the analysis fits them jointly)."""
    base = dict(ctx, yhat=np.asarray(yhat, float), yfeat=np.asarray(ctx.get("yfeat", yhat), float))
    out = np.array(yhat, dtype=float)
    for name, h, coef in corrections:
        out = out + EFFECTS[name].features(base, h) @ np.asarray(coef, float)
    return out


def load_augmentation(path: str | Path) -> dict | None:
    """The ``[[augment]]`` tables of a model file: {channel: {"input": [(name, h)],
    "output": [(name, h, coef)]}}, or None if it has none."""
    from spinehil.core.paramfile import load_toml
    tree = load_toml(Path(path))
    items = tree.get("augment")
    if items is None:
        return None
    where = str(path)
    if not isinstance(items, list):
        raise ParameterError(f"{where}: 'augment' must be an array of tables ([[augment]])")
    out: dict = {}
    for n, it in enumerate(items, start=1):
        label = f"{where}: [[augment]] #{n}"
        name = it.get("effect")
        role, ch = it.get("role"), it.get("channel")
        if name in INPUT_ONLY and role == "input" and isinstance(ch, str):
            h = []
            for hk in INPUT_ONLY[name]:
                keys = [k for k in it if split_key(k)[0] == hk]
                if not keys:
                    raise ParameterError(f"{label}: {name} needs its {hk!r} [unit]")
                h.append(float(it[keys[0]]))
            out.setdefault(ch, {"input": [], "output": []})["input"].append((name, tuple(h) if len(h) > 1 else h[0]))
            continue
        if name not in EFFECTS:
            raise ParameterError(f"{label}: unknown effect {name!r}; known: {', '.join([*EFFECTS, *INPUT_ONLY])}")
        e = EFFECTS[name]
        if role not in ("input", "output") or not isinstance(ch, str):
            raise ParameterError(f"{label}: needs channel = \"...\" and role = \"input\" | \"output\"")
        h = None
        if e.hyper:
            keys = [k for k in it if split_key(k)[0] == e.hyper.split(" [")[0]]
            if not keys:
                raise ParameterError(f"{label}: {name} needs its {e.hyper!r}")
            h = float(it[keys[0]])
        coef = [float(c) for c in it.get("coefficients", [])]
        if not e.coef_names:
            coef = [1.0]
        elif role == "output" and len(coef) != len(e.coef_names):
            raise ParameterError(f"{label}: {name} has {len(e.coef_names)} coefficients "
                                 f"({', '.join(e.coef_names)}), got {len(coef)}")
        slot = out.setdefault(ch, {"input": [], "output": []})
        if role == "input":
            slot["input"].append((name, h))
        else:
            slot["output"].append((name, h, coef))
    return out


def augment_lines(effects: list[dict]) -> list[str]:
    """TOML ``[[augment]]`` tables for the effects found (report entries)."""
    lines = []
    for e in effects:
        for ch, c in e["channels"].items():
            lines += ["", "[[augment]]", f'effect = "{e["name"]}"', f'channel = "{ch}"', f'role = "{c["role"]}"']
            if c.get("hyper_key"):
                lines.append(f'"{c["hyper_key"]}" = {float(c["hyper"])!r}')
            lines.append("coefficients = [" + ", ".join(repr(float(v)) for v in c["coefficients_si"]) + "]")
    return lines


def save_augmented(path: str | Path, kind: str, effects: list[dict], base_files: list[str]) -> list[str]:
    """Write the augmented model(s); returns the files written. Actuator: one file per
    actuator, a copy of its identified model plus its effects; others: one file."""
    path = Path(path)
    written = []
    if kind == "actuator":
        path.mkdir(parents=True, exist_ok=True)
        for f in base_files:
            i = Path(f).stem.split("_")[-1]
            own = [dict(e, channels={c: v for c, v in e["channels"].items() if c[1:] == i}) for e in effects]
            own = [e for e in own if e["channels"]]
            text = Path(f).read_text()
            text = text.split("\n[[augment]]")[0].rstrip("\n")         # replace an earlier augmentation
            head = [f"# augmented by spinehil residual: {', '.join(e['name'] for e in own) or 'no effect'}"]
            out = path / Path(f).name
            write_text(out, text + "\n" + "\n".join(head + augment_lines(own)) + "\n")
            written.append(str(out))
        return written
    if path.suffix != ".toml":
        path.mkdir(parents=True, exist_ok=True)
        path = path / f"{kind}_augmented.toml"
    lines = [f"# augmented {kind} model, written by spinehil residual", "[meta]", f'kind = "{kind}"',
             f'base = "{base_files[0] if base_files else kind}"'] + augment_lines(effects)
    write_text(path, "\n".join(lines) + "\n")
    return [str(path)]


# ------------------------------------------------------------------ acting on what is found
# An effect found is one of: an effect of the sensor (a load cell's gain and offset, a reading's
# delay), which goes in the sensor calibration the controller applies (platform_ctrl.calibration);
# a change of the vertebra's parameters, which goes in a parameter set (vertebra_model.parameters);
# or a part of the actuator's or platform's model ([[augment]] tables above).

# the controller's sensor channels whose model is a static map of its other sensors (a leg's
# force g(s, p) from the measured stroke and pressure, eq. 4.28): an error there compares two
# sensors. A pressure's model integrates the valve law open loop (eq. 4.21): a gain there is
# the valve's, not the transducer's, and stays in the model.
SENSOR_CHANNEL = ("Q",)


def effect_kind(e: dict, channel: str, role: str) -> str:
    """Where an effect found on ``channel`` belongs: ``sensor`` (the calibration), ``vertebra``
    (a parameter set) or ``model`` (``[[augment]]`` tables). An entry's own ``kind`` decides
    where the analysis gives one; else a sensor gain, and a delay that is not a re-simulated
    valve input, on a load cell (:data:`SENSOR_CHANNEL`) is the sensor's."""
    kind = e.get("kind") or (e.get("channels", {}).get(channel, {}) or {}).get("kind")
    if kind in ("sensor", "vertebra"):
        return kind
    if kind is not None:
        return "model"
    sensor_ch = channel[:1] in SENSOR_CHANNEL and channel[1:].isdigit()
    if sensor_ch and (e["name"] == "sensor_gain" or (e["name"] == "transport_delay" and role == "output")):
        return "sensor"
    return "model"


def calibration_channels(effects: list[dict]) -> dict[str, dict]:
    """The sensor effects found as calibration entries ``{channel: {"gain", "offset" [SI],
    "delay" [s]}}`` (:class:`platform_ctrl.calibration.Calibration` ``from_channels``).

    A sensor gain's columns [1, prediction] with coefficients (a, b) mean measured =
    (1 + b) true + a: gain 1 + b, offset a. A delay d of a reading: delay d."""
    out: dict[str, dict] = {}
    for e in effects:
        for ch, c in e["channels"].items():
            if effect_kind(e, ch, c.get("role", "output")) != "sensor":
                continue
            d = out.setdefault(ch, {})
            if e["name"] == "sensor_gain":
                a, b = (list(c["coefficients_si"]) + [0.0, 0.0])[:2]
                d["gain"] = d.get("gain", 1.0) * (1.0 + float(b))
                d["offset"] = d.get("offset", 0.0) + float(a)
            elif e["name"] == "transport_delay":
                d["delay"] = d.get("delay", 0.0) + float(c["hyper"])
            elif "gain" in c or "offset" in c or "delay" in c:         # an analysis's own sensor entry
                for k in ("gain", "offset", "delay"):
                    if k in c:
                        d[k] = float(c[k])
    return out


def write_calibration(path: str | Path, effects: list[dict], source: str, n: int = 6) -> str | None:
    """Write ``path`` (a calibration file) for the sensor effects found; None if there are none."""
    from platform_ctrl.calibration import Calibration
    chans = calibration_channels(effects)
    if not chans:
        return None
    chans = {k: v for k, v in chans.items() if 1 <= int(k[1:]) <= n}
    Calibration.from_channels(chans, n, source=source).save(
        path, f"sensor calibration written by spinehil residual from {source}")
    return str(path)


def param_changes(effects: list[dict]) -> dict[str, tuple[str, float]]:
    """The vertebra-parameter effects found as ``{"section.key": ("scale", x) | ("value", SI)}``
    (keys of a parameter set, ``vertebra_model/params/*.toml``, without their unit). An effect
    of kind ``vertebra`` names them in its ``param_changes`` (the same mapping) or in its
    ``parameters`` as ``"section.key scale"`` / ``"section.key"`` (SI)."""
    out: dict[str, tuple[str, float]] = {}
    for e in effects:
        if e.get("kind") != "vertebra":
            continue
        for k, v in (e.get("param_changes") or {}).items():
            out[k] = (str(v[0]), float(v[1]))
        for k, v in (e.get("parameters") or {}).items():
            if not isinstance(v, (int, float)) or "." not in k:
                continue
            if k.endswith(" scale"):
                key = k[:-len(" scale")]
                out[key] = ("scale", out.get(key, ("scale", 1.0))[1] * float(v))
            else:
                out[k] = ("value", float(v))
    return out


def write_param_set(base: str | Path, changes: dict[str, tuple[str, float]], path: str | Path,
                    note: str = "") -> str:
    """A copy of the parameter set ``base`` (a name of vertebra_model/params or a TOML path)
    with ``changes`` applied (:func:`param_changes`; a scale multiplies each number of the
    key, a value in SI replaces it in the file's unit), written to ``path`` and checked by
    loading it (:func:`vertebra_model.parameters.load_params`). Comments and layout stay."""
    import re
    import tomllib

    from spinehil.core.units import UNITS
    from vertebra_model import params_path
    from vertebra_model.parameters import load_params
    src = Path(base)
    if not src.suffix:
        src = params_path(str(base))
    lines = src.read_text().splitlines()
    todo = dict(changes)
    section = ""
    head = re.compile(r"^\s*\[([^\[\]]+)\]\s*(#.*)?$")
    for n, line in enumerate(lines):
        m = head.match(line)
        if m:
            section = m.group(1).strip()
            continue
        if "=" not in line or line.lstrip().startswith("#"):
            continue
        try:
            (key, val), = tomllib.loads(line).items()
        except (tomllib.TOMLDecodeError, ValueError):
            continue
        name, unit = split_key(key)
        full = f"{section}.{name}"
        if section == "meta" and name == "name":
            lines[n] = f'name = "{val} (augmented)"'
            continue
        if full not in todo:
            continue
        how, x = todo.pop(full)
        if how == "scale":
            new = [v * x for v in val] if isinstance(val, list) else val * x
        elif how == "shift":                      # add x (SI) in the file's unit
            f = UNITS[unit][1] if unit else 1.0
            new = [v + x / f for v in val] if isinstance(val, list) else val + x / f
        elif how == "value":
            f = UNITS[unit][1] if unit else 1.0
            new = x / f
        else:
            raise InputError(f"parameter change {full}: {how!r}, expected scale or value")
        comment = line.split("#", 1)[1] if "#" in line.split("=", 1)[1] else None
        text = "[" + ", ".join(repr(float(v)) for v in new) + "]" if isinstance(new, list) else repr(float(new))
        lhs = line.split("=", 1)[0].rstrip()
        lines[n] = f"{lhs} = {text}" + (f"  #{comment}" if comment else "")
    if todo:
        raise InputError(f"{src}: no parameter(s) {', '.join(sorted(todo))} to change")
    header = [f"# Augmented by spinehil residual from {src.name}: "
              + ", ".join(f"{k} {'x' if h == 'scale' else '='} {v:.6g}" for k, (h, v) in changes.items())]
    if note:
        header.append(f"# {note}")
    write_text(path, "\n".join(header + lines) + "\n")
    try:
        load_params(path)
    except SpinehilError:
        Path(path).unlink(missing_ok=True)
        raise
    return str(path)


def from_report(report_effects: list[dict]) -> tuple[dict, dict, dict]:
    """The report's effects (docs/residual.md "Result": each term's level, kind, target and SI
    parameters) as what acts on them: (sensor calibration entries {channel: {"gain", "offset",
    "delay"}} of the load cells, vertebra parameter changes {"section.key": (how, x)}, valve
    input effects {actuator index: [(effect, {"key [unit]": SI})]}). Terms of another kind
    (an actuator's identified parameter, the platform's legs, the TCP load cell) are left to
    the augmented model's tables."""
    cal: dict[str, dict] = {}
    par: dict[str, tuple[str, float]] = {}
    valve: dict[int, list] = {}
    for e in report_effects:
        for tm in e.get("terms", []):
            kind, name, target = tm.get("kind"), tm.get("name"), str(tm.get("target", ""))
            ps = tm.get("parameters", {})
            if (kind == "sensor" and tm.get("level", "sensor") == "sensor" and target[:1] in SENSOR_CHANNEL
                    and target[1:].isdigit()):       # a drift or ramp (level time) is no calibration
                d = cal.setdefault(target, {})
                for k, v in ps.items():
                    key = split_key(k)[0]
                    if key == "gain_error":
                        d["gain"] = d.get("gain", 1.0) * (1.0 + float(v))
                    elif key == "offset":
                        d["offset"] = d.get("offset", 0.0) + float(v)
                    elif key in ("delay", "tau") and name in ("transport_delay", "sensor_lag"):
                        d["delay"] = d.get("delay", 0.0) + float(v)   # a lag is predicted as a delay
            elif kind == "vertebra":
                par.update(_vertebra_change(name, target, ps))
            elif kind == "input" and target.startswith("valve ") and name in INPUT_ONLY:
                valve.setdefault(int(target.split()[1]), []).append((name, ps))
    return cal, par, valve


DISC_KEYS = {"k_x+": "k_x_plus", "k_x-": "k_x_minus", "k_y": "k_y", "k_z+": "k_z_plus", "k_z-": "k_z_minus",
             "k_phix": "k_phix", "k_phiy+": "k_phiy_plus", "k_phiy-": "k_phiy_minus", "k_phiz": "k_phiz"}
FACET_BODIES = [f"facets.{side}.{b}" for side in ("left", "right") for b in ("C5", "C6")]


def _vertebra_change(name: str, target: str, ps: dict) -> dict[str, tuple[str, float]]:
    """A vertebra element term (spinehil.residual.space) as parameter-set changes."""
    if name == "element_stiffness" and "factor" in ps:
        f = float(ps["factor"])
        if target.startswith("ligament "):       # the force curve scaled (F_A, F_B are relative)
            return {f"ligaments.{target.split()[1]}.F_max": ("scale", f)}
        if target.startswith("disc ") and target.split()[1] in DISC_KEYS:
            return {f"disc.{DISC_KEYS[target.split()[1]]}": ("scale", f)}
        if target == "facets":                   # eq. 2.5's law scaled (both branches)
            return {"facet_contact.k_quadratic": ("scale", f), "facet_contact.k_linear": ("scale", f)}
    if name == "element_reference_length" and target.startswith("ligament ") and "change" in ps:
        return {f"ligaments.{target.split()[1]}.l0": ("scale", 1.0 + float(ps["change"]))}
    if name == "element_gap" and "gap [m]" in ps:
        # a wider gap between the facet plates, in the file as the analysis had it
        # (vertebra_model.parameters.with_facet_gap: each plate half as much thinner)
        g = float(ps["gap [m]"])
        return {**{f"{b}.half_height": ("shift", -0.5 * g) for b in FACET_BODIES},
                **{f"{b}.c": ("shift", -0.5 * g) for b in FACET_BODIES}}
    return {}


def actuator_changes(report_effects: list[dict]) -> dict[int, dict[str, float]]:
    """The identified parameters found changed, per actuator: {index: {parameter: factor}} for
    the rates k2 and l2, V0, dV/ds (:data:`spinehil.residual.space.ACTUATOR_PARAMS`) and the
    force polynomial's scale (eq. 4.28). Its zero shifts in stroke or pressure are not written
    (they stay in the report)."""
    from spinehil.residual.space import ACTUATOR_PARAMS
    out: dict[int, dict[str, float]] = {}
    for e in report_effects:
        for tm in e.get("terms", []):
            parts = str(tm.get("target", "")).split(" ", 2)        # "actuator", i, what
            f = tm.get("parameters", {}).get("factor")
            if (tm.get("name") == "actuator_parameter" and len(parts) == 3 and parts[1].isdigit()
                    and f is not None and (parts[2] in ACTUATOR_PARAMS or parts[2] == "force polynomial")):
                d = out.setdefault(int(parts[1]), {})
                d[parts[2]] = d.get(parts[2], 1.0) * float(f)
    return out


def write_actuator_changes(path: Path, changes: dict[str, float]) -> None:
    """Rewrite the identified model in ``path`` with its parameters changed (``changes``:
    :func:`actuator_changes`' entry), its ``[[augment]]`` tables kept: the controllers load it
    with ``--models DIR`` and drive the rig with the changed model."""
    import dataclasses
    from platform_ctrl.actuator_model import ActuatorModel
    from spinehil.residual.space import modified_actuator
    text = path.read_text()
    cut = next((text.index(m) for m in ("\n# augmented by spinehil residual", "\n[[augment]]") if m in text), None)
    tables = "" if cut is None else text[cut:]
    m = ActuatorModel.load(path)
    m = modified_actuator(m, [{k: v for k, v in changes.items() if k != "force polynomial"}])
    if "force polynomial" in changes:
        m = dataclasses.replace(m, force=dataclasses.replace(
            m.force, coefficients=np.asarray(m.force.coefficients, float) * changes["force polynomial"]))
    m.save(path)
    note = "# changed by spinehil residual: " + ", ".join(f"{k} x{v:.4g}" for k, v in changes.items())
    write_text(path, path.read_text().rstrip("\n") + "\n" + note + "\n" + tables.lstrip("\n") + ("\n" if tables else ""))


def _valve_lines(valve: dict[int, list]) -> dict[int, list[str]]:
    out: dict[int, list[str]] = {}
    for i, items in valve.items():
        for name, ps in items:
            out.setdefault(i, []).extend(["", "[[augment]]", f'effect = "{name}"', f'channel = "p{i}"',
                                          'role = "input"'] + [f'"{k}" = {float(v)!r}' for k, v in ps.items()])
    return out


def act_on(effects: list[dict], kind: str, out_dir: str | Path, base_files: list[str], source: str,
           vertebra_base: str | Path | None = None, report_effects: list[dict] | None = None) -> list[str]:
    """Everything the effects found change, written to ``out_dir``: the augmented model
    (:func:`save_augmented` of the first library's view ``effects``), the sensor calibration
    (``calibration.toml``), for vertebra effects the parameter set (``vertebra_params.toml``),
    the valves' input effects and the identified parameters found changed
    (:func:`actuator_changes`) in the actuators' files. ``report_effects``: the report's
    effects (:func:`from_report`), which decide the calibration, the parameter set and the
    valves where given. Returns the files."""
    from platform_ctrl.calibration import FILE_NAME
    from vertebra_model.parameters import DEFAULT_SET
    out_dir = Path(out_dir)
    files = save_augmented(out_dir, kind, effects, base_files)
    cal_ch, par_ch, valve = (from_report(report_effects) if report_effects is not None
                             else (calibration_channels(effects), param_changes(effects), {}))
    if kind == "actuator":
        for i, lines in _valve_lines(valve).items():
            f = out_dir / f"actuator_{i}.toml"
            if f.exists():
                write_text(f, f.read_text().rstrip("\n") + "\n" + "\n".join(lines) + "\n")
    if kind == "actuator" and report_effects is not None:
        for i, ch in actuator_changes(report_effects).items():
            if (out_dir / f"actuator_{i}.toml").exists():
                write_actuator_changes(out_dir / f"actuator_{i}.toml", ch)
    if kind == "actuator" and base_files:
        # a models folder drives a rig (--models DIR): the actuators the data left out, as they were
        import shutil
        src = Path(base_files[0]).parent
        for f in sorted(src.glob("actuator_*.toml")):
            if not (out_dir / f.name).exists():
                shutil.copyfile(f, out_dir / f.name)
                files.append(str(out_dir / f.name))
    if cal_ch:
        from platform_ctrl.calibration import Calibration
        cal_ch = {k: v for k, v in cal_ch.items() if 1 <= int(k[1:]) <= 6}
        Calibration.from_channels(cal_ch, 6, source=source).save(
            out_dir / FILE_NAME, f"sensor calibration written by spinehil residual from {source}")
        files.append(str(out_dir / FILE_NAME))
    if par_ch:
        files.append(write_param_set(vertebra_base or DEFAULT_SET, par_ch, out_dir / "vertebra_params.toml",
                                     f"from {source}"))
    return files


def check_kind(path: str | Path, kind: str) -> None:
    from spinehil.core.paramfile import load_toml
    meta = load_toml(Path(path)).get("meta", {})
    if meta.get("kind", kind) != kind:
        raise InputError(f"{path}: an augmented {meta.get('kind')} model, not a {kind} model")
