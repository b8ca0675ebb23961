"""A watcher of a run's clock: a plain Zenoh client that prints `tick N` for every world report.

`vpm emulate` starts one inside the world's emulated host, so the emulator (in the root network
namespace, with no route to the emulated subnet) learns the world's tick through a pipe and can
carry out faults scheduled in ticks. It only listens: it declares no liveliness token, so the world
neither waits for it nor counts it.
"""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from comms.keys import Keys
from comms.messages import TickReport
from comms.secure import OBSERVER, Credentials
from comms.session import open_client
from comms.transport import Receiver

READY = "ready"


def watch(endpoint: str, run: str, ticks: int, secure: Credentials | None = None) -> int:
    with open_client(endpoint, connect_timeout_ms=60_000, secure=secure) as session:
        reports = Receiver(session, Keys(run).metrics, TickReport)
        print(READY, flush=True)
        try:
            last = 0
            while last < ticks:
                got = reports.recv(1.0)
                if got is not None and got[1].tick > last:
                    last = got[1].tick
                    print(f"tick {last}", flush=True)
        finally:
            reports.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.runtime.watch")
    parser.add_argument("--endpoint", required=True)
    parser.add_argument("--run", required=True)
    parser.add_argument("--ticks", required=True, type=int)
    parser.add_argument("--secure", type=Path, help="the run's certificates: watch as `observer`")
    args = parser.parse_args(argv)
    secure = Credentials(args.secure, OBSERVER) if args.secure else None
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    try:
        return watch(args.endpoint, args.run, args.ticks, secure)
    except BrokenPipeError:  # the emulator is gone
        return 0


if __name__ == "__main__":
    sys.exit(main())
