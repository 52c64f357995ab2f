"""Crash-safe output files: write to a temporary file in the same folder, then rename.

One home for atomic writes (CLI outputs, identified parameter files, reports):
an error or a kill mid-write leaves the previous file (or none), never half of one.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable


def write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    def _w(tmp: str) -> None:
        with open(tmp, "w") as f:
            f.write(text)
    write_atomic(path, _w)


def write_atomic(path: str | Path, write: Callable[[str], None]) -> None:
    """Write via a temporary file in the same folder, then rename over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path: str | Path, obj: Any) -> None:
    def _w(tmp: str) -> None:
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=2, allow_nan=False)
            f.write("\n")
    write_atomic(path, _w)
