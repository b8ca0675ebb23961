"""A TCP relay from inside an emulated host's network namespace to this machine's loopback.

`vpm emulate --view` streams the recording to a Rerun viewer on this machine, but the coordinator
runs on h0, whose loopback is its own and whose bridge reaches nothing outside the emulation. The
relay listens on h0's loopback and carries each connection, byte for byte, to the viewer's port
here: the listening socket is made by a thread that has entered h0's namespace (a namespace is a
thread's, on Linux), and every connection onwards by threads that never left this one.
"""

from __future__ import annotations

import contextlib
import socket
import threading
from collections.abc import Callable

CHUNK = 1 << 16


class Relay:
    """Listens on 127.0.0.1:<port> where `enter` puts a thread, forwards to `target` from here.
    `start()` returns the port; `close()` stops it and every connection (idempotent)."""

    def __init__(self, enter: Callable[[], None], target: tuple[str, int]) -> None:
        self.enter = enter
        self.target = target
        self.port: int | None = None
        self._listener: socket.socket | None = None
        self._sockets: list[socket.socket] = []
        self._lock = threading.Lock()
        self._closed = False

    def start(self) -> int:
        made: list[socket.socket | BaseException] = []

        def listen_there() -> None:
            try:
                self.enter()  # this thread only: it ends once the socket is made
                s = socket.socket()
                s.bind(("127.0.0.1", 0))
                s.listen(8)
                made.append(s)
            except BaseException as e:  # noqa: BLE001  (raised below, in the caller's thread)
                made.append(e)

        maker = threading.Thread(target=listen_there, name="relay-listen")
        maker.start()
        maker.join()
        if isinstance(made[0], BaseException):
            raise made[0]
        self._listener = made[0]
        self.port = self._listener.getsockname()[1]
        threading.Thread(target=self._accept, name="relay-accept", daemon=True).start()
        return self.port

    def _accept(self) -> None:
        while True:
            try:
                inside, _ = self._listener.accept()
            except OSError:  # closed
                return
            try:
                outside = socket.create_connection(self.target, timeout=10)
            except OSError:
                inside.close()  # no viewer: the coordinator's stream reconnects or gives up
                continue
            outside.settimeout(None)
            with self._lock:
                if self._closed:
                    inside.close()
                    outside.close()
                    return
                self._sockets += [inside, outside]
            for a, b in ((inside, outside), (outside, inside)):
                threading.Thread(target=_pump, args=(a, b), name="relay-pump", daemon=True).start()

    def close(self) -> None:
        with self._lock:
            self._closed = True
            sockets, self._sockets = self._sockets, []
        if self._listener is not None:
            with contextlib.suppress(OSError):
                self._listener.shutdown(socket.SHUT_RDWR)
            self._listener.close()
        for s in sockets:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()

    def __enter__(self) -> Relay:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _pump(source: socket.socket, sink: socket.socket) -> None:
    """Copy until either side ends, then end the other side's writing."""
    try:
        while data := source.recv(CHUNK):
            sink.sendall(data)
    except OSError:
        pass
    finally:
        with contextlib.suppress(OSError):
            sink.shutdown(socket.SHUT_WR)
