"""The HIL's transport: the one Zenoh configuration, sessions, the router, and the run key file.

Every process opens one session (:func:`session`) from one configuration
(:func:`zenoh_config`), as zenoh-python's examples do, and declares its subscribers,
publishers and liveliness token on it. Peer mode by default, multicast scouting off: the
supervisor listens on ``tcp/127.0.0.1:DEFAULT_PORT`` and every other process connects to
it; across hosts each process is given endpoints, or every process runs in client mode
through a router (:func:`route`; docs/interfaces.md, Transport).

The run key (docs/interfaces.md, Run token) is a file of random bytes, mode 0600
(:func:`new_key_file`); every process reads it with :func:`read_key`. It authenticates twice:
every payload carries an HMAC tag of it (:mod:`spinehil.hil.messages`), and every Zenoh session
of the run authenticates to its peers with a user name and password derived from it
(:func:`zenoh_credentials`, Zenoh's ``usrpwd`` transport authentication, a challenge-response:
the password never crosses the wire). A process without the key cannot open a session with the
run's processes at all, so it can neither publish, nor declare a liveliness token, nor flood a
stream; a run without a key has neither check.
"""

from __future__ import annotations

import atexit
import hashlib
import hmac
import json
import os
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

from spinehil.core.errors import InputError

DEFAULT_PORT = 7447
ZENOH_MODES = ("peer", "client", "router")
# Zenoh's tokio runtimes (its ZENOH_RUNTIME variable, read when a process's first session
# opens): its receiving runtime on one worker thread instead of two. With two, a sample read
# on one thread was often handed to the other; on a 2-core machine each hand-over is a
# wake-up that costs CPU and waits for a core. Between two bare processes on a 2-core machine a
# 1 kHz subscriber's CPU fell by about a fifth and the delivery latency by a quarter
# (docs/hil.md, "Zenoh's receiving threads"). A ZENOH_RUNTIME set by the user stands.
ZENOH_RUNTIME = "(rx: (worker_threads: 1))"


ZENOH_USER = "spinehil"


def zenoh_credentials(key: bytes) -> tuple[str, str]:
    """(user, password) of the run's Zenoh sessions: the password is HMAC-SHA256(key,
    "spinehil zenoh usrpwd"), 32 hex digits, so every holder of the key derives the same."""
    return ZENOH_USER, hmac.new(key, b"spinehil zenoh usrpwd", hashlib.sha256).hexdigest()[:32]


def _dictionary_file(user: str, password: str) -> str:
    """A ``user:password`` file (mode 0600, removed at exit): Zenoh checks its peers against it."""
    fd, path = tempfile.mkstemp(prefix="spinehil-zenoh-", suffix=".txt")
    os.write(fd, f"{user}:{password}\n".encode())
    os.close(fd)
    atexit.register(lambda: os.path.exists(path) and os.remove(path))
    return path


def zenoh_config(listen: list[str] | None = None, connect: list[str] | None = None, mode: str = "peer",
                 key: bytes = b"", lease_s: float | None = None):
    """A Zenoh configuration, multicast scouting off: ``mode`` peer (the default: every
    process meshes with the ones it connects to), client (through a router: it connects,
    listens on nothing) or router (a :func:`route` process; docs/interfaces.md).
    ``listen``, ``connect``: endpoints such as ``tcp/127.0.0.1:7447``. ``key``: the run key;
    given, the session authenticates to its peers and accepts only peers that do
    (:func:`zenoh_credentials`). ``lease_s`` [s]: the session's link lease (Zenoh's default
    10 s when None): the peers close their link to this session, and drop its liveliness
    tokens, when they hear nothing from it, data or keep-alive (four a lease, sent by Zenoh's
    own threads), for that long; so a stopped process's token goes as a killed one's does.
    Sets Zenoh's runtime to :data:`ZENOH_RUNTIME` where the environment sets none."""
    import zenoh
    if mode not in ZENOH_MODES:
        raise InputError(f"zenoh mode {mode!r}: expected one of {', '.join(ZENOH_MODES)}")
    os.environ.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME)     # before the first session opens
    if mode == "client" and not connect:
        raise InputError("zenoh mode client: give the router's endpoint (--connect tcp/HOST:PORT)")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if listen and mode != "client":
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if lease_s is not None:
        if not 1e-3 <= lease_s <= 3600.0:          # NaN fails too
            raise InputError(f"zenoh lease {lease_s} s: must be from 1 ms to 1 h")
        conf.insert_json5("transport/link/tx/lease", str(round(1e3 * lease_s)))
    if key:
        user, password = zenoh_credentials(key)
        conf.insert_json5("transport/auth/usrpwd", json.dumps(
            {"user": user, "password": password, "dictionary_file": _dictionary_file(user, password)}))
    return conf


def session(listen: list[str] | None = None, connect: list[str] | None = None, mode: str = "peer",
            key: bytes = b"", lease_s: float | None = None):
    """The process's Zenoh session (:func:`zenoh_config`); a peer given no endpoint to listen on
    listens on a free loopback port."""
    import zenoh
    if mode == "peer" and not listen:
        listen = ["tcp/127.0.0.1:0"]
    return zenoh.open(zenoh_config(listen, connect, mode, key, lease_s))


LINK_WAIT_S = 5.0      # [s] how long a process waits for its links to every endpoint it connects to


def wait_for_links(sess, n: int, timeout_s: float = LINK_WAIT_S) -> int:
    """Wait until ``sess`` is linked to ``n`` Zenoh peers or routers (at most ``timeout_s`` [s]),
    and return how many it has. ``zenoh.open`` can return before a slow link is made (Zenoh
    retries it in the background); until then the session's declarations reach that peer only
    through another one, and leave with it: a liveliness token seen only through a peer goes
    away when that peer dies (three sessions on loopback), so a process taking over from
    another would have the supervisor take the replaced one's death for its own. A session
    short of links after the wait goes on (Zenoh keeps trying) and says so on stderr."""
    t_end = time.monotonic() + timeout_s
    while True:
        have = len(list(sess.info.peers_zid())) + len(list(sess.info.routers_zid()))
        if have >= n or time.monotonic() > t_end:
            break
        time.sleep(0.01)
    if have < n:
        print(f"zenoh: linked to {have} of the {n} endpoints given after {timeout_s:.0f} s; "
              f"going on, zenoh keeps trying", file=sys.stderr, flush=True)
    return have


def token_session(connect: list[str], mode: str = "peer", key: bytes = b"", lease_s: float | None = None):
    """A session for a liveliness token alone: linked to ``connect`` only (the supervisor's or
    the router's endpoint), listening on nothing and gossiping nothing, so no other process
    links to it, with the link lease ``lease_s`` [s]. The supervisor (or the router) then
    drops the token when it hears nothing from this session for ``lease_s``, and no busy peer
    can close its link for it: the short lease is kept between two processes (the recorder's,
    docs/interfaces.md, Deadlines)."""
    import zenoh
    conf = zenoh_config(None, connect, "client" if mode == "client" else "peer", key, lease_s)
    if mode != "client":
        conf.insert_json5("listen/endpoints", "[]")
        conf.insert_json5("scouting/gossip/enabled", "false")
    return zenoh.open(conf)


def route(listen: list[str], connect: list[str] | None = None, key: bytes = b"") -> int:
    """A Zenoh router in this process until SIGTERM/SIGINT: the hub that client-mode processes
    on other hosts connect to (``python -m spinehil.hil.realtime router --listen tcp/0.0.0.0:7447``);
    ``connect``: other routers (one per site). It routes every key; it runs no node."""
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    with session(listen, connect, "router", key) as s:
        print(json.dumps({"router": str(s.zid()), "listen": listen, "connect": connect or []}), flush=True)
        stop.wait()
    return 0


def new_key_file(path: str | Path) -> bytes:
    """Write a fresh run key (32 hexadecimal characters) to ``path``, readable by its owner
    only (mode 0600), and return it."""
    key = os.urandom(16).hex().encode()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.write(fd, key)
    os.close(fd)
    return key


def read_key(path: str | Path | None) -> bytes:
    """The run key: the file's bytes without surrounding whitespace; no file given -> b""
    (no authentication). InputError when the file cannot be read."""
    if not path:
        return b""
    try:
        return Path(path).read_bytes().strip()
    except OSError as exc:
        raise InputError(f"{path}: cannot read the run key: {exc}") from None
