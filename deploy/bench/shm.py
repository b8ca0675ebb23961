"""`vpm bench shm`: does Zenoh's shared memory pay for this project's messages?

A router (as the world's session) puts a payload to a client in another process (as an agent's
or the coordinator's session), which answers with one byte; the same payloads go once as plain
bytes and once through a shared-memory buffer (zenoh.shm, which the receiver maps instead of
reading the bytes off the socket), and says how many bytes it got. Printed as JSON, per payload size: the median round trip and
the sender's CPU per message, each way. The sizes bracket what a run sends: a paper-ugv report
is about 3 KB, and the largest message of a 40-UGV run on 250x250 (a report) about 14 KB
(docs/distributed.md, A sixth pass).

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
_DATA, _ACK, _ALIVE = "vpm-bench/shm/data", "vpm-bench/shm/ack", "vpm-bench/shm/alive"
_POOL = 64 << 20  # the sender's shared-memory pool, enough for a few of the largest payloads
WAIT_S = 30.0  # for the echo process to come up, or to answer


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rounds", type=int, default=ROUNDS, help="round trips per size and way")


def _config(mode: str, endpoint: str, shm: bool) -> zenoh.Config:
    if mode == "router":
        conf = make_config(mode, listen=[endpoint])
    else:
        conf = make_config(mode, connect=[endpoint])
    conf.insert_json5("transport/shared_memory/enabled", "true" if shm else "false")
    return conf


def _echo(endpoint: str, shm: bool) -> int:
    """The receiving side: take each payload out as bytes (as the codec needs it), answer with
    its length."""
    with zenoh.open(_config("client", endpoint, shm)) as session:
        data = session.declare_subscriber(_DATA, zenoh.handlers.FifoChannel(16))
        ack = session.declare_publisher(_ACK)
        session.liveliness().declare_token(_ALIVE)
        while (got := len(data.recv().payload.to_bytes())) > 1:  # one byte: the end
            ack.put(str(got).encode())
    return 0


def _one_way(shm: bool, sizes: tuple[int, ...], rounds: int) -> dict[str, dict[str, float]]:
    endpoint = loopback_endpoint(free_port())
    with zenoh.open(_config("router", endpoint, shm)) as session:
        up, acks = Channel(), Channel()  # as this project's receivers take messages in
        session.liveliness().declare_subscriber(_ALIVE, up.on_sample, history=True)
        session.declare_subscriber(_ACK, acks.on_sample)
        pub = session.declare_publisher(_DATA)
        echo = subprocess.Popen(
            [sys.executable, "-m", "deploy.bench.shm", "--echo", endpoint, str(int(shm))]
        )
        try:
            if up.get(WAIT_S) is None:
                raise RuntimeError("the echo process did not come up")
            provider = zenoh.shm.ShmProvider.default_backend(_POOL) if shm else None
            figures = {}
            for size in sizes:
                data = os.urandom(size)
                times = []
                cpu = time.process_time()
                for _ in range(rounds):
                    t0 = time.perf_counter()
                    if provider is not None:
                        buf = provider.alloc(size, zenoh.shm.BlockOn(zenoh.shm.GarbageCollect()))
                        buf[0:size] = data  # the encoder's bytes, copied in once
                        pub.put(buf)
                    else:
                        pub.put(data)
                    answer = acks.get(WAIT_S)
                    if answer is None:
                        raise RuntimeError("the echo process stopped answering")
                    if answer[1] != str(size).encode():
                        raise RuntimeError(f"{size} bytes sent, {answer[1]!r} received")
                    times.append(time.perf_counter() - t0)
                figures[str(size)] = {
                    "round_trip_us": round(1e6 * statistics.median(times)),
                    "sender_cpu_us": round(1e6 * (time.process_time() - cpu) / rounds),
                }
            pub.put(b"x")
            echo.wait(10)
        finally:
            if echo.poll() is None:
                echo.kill()
                echo.wait()
    return figures


def bench_shm(rounds: int = ROUNDS, sizes: tuple[int, ...] = SIZES) -> dict:
    figures: dict = {"benchmark": "shm", "rounds": rounds}
    figures["plain"] = _one_way(False, sizes, rounds)
    try:
        figures["shm"] = _one_way(True, sizes, rounds)
    except zenoh.ZError as e:  # no shared memory on this machine (a container without /dev/shm)
        figures["shm"] = f"unavailable: {e}"
        return figures
    figures["shm_over_plain_round_trip"] = {
        size: round(figures["shm"][size]["round_trip_us"] / plain["round_trip_us"], 2)
        for size, plain in figures["plain"].items()
    }
    return figures


if __name__ == "__main__":
    if sys.argv[1:2] == ["--echo"]:
        sys.exit(_echo(sys.argv[2], sys.argv[3] == "1"))
    import json

    print(json.dumps(bench_shm(), indent=2))
