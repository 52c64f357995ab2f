"""Progress of long commands: a tqdm bar on a terminal, nothing when the output is not one,
and one switch for ``--quiet``.

Progress goes to stderr, results to stdout, so a command's output can be piped or parsed
while the bar shows. The library functions take these as plain callables and iterables; only
the command line decides whether they show.
"""

from __future__ import annotations

import sys
import time
from typing import Iterable, Iterator, TypeVar

T = TypeVar("T")

_quiet = False


def set_quiet(quiet: bool) -> None:
    """``--quiet``: no bars and no progress lines for the rest of the process."""
    global _quiet
    _quiet = bool(quiet)


def quiet() -> bool:
    return _quiet


def on_terminal() -> bool:
    """A bar is drawn only when stderr is a terminal and the command is not quiet."""
    return not _quiet and sys.stderr.isatty()


def bar(iterable: Iterable[T] | None = None, total: int | None = None, desc: str = "",
        unit: str = "it", show: bool = True) -> Iterator[T] | "_NoBar":
    """``tqdm(iterable, ...)`` on a terminal, else the iterable itself (or, without one, an
    object with tqdm's ``update``/``set_postfix_str``/``close`` that does nothing).
    ``show``: the caller's own switch (False: never a bar)."""
    if show and on_terminal():
        from tqdm import tqdm
        return tqdm(iterable, total=total, desc=desc, unit=unit, leave=False, file=sys.stderr,
                    dynamic_ncols=True)
    return iterable if iterable is not None else _NoBar()


class _NoBar:
    def update(self, n: int = 1) -> None:
        pass

    def set_postfix_str(self, s: str) -> None:
        pass

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass


def say(msg: str) -> None:
    """A progress line on stderr, stamped with the seconds since the first one; nothing when
    quiet (results go to stdout and are never silenced)."""
    if _quiet:
        return
    global _t0
    if _t0 is None:
        _t0 = time.perf_counter()
    print(f"[{time.perf_counter() - _t0:6.1f} s] {msg}", file=sys.stderr, flush=True)


_t0: float | None = None
