"""A process's lifeline to the launcher: a robust, process-shared mutex that the process holds for
its life (Linux, glibc; through ctypes).

A parent hears of a child's death (SIGCHLD, ``waitid``) only once the kernel has torn the child's
memory down, and a peer sees its sockets close no sooner: for a 250 MB process on this project's
2-core test machine, 17-21 ms after a SIGKILL (docs/hil.md, "The lifeline"). The kernel
releases a dying thread's robust mutexes as its exit begins, before that teardown, and wakes a
waiter with ``EOWNERDEAD``: 0.1 ms after the kill there. So the launcher makes one lifeline per
process (:meth:`Lifeline.create`), passes its file descriptor (``--lifeline-fd``), the process
takes it in its main thread (:func:`hold`), and a launcher thread waits on it
(:meth:`Lifeline.wait`). Where ctypes finds no such mutex (not Linux, not glibc) there is no
lifeline and the launcher's SIGCHLD watch alone sees the death.
"""
from __future__ import annotations

import ctypes
import errno
import mmap
import os
import sys
import time
from typing import Callable

_PAGE = 4096
_READY = 256             # byte offset of the int32 the holder sets once it holds the mutex (past a
                         # pthread_mutex_t: 40 bytes on x86_64 glibc, 48 on aarch64)
PTHREAD_PROCESS_SHARED = 1
PTHREAD_MUTEX_ROBUST = 1


def _libc():
    """glibc's pthread functions, or None where there are none to be had."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
    except OSError:
        return None
    return libc if hasattr(libc, "pthread_mutexattr_setrobust") else None


def _address(m: mmap.mmap) -> int:
    return ctypes.addressof(ctypes.c_char.from_buffer(m))


def available() -> bool:
    """Whether this platform gives lifelines (:meth:`Lifeline.create` returns one)."""
    return _libc() is not None and hasattr(os, "memfd_create")


class Lifeline:
    """The launcher's end of one process's lifeline."""

    def __init__(self, libc, fd: int, m: mmap.mmap):
        self._libc, self.fd, self._map = libc, fd, m
        self._addr = _address(m)

    @classmethod
    def create(cls) -> "Lifeline | None":
        """A new lifeline (a memfd holding an initialised robust, process-shared mutex), or None
        where the platform has none."""
        if not available():
            return None
        libc = _libc()
        fd = os.memfd_create("spinehil-lifeline", 0)       # not inherited unless passed
        try:
            os.ftruncate(fd, _PAGE)
            m = mmap.mmap(fd, _PAGE)
            addr = _address(m)
            attr = ctypes.create_string_buffer(64)
            if (libc.pthread_mutexattr_init(attr) or libc.pthread_mutexattr_setpshared(attr, PTHREAD_PROCESS_SHARED)
                    or libc.pthread_mutexattr_setrobust(attr, PTHREAD_MUTEX_ROBUST)
                    or libc.pthread_mutex_init(ctypes.c_void_p(addr), attr)):
                raise OSError("pthread robust mutex set-up failed")
        except OSError:
            os.close(fd)
            return None
        return cls(libc, fd, m)

    def held(self) -> bool:
        """Whether the process has taken its end (:func:`hold`)."""
        return ctypes.c_int32.from_address(self._addr + _READY).value == 1

    def wait(self, running: Callable[[], bool], poll_s: float = 0.005) -> bool:
        """Block until the process that holds the lifeline dies; first wait, polling every
        ``poll_s`` [s], for it to take its end while ``running()`` says it may. True when its
        death was seen here, False when it never took its end (it exited or is no longer
        watched first: the SIGCHLD watch sees that)."""
        while not self.held():
            if not running():
                return False
            time.sleep(poll_s)
        r = self._libc.pthread_mutex_lock(ctypes.c_void_p(self._addr))   # ctypes drops the GIL here
        if r in (0, errno.EOWNERDEAD):
            # off this thread's robust list again, before the mapping may go with this object
            self._libc.pthread_mutex_unlock(ctypes.c_void_p(self._addr))
            return True
        return False

    def close_fd(self) -> None:
        """Close the launcher's copy of the descriptor once the process has its own."""
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


def hold(fd: int | None) -> bool:
    """Take the lifeline passed as ``fd`` (``--lifeline-fd``) for the rest of the process's life;
    call from the main thread, which lives until the process exits. None: started without one
    (by hand), nothing. False where the platform has no robust mutex."""
    if fd is None:
        return False
    libc = _libc()
    if libc is None:
        return False
    # mapped by libc, not by a Python mmap object: an interpreter that exits normally frees its
    # objects first, and the kernel releases a robust mutex only where it is still mapped
    libc.mmap.restype = ctypes.c_void_p
    libc.mmap.argtypes = (ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_long)
    addr = libc.mmap(None, _PAGE, mmap.PROT_READ | mmap.PROT_WRITE, mmap.MAP_SHARED, fd, 0)
    os.close(fd)
    if addr in (None, ctypes.c_void_p(-1).value):
        return False
    if libc.pthread_mutex_lock(ctypes.c_void_p(addr)) != 0:
        return False
    ctypes.c_int32.from_address(addr + _READY).value = 1
    return True
