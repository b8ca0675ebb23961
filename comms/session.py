"""Zenoh sessions built from explicit arguments: mode, endpoints, no multicast scouting, loopback default.

Every process of a distributed run opens its one session here. The world server is the router and
listens on the run's endpoint; the coordinator, the agents and any outside observer are clients
that connect to it. Nothing is left to Zenoh's defaults that could reach beyond what was asked:
multicast and gossip scouting are off, and a session listens only where told.
"""

from __future__ import annotations

import json
import socket
from collections.abc import Sequence

import zenoh

MODES = ("peer", "client", "router")
LOOPBACK = "127.0.0.1"
DEFAULT_PORT = 7447  # Zenoh's usual port; runs pick a free one unless told


def loopback_endpoint(port: int) -> str:
    return f"tcp/{LOOPBACK}:{port}"


def free_port(host: str = LOOPBACK) -> int:
    """A TCP port that was free a moment ago (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def endpoint_address(endpoint: str) -> tuple[str, int]:
    """("127.0.0.1", 7447) from "tcp/127.0.0.1:7447"; ValueError for anything but tcp/HOST:PORT."""
    proto, sep, rest = endpoint.partition("/")
    host, colon, port = rest.rpartition(":")
    if proto != "tcp" or not sep or not colon or not host or not port.isdigit():
        raise ValueError(f"expected an endpoint like tcp/127.0.0.1:7447, got {endpoint!r}")
    return host.strip("[]"), int(port)


def make_config(
    mode: str = "client",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    connect_timeout_ms: int = 10_000,
) -> zenoh.Config:
    """A zenoh.Config that does exactly what the arguments say, and no scouting."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    for endpoint in (*listen, *connect):
        endpoint_address(endpoint)
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    if connect:  # keep trying, briskly, for a while: the router may be starting beside us
        conf.insert_json5("connect/timeout_ms", json.dumps(connect_timeout_ms))
        retry = {"period_init_ms": 50, "period_max_ms": 250, "period_increase_factor": 2}
        conf.insert_json5("connect/retry", json.dumps(retry))
    return conf


def open_session(
    mode: str = "client",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    connect_timeout_ms: int = 10_000,
) -> zenoh.Session:
    """Open a session; the caller closes it (use `with`)."""
    return zenoh.open(make_config(mode, listen, connect, connect_timeout_ms))


def open_router(endpoint: str = f"tcp/{LOOPBACK}:{DEFAULT_PORT}") -> zenoh.Session:
    """The run's hub: a router listening on `endpoint` (the world server's session)."""
    return open_session("router", listen=[endpoint])


def open_client(
    endpoint: str = f"tcp/{LOOPBACK}:{DEFAULT_PORT}", connect_timeout_ms: int = 10_000
) -> zenoh.Session:
    """A client of the run's hub at `endpoint`."""
    return open_session("client", connect=[endpoint], connect_timeout_ms=connect_timeout_ms)
