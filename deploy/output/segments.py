"""A distributed run's recording as segments that survive the coordinator's crash.

An `.rrd` cannot be appended to, and one torn by a kill -9 is not whole. So the coordinator
records into DIR/segments/: each segment is an `.rrd` of a stretch of ticks, written under the
run's one recording id, and sealed when its stretch is done by a small `.meta` file beside it (the
segment's per-tick latencies and the coordinator's counters at its end). A segment without its
`.meta` was being written when the coordinator died: it is thrown away, and its ticks are
recorded again from what the world and the agents kept for them (they keep it until the
coordinator says, with an Ack, that it is sealed). When the run is over the sealed segments are
merged into DIR/run.rrd (deploy.output.net.merge: files with one recording id are one recording)
and removed.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import msgpack

log = logging.getLogger(__name__)

SEGMENTS_DIR = "segments"
META_VERSION = 1


def segment_path(directory: Path, first: int) -> Path:
    """Where the segment whose first tick is `first` is recorded."""
    return directory / f"seg-{first:09d}.rrd"


@dataclass
class Sealed:
    """What the sealed segments hold, together: the ticks 1..`last`, their latencies in order,
    and the coordinator's counters as they were at the end of the last one."""

    last: int = 0
    per_tick: list[float] = field(default_factory=list)
    counters: dict = field(default_factory=dict)
    paths: list[Path] = field(default_factory=list)


def seal(rrd: Path, first: int, last: int, per_tick: list[float], counters: dict) -> None:
    """Seal a finished segment: its `.meta` is written to a temporary name and renamed, so it
    exists whole or not at all. The `.rrd` must be closed (flushed) before."""
    meta = rrd.with_suffix(".meta")
    tmp = meta.with_suffix(".meta.tmp")
    body = {"version": META_VERSION, "first": first, "last": last, "per_tick": per_tick}
    tmp.write_bytes(msgpack.packb({**body, "counters": counters}, use_bin_type=True))
    os.replace(tmp, meta)


def load_sealed(directory: Path) -> Sealed:
    """The sealed segments of `directory` that follow on from tick 1 without a gap; every other
    file there (a segment cut short, a stray) is removed."""
    found = Sealed()
    if not directory.is_dir():
        return found
    keep: set[Path] = set()
    for meta in sorted(directory.glob("seg-*.meta")):
        rrd = meta.with_suffix(".rrd")
        try:
            data = msgpack.unpackb(meta.read_bytes(), raw=False)
            ok = (
                data["version"] == META_VERSION
                and data["first"] == found.last + 1
                and data["last"] - data["first"] + 1 == len(data["per_tick"])
                and rrd.is_file()
            )
        except (OSError, ValueError, KeyError, TypeError, msgpack.UnpackException) as e:
            log.warning("segment %s is unreadable (%s): recording its ticks again", meta, e)
            break
        if not ok:
            log.warning("segment %s does not follow tick %d: recording again", meta, found.last)
            break
        found.last = data["last"]
        found.per_tick.extend(float(x) for x in data["per_tick"])
        found.counters = data["counters"]
        found.paths.append(rrd)
        keep |= {meta, rrd}
    for path in directory.iterdir():
        if path not in keep:
            log.info("removing %s: not part of the sealed recording", path.name)
            path.unlink()
    return found
