"""`vpm bench shm`: what Zenoh's shared memory does for this project's messages on one host.

Zenoh (1.10, as measured) puts messages of 3072 bytes or more between two processes of one host
through shared memory on its own (`transport/shared_memory`, on by Zenoh's default; a run's
sessions turn it off: comms.session.SHARED_MEMORY), and a sender may also put a shared-memory
buffer of its own making (`zenoh.shm`). A router (as the world's session) puts payloads to a
client in another process (as an agent's or the coordinator's), which takes each out as bytes (as
the codec needs them) and answers with its length and whether it came through shared memory.
Three ways, per payload size: `off` (the sessions as a run opens them), `zenoh` (Zenoh's default,
shared memory on in both sessions) and `buffer` (on, and the sender copies each payload into a
shared-memory buffer and puts that). Printed as JSON: the median round trip, the sender's CPU per
message and the share of payloads that came through shared memory (after a few untimed ones: Zenoh
makes its pool at first need), then each way's round trip over `off`'s. Two processes trading one
payload at a time reuse the first pages of one pool; a 40-UGV run's 43 processes walked through 43
pools and faulted each into several processes, which is why runs have it off
(docs/performance-log.md, A seventeenth pass) though this bench favours it.
The sizes bracket what a run sends: a paper-ugv report is about 3 KB, and the largest message of a
40-UGV run on 250x250 (a report) about 14 KB (docs/performance-log.md, A sixth pass).

Figures, never asserted (a test runs it small, as a smoke test).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

import zenoh

from comms.session import free_port, loopback_endpoint, make_config
from comms.transport import Channel

SIZES = (3_000, 14_000, 100_000, 300_000, 3_000_000)
ROUNDS = 200
WARM_UP = 20  # round trips of each size before the timed ones
WAYS = ("off", "zenoh", "buffer")
_DATA, _ACK, _ALIVE = "vpm-bench/shm/data", "vpm-bench/shm/ack", "vpm-bench/shm/alive"
_POOL = 64 << 20  # the sender's own shared-memory pool, enough for a few of the largest payloads
WAIT_S = 30.0  # for the echo process to come up, or for the next message either way


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rounds", type=int, default=ROUNDS, help="round trips per size and way")


def _config(mode: str, endpoint: str, way: str) -> zenoh.Config:
    on = way != "off"
    if mode == "router":
        return make_config(mode, listen=[endpoint], shared_memory=on)
    return make_config(mode, connect=[endpoint], shared_memory=on)


class _Arrivals(Channel):
    """What the echo keeps of each payload: (its length, whether it came through shared memory),
    taken out as bytes first, as the codec would take it."""

    def on_sample(self, sample: zenoh.Sample) -> None:
        as_shm = getattr(sample.payload, "as_shm", None)  # zenoh-python builds without shm lack it
        arrived = len(sample.payload.to_bytes()), as_shm is not None and as_shm() is not None
        self._queue.put_nowait(arrived)


def _echo(endpoint: str, way: str) -> int:
    """The receiving side: answer each payload with "LENGTH SHM" (SHM 1 if it came through
    shared memory); stop at a one-byte payload, or when none comes for WAIT_S."""
    data = _Arrivals()
    with zenoh.open(_config("client", endpoint, way)) as session:
        session.declare_subscriber(_DATA, data.on_sample)
        ack = session.declare_publisher(_ACK)
        session.liveliness().declare_token(_ALIVE)
        while (got := data.get(WAIT_S)) is not None and got[0] > 1:
            ack.put(f"{got[0]} {int(got[1])}".encode())
    return 0


def _round_trip(pub, acks: Channel, provider, data: bytes) -> bool:
    """Put `data` (through a buffer of `provider`'s, if one is given) and wait for the echo's
    answer; whether it came through shared memory."""
    if provider is not None:
        buf = provider.alloc(len(data), zenoh.shm.BlockOn(zenoh.shm.GarbageCollect()))
        buf[0 : len(data)] = data  # the encoder's bytes, copied in once
        pub.put(buf)
    else:
        pub.put(data)
    answer = acks.get(WAIT_S)
    if answer is None:
        raise RuntimeError("the echo process stopped answering")
    length, shm = answer[1].split()
    if int(length) != len(data):
        raise RuntimeError(f"{len(data)} bytes sent, {int(length)} received")
    return shm == b"1"


def _one_way(way: str, sizes: tuple[int, ...], rounds: int) -> dict[str, dict[str, float]]:
    endpoint = loopback_endpoint(free_port())
    with zenoh.open(_config("router", endpoint, way)) as session:
        up, acks = Channel(), Channel()  # as this project's receivers take messages in
        session.liveliness().declare_subscriber(_ALIVE, up.on_sample, history=True)
        session.declare_subscriber(_ACK, acks.on_sample)
        pub = session.declare_publisher(_DATA)
        echo = subprocess.Popen([sys.executable, "-m", "deploy.bench.shm", "--echo", endpoint, way])
        try:
            if up.get(WAIT_S) is None:
                raise RuntimeError("the echo process did not come up")
            provider = zenoh.shm.ShmProvider.default_backend(_POOL) if way == "buffer" else None
            figures = {}
            for size in sizes:
                data = os.urandom(size)
                for _ in range(WARM_UP):  # Zenoh makes its shared-memory pool at first need
                    _round_trip(pub, acks, provider, data)
                times, through_shm = [], 0
                cpu = time.process_time()
                for _ in range(rounds):
                    t0 = time.perf_counter()
                    shm = _round_trip(pub, acks, provider, data)
                    times.append(time.perf_counter() - t0)
                    through_shm += shm
                figures[str(size)] = {
                    "round_trip_us": round(1e6 * statistics.median(times)),
                    "sender_cpu_us": round(1e6 * (time.process_time() - cpu) / rounds),
                    "through_shm": round(through_shm / rounds, 2),
                }
            pub.put(b"x")
        finally:
            try:
                echo.wait(10)
            except subprocess.TimeoutExpired:
                echo.kill()
                echo.wait()
    return figures


def bench_shm(rounds: int = ROUNDS, sizes: tuple[int, ...] = SIZES) -> dict:
    figures: dict = {"benchmark": "shm", "rounds": rounds}
    for way in WAYS:
        try:
            figures[way] = _one_way(way, sizes, rounds)
        except zenoh.ZError as e:  # no shared memory here (a container without /dev/shm)
            figures[way] = f"unavailable: {e}"
    off = figures["off"]
    figures["round_trip_over_off"] = {
        way: {
            size: round(f["round_trip_us"] / off[size]["round_trip_us"], 2)
            for size, f in figures[way].items()
        }  # fmt: skip
        for way in WAYS[1:]
        if isinstance(figures[way], dict) and isinstance(off, dict)
    }
    return figures


if __name__ == "__main__":
    if sys.argv[1:2] == ["--echo"]:
        sys.exit(_echo(sys.argv[2], sys.argv[3]))
    import json

    print(json.dumps(bench_shm(), indent=2))
