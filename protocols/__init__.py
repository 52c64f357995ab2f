"""The HIL loading protocols shipped with spinehil (TOML, docs/protocols.md); read them with
:func:`spinehil.hil.protocol.load_protocol`."""
from __future__ import annotations

from pathlib import Path

DIR = Path(__file__).resolve().parent


def path(name: str) -> Path:
    """The shipped protocol file NAME.toml (it may not exist: the caller says what is missing)."""
    return DIR / f"{name}.toml"


def names() -> list[str]:
    """Names of every shipped protocol, sorted."""
    return sorted(p.stem for p in DIR.glob("*.toml"))
