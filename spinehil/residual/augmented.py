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

from spinehil.core.errors import InputError, ParameterError
from spinehil.core.files import write_text
from spinehil.residual.effects import EFFECTS, input_transform
from spinehil.core.units import split_key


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
        if name not in EFFECTS:
            raise ParameterError(f"{label}: unknown effect {name!r}; known: {', '.join(EFFECTS)}")
        e = EFFECTS[name]
        role, ch = it.get("role"), it.get("channel")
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


def check_kind(path: str | Path, kind: str) -> None:
    from spinehil.core.paramfile import load_toml
    meta = load_toml(Path(path)).get("meta", {})
    if meta.get("kind", kind) != kind:
        raise InputError(f"{path}: an augmented {meta.get('kind')} model, not a {kind} model")
