"""Timelines of a distributed run's tick loop (`vpm run --trace`; docs/distributed.md, Tracing).

A traced process marks the moments of its loop, each with its tick, an agent's name where one
is concerned, and the time on its host's monotonic clock: the world publishing an observation and
taking a command, an agent taking its observation, stepping, saving and sending. `write` puts
them in FOLDER/NAME-PID.json when the process ends (a process killed outright leaves none);
deploy/output/trace.py turns the folders of every host into a breakdown and a trace for Perfetto.

Tracing is on in a process whose environment names a folder in VPM_TRACE when it calls `start`.
Off, a mark costs its call site one attribute read (`if trace.ON:`). Durations are taken on one
process's clock, or between two processes of one host; each file also holds its host's wall
clock beside the monotonic one, which places the hosts of a run on one timeline only as well as
their clocks agree.
"""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path

TRACE_ENV = "VPM_TRACE"  # a folder: each traced process writes NAME-PID.json there
TRACE_DIR = "trace"  # that folder, in a run folder
HOST_ENV = "VPM_TRACE_HOST"  # the host's name in a trace (default: the machine's hostname)
MAX_MARKS = 1_000_000  # per process (about 60 MB as Python tuples); later marks are dropped
FORMAT = 1

ON = False
_marks: list[tuple[int, str, int, str]] = []
_name = ""
_folder: Path | None = None
_dropped = 0


def start(name: str) -> bool:
    """Trace this process as `name` if VPM_TRACE names a folder; returns whether it does."""
    global ON, _name, _folder, _dropped
    folder = os.environ.get(TRACE_ENV)
    if not folder:
        return False
    _folder, _name, _dropped = Path(folder), name, 0
    _marks.clear()
    ON = True
    return True


def mark(what: str, tick: int, agent: str = "") -> None:
    """Note that `what` happened now, at `tick` (for `agent`, where one is concerned). Call it
    under `if trace.ON:`."""
    global _dropped
    if len(_marks) < MAX_MARKS:
        _marks.append((time.monotonic_ns(), what, tick, agent))
    else:
        _dropped += 1


def write() -> Path | None:
    """Write this process's marks to FOLDER/NAME-PID.json and stop tracing; None if it was not
    traced."""
    global ON
    if not ON or _folder is None:
        return None
    ON = False
    _folder.mkdir(parents=True, exist_ok=True)
    path = _folder / f"{_name}-{os.getpid()}.json"
    data = {
        "format": FORMAT,
        "name": _name,
        "pid": os.getpid(),
        "host": os.environ.get(HOST_ENV) or socket.gethostname(),
        # One moment on both clocks: where the monotonic clock's zero lies in wall-clock time.
        "wall_ns": time.time_ns(),
        "monotonic_ns": time.monotonic_ns(),
        "dropped": _dropped,
        "marks": [list(m) for m in _marks],
    }
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, separators=(",", ":")))
    tmp.replace(path)
    _marks.clear()
    return path
