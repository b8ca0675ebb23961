"""The relay from an emulated host's loopback to this machine's: bytes both ways, then closed."""

from __future__ import annotations

import socket
import threading

import pytest

from deploy.runtime.relay import Relay


@pytest.fixture
def echo():
    """A server here that upper-cases what it gets, one connection at a time."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(4)

    def serve() -> None:
        while True:
            try:
                conn, _ = server.accept()
            except OSError:
                return
            with conn:
                while data := conn.recv(4096):
                    conn.sendall(data.upper())

    threading.Thread(target=serve, daemon=True).start()
    yield server.getsockname()
    server.close()


@pytest.mark.timeout(30)
def test_connections_to_the_relay_reach_the_target_both_ways(echo):
    entered = []
    with Relay(lambda: entered.append(threading.current_thread().name), echo) as relay:
        assert entered == ["relay-listen"]  # only the thread that makes the socket moves
        for word in (b"tick", b"x" * 200_000):
            with socket.create_connection(("127.0.0.1", relay.port), timeout=10) as c:
                c.sendall(word)
                c.shutdown(socket.SHUT_WR)
                got = b""
                while chunk := c.recv(65536):
                    got += chunk
            assert got == word.upper()
    with pytest.raises(OSError):  # closed: nothing listens any more
        socket.create_connection(("127.0.0.1", relay.port), timeout=2)


def test_a_namespace_that_cannot_be_entered_fails_start():
    def enter() -> None:
        raise PermissionError("no such namespace")

    with pytest.raises(PermissionError):
        Relay(enter, ("127.0.0.1", 9)).start()
