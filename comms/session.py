"""Zenoh sessions built from explicit arguments: mode, endpoints, no multicast scouting, loopback default.

Every process of a distributed run opens its one session here. The world server is the run's
router and listens on the run's endpoint. Each other host runs one router of its own (the host
supervisor's session), which listens on its loopback for that host's agents and connects to the
world's router; the coordinator, the agents and any outside observer are clients. Nothing is left to
Zenoh's defaults that could reach beyond what was asked: multicast and gossip scouting are off, and a
session listens only where told.

Links between routers (the ones that cross a network) use an explicit lease: a router that hears
nothing from its peer for LEASE_MS declares the link dead, and with it that peer's liveliness
tokens, so the world stops waiting for a cut-off host's agents after about that long. A host router
keeps trying to reach the world for as long as it runs, so a healed link rejoins by itself.
"""

from __future__ import annotations

import ipaddress
import json
import os
import socket
import time
from collections.abc import Sequence

import zenoh

from comms.secure import Credentials, tls_config, tls_endpoint

MODES = ("peer", "client", "router")
LOOPBACK = "127.0.0.1"
DEFAULT_PORT = 7447  # Zenoh's usual port; runs pick a free one unless told
# Zenoh's default lease is 10 s: a partition would hold the world's clock that long. 3 s with 4
# keep-alives per lease (one every 750 ms) notices a dead link in about 3 s, yet a process whose
# threads are starved by a busy 2-core machine for a second does not lose its link.
LEASE_MS = 3000
KEEP_ALIVE = 4
# How often a router retries a lost link: quickly at first, then at most once a second.
RETRY = {"period_init_ms": 200, "period_max_ms": 1000, "period_increase_factor": 2}
# Zenoh sends a message of 3 KB or more between two processes of one host through shared memory,
# from a 16 MB pool in /dev/shm per process that sends one, mapped by every process it reaches
# (the world's router and the coordinator map every pool of the run). A run's messages are capped
# at 256 KB (comms.messages.DEFAULT_MAX_BYTES), where copying them costs less than the pool does:
# with it off, 40 UGVs on 250x250 ran at 7.99-8.25 ticks/s distributed against 6.36-6.69 with it,
# held no 700 MB of RAM in /dev/shm and no 1 GB coordinator, and left nothing there after the run;
# paper-ugv's whole run took 0.1-0.8 s less (docs/performance-log.md, A seventeenth pass). Across
# machines it never applied.
SHARED_MEMORY = False


def loopback_endpoint(port: int) -> str:
    return f"tcp/{LOOPBACK}:{port}"


def free_port(host: str = LOOPBACK) -> int:
    """A TCP port that was free a moment ago (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def wait_listening(port: int, timeout_s: float, host: str = LOOPBACK) -> bool:
    """Whether something listens on TCP `port` within `timeout_s` (tried every 0.1 s)."""
    deadline = time.monotonic() + timeout_s
    while True:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            if s.connect_ex((host, port)) == 0:
                return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.1)


class EndpointError(ValueError):
    """An endpoint that is not tcp/HOST:PORT or tls/HOST:PORT (a --listen or --connect value)."""


def endpoint_address(endpoint: str) -> tuple[str, int]:
    """("127.0.0.1", 7447) from "tcp/127.0.0.1:7447" (or tls/); EndpointError for anything else."""
    proto, sep, rest = endpoint.partition("/")
    host, colon, port = rest.rpartition(":")
    if proto not in ("tcp", "tls") or not sep or not colon or not host or not port.isdigit():
        raise EndpointError(f"expected an endpoint like tcp/127.0.0.1:7447, got {endpoint!r}")
    return host.strip("[]"), int(port)


def is_loopback(endpoint: str) -> bool:
    """Whether an endpoint listens (or connects) only on this machine's loopback."""
    host, _ = endpoint_address(endpoint)
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve anywhere
        return False


def make_config(
    mode: str = "client",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    connect_timeout_ms: int = 10_000,
    secure: Credentials | None = None,
    acl: dict | None = None,
    shared_memory: bool = SHARED_MEMORY,
) -> zenoh.Config:
    """A zenoh.Config that does exactly what the arguments say, and no scouting.

    `connect_timeout_ms` -1 means keep trying for ever (a host router waiting for its world).
    With `secure`, every endpoint is tls/ with mutual authentication by those credentials; `acl`
    is a router's access_control section (comms.secure.access_control). `shared_memory` keeps
    Zenoh's shared-memory transport on, as Zenoh's own default has it (`vpm bench shm` measures
    it); a run's sessions have it off (see SHARED_MEMORY)."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    for endpoint in (*listen, *connect):
        endpoint_address(endpoint)
    if secure is not None:
        listen = [tls_endpoint(e) for e in listen]
        connect = [tls_endpoint(e) for e in connect]
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    if not shared_memory:
        conf.insert_json5("transport/shared_memory/enabled", "false")
    if connect:  # keep trying, briskly, for a while: the router may be starting beside us
        conf.insert_json5("connect/timeout_ms", json.dumps(connect_timeout_ms))
        # A client tries every 50 ms at most: a run's processes start at once, and the world
        # listens last (its zygote prepares first). Backing off to 250 ms, the coordinator, up
        # first, connected up to 0.25 s after the world listened, and tick 0 waited for it. A
        # refused connect on loopback costs a few microseconds.
        retry = {"period_init_ms": 25, "period_max_ms": 50, "period_increase_factor": 2}
        conf.insert_json5("connect/retry", json.dumps(RETRY if mode == "router" else retry))
    if mode != "client":
        # How long open() waits for scouting to find other nodes (500 ms by default): with
        # scouting off there are none to find, and it was a third of a run's start-up.
        conf.insert_json5("scouting/delay", "0")
    if mode == "router":
        conf.insert_json5("transport/link/tx/lease", json.dumps(LEASE_MS))
        conf.insert_json5("transport/link/tx/keep_alive", json.dumps(KEEP_ALIVE))
    if secure is not None:
        conf.insert_json5("transport/link/tls", json.dumps(tls_config(secure)))
    if acl is not None:
        conf.insert_json5("access_control", json.dumps(acl))
    return conf


def open_session(
    mode: str = "client",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    connect_timeout_ms: int = 10_000,
    secure: Credentials | None = None,
    acl: dict | None = None,
) -> zenoh.Session:
    """Open a session; the caller closes it (use `with`).

    With RUST_LOG set, Zenoh's own log goes to stderr (e.g. RUST_LOG=zenoh::net::routing::
    interceptor::access_control=trace shows every access-control decision, denials included)."""
    if os.environ.get("RUST_LOG"):
        zenoh.try_init_log_from_env()
    return zenoh.open(make_config(mode, listen, connect, connect_timeout_ms, secure, acl))


def open_router(
    endpoint: str = f"tcp/{LOOPBACK}:{DEFAULT_PORT}",
    secure: Credentials | None = None,
    acl: dict | None = None,
) -> zenoh.Session:
    """The run's hub: a router listening on `endpoint` (the world server's session)."""
    return open_session("router", listen=[endpoint], secure=secure, acl=acl)


def open_host_router(
    listen: str, world: str, secure: Credentials | None = None, acl: dict | None = None
) -> zenoh.Session:
    """A host's router: listens on `listen` (its loopback) for the host's agents, and connects to
    the world's router at `world`, retrying for as long as it lives."""
    return open_session(
        "router", listen=[listen], connect=[world], connect_timeout_ms=-1, secure=secure, acl=acl
    )


def open_client(
    endpoint: str = f"tcp/{LOOPBACK}:{DEFAULT_PORT}",
    connect_timeout_ms: int = 10_000,
    secure: Credentials | None = None,
) -> zenoh.Session:
    """A client of the run's hub at `endpoint`."""
    return open_session(
        "client", connect=[endpoint], connect_timeout_ms=connect_timeout_ms, secure=secure
    )
