"""Zenoh sessions from explicit arguments: real sessions on loopback, multicast scouting off."""

from __future__ import annotations

import json
import time

import pytest

from comms.session import (
    EndpointError,
    endpoint_address,
    free_port,
    loopback_endpoint,
    make_config,
    open_client,
    open_router,
    open_session,
    wait_listening,
)


def _get(conf, key):
    return json.loads(conf.get_json(key))


def test_config_says_exactly_what_was_asked():
    conf = make_config("client", connect=["tcp/127.0.0.1:7448"])
    assert _get(conf, "mode") == "client"
    assert _get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7448"]
    assert _get(conf, "listen/endpoints") == []
    assert _get(conf, "scouting/multicast/enabled") is False
    assert _get(conf, "scouting/gossip/enabled") is False


@pytest.mark.parametrize("mode", ["peer", "client", "router"])
def test_shared_memory_is_off_unless_asked_for(mode):
    listen = [loopback_endpoint(7449)] if mode != "client" else []
    assert _get(make_config(mode, listen=listen), "transport/shared_memory/enabled") is False
    on = make_config(mode, listen=listen, shared_memory=True)
    assert _get(on, "transport/shared_memory/enabled") is True


@pytest.mark.parametrize("mode", ["peer", "client", "router"])
def test_multicast_is_off_in_every_mode(mode):
    conf = make_config(mode, listen=[loopback_endpoint(7449)] if mode != "client" else [])
    assert _get(conf, "scouting/multicast/enabled") is False


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="mode"):
        make_config("broker")
    with pytest.raises(EndpointError, match="endpoint"):
        make_config("peer", listen=["udp/1.2.3.4"])
    assert endpoint_address("tcp/127.0.0.1:7447") == ("127.0.0.1", 7447)
    with pytest.raises(EndpointError):
        endpoint_address("tcp/127.0.0.1")


@pytest.mark.timeout(60)
def test_router_and_client_talk_on_loopback():
    endpoint = loopback_endpoint(free_port())
    with open_router(endpoint) as router, open_client(endpoint) as client:
        got = []
        sub = router.declare_subscriber("vpm/test/**", lambda s: got.append(s.payload.to_bytes()))
        time.sleep(0.2)
        client.put("vpm/test/a", b"hello")
        deadline = time.monotonic() + 5
        while not got and time.monotonic() < deadline:
            time.sleep(0.01)
        sub.undeclare()
    assert got == [b"hello"]


@pytest.mark.timeout(60)
def test_two_peers_on_explicit_endpoints():
    a, b = loopback_endpoint(free_port()), loopback_endpoint(free_port())
    with (
        open_session("peer", listen=[a]) as pa,
        open_session("peer", listen=[b], connect=[a]) as pb,
    ):
        got = []
        sub = pa.declare_subscriber("vpm/test/p", lambda s: got.append(s.payload.to_bytes()))
        time.sleep(0.3)
        pb.put("vpm/test/p", b"x")
        deadline = time.monotonic() + 5
        while not got and time.monotonic() < deadline:
            time.sleep(0.01)
        sub.undeclare()
    assert got == [b"x"]


@pytest.mark.timeout(60)
def test_client_without_router_fails_fast():
    with pytest.raises(Exception):  # noqa: B017  (zenoh raises its own ZError)
        open_client(loopback_endpoint(free_port()), connect_timeout_ms=300)


def test_wait_listening_sees_a_listener_and_gives_up_on_none():
    import socket

    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(1)
        assert wait_listening(server.getsockname()[1], 2.0)
    assert not wait_listening(free_port(), 0.3)
