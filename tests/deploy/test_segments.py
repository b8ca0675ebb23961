"""The recording in segments: what a restarted coordinator takes up, and the merged run.rrd."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import msgpack
import numpy as np

from comms.messages import Telemetry, TickReport
from deploy.output.diff import diff_runs
from deploy.output.net import merge
from deploy.output.recorder import Recorder
from deploy.output.segments import load_sealed, seal, segment_path


def _report(tick: int) -> TickReport:
    return TickReport(
        tick, tick / 100, np.array([[1, 1]], np.int32), None, np.zeros((4, 4), np.uint8), (),
        sent=tick, delivered=0, dropped_range=0, dropped_other=0,
    )  # fmt: skip


def _record(directory: Path, stretches: list[tuple[int, int]], sealed: int) -> Recorder:
    """Record the stretches of ticks, one segment each, sealing the first `sealed`."""
    occupancy = np.zeros((4, 4), bool)
    rec = Recorder(segment_path(directory, stretches[0][0]), "run-x", occupancy, ["ugv-0"], 2.0,
                   None)  # fmt: skip
    for k, (first, last) in enumerate(stretches):
        path = rec.path
        for tick in range(first, last + 1):
            rec.log_tick(_report(tick))
        if k + 1 < len(stretches):
            rec.rotate(segment_path(directory, last + 1))
        else:
            rec.close()
        assert path.stat().st_size > 0
        if k < sealed:
            per_tick = [t / 100 for t in range(first, last + 1)]
            seal(path, first, last, per_tick, {"received": last})
    return rec


def test_only_sealed_segments_from_tick_one_on_are_taken_up(tmp_path):
    _record(tmp_path, [(1, 5), (6, 9), (10, 12)], sealed=2)
    (tmp_path / "seg-000000010.meta.tmp").write_bytes(b"torn")
    found = load_sealed(tmp_path)
    assert found.last == 9 and found.per_tick == [t / 100 for t in range(1, 10)]
    assert found.counters == {"received": 9}
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "seg-000000001.meta", "seg-000000001.rrd", "seg-000000006.meta", "seg-000000006.rrd",
    ]  # fmt: skip
    # A gap (the first segment gone) makes the rest unusable: it all starts again.
    (tmp_path / "seg-000000001.meta").unlink()
    assert load_sealed(tmp_path).last == 0 and not list(tmp_path.iterdir())
    assert load_sealed(tmp_path / "none").last == 0


def test_sealed_segments_merge_into_one_recording(tmp_path):
    _record(tmp_path, [(1, 5), (6, 9)], sealed=2)
    found = load_sealed(tmp_path)
    out = tmp_path / "run.rrd"
    merge(found.paths, out)
    rerun = Path(sys.executable).with_name("rerun")
    env = {**os.environ, "RERUN_ANALYTICS": "0"}
    assert (
        subprocess.run([rerun, "rrd", "verify", out], env=env, capture_output=True).returncode == 0
    )
    listing = subprocess.run(
        [rerun, "rrd", "print", "-v", out], env=env, capture_output=True, text=True
    ).stdout
    column = "- /metrics/avg_latency - data columns: [/metrics/avg_latency@Scalars"
    rows = sum(int(line.split(" with ")[1].split()[0]) for line in listing.splitlines()
               if column in line)  # fmt: skip
    assert rows == 9


def _moving(tick: int) -> TickReport:
    """ugv-0 walks along the top row and back; ugv-1 holds still."""
    col = tick % 8 if tick % 16 < 8 else 7 - tick % 8
    return TickReport(
        tick, tick / 100, np.array([[0, col], [5, 5]], np.int32), None, np.zeros((8, 8), np.uint8),
        (), sent=tick, delivered=0, dropped_range=0, dropped_other=0,
    )  # fmt: skip


def _belief(tick: int) -> list[Telemetry]:
    still = np.full((2, 3, 2), 4, np.int32)  # ugv-1's belief never changes
    return [Telemetry("ugv-1", tick - 1, path=np.array([[5, 5]], np.int32), particles=still)]


def test_a_restarted_recorder_goes_on_as_if_it_had_not_stopped(tmp_path):
    """A coordinator restarted from a sealed segment makes a new Recorder that follows the
    state kept with the seal: the segments merged hold what one recorder of every tick holds
    (trails that reach back before the restart, and nothing unchanged logged again)."""
    occupancy = np.zeros((8, 8), bool)
    names = ["ugv-0", "ugv-1"]

    def recorder(path: Path) -> Recorder:
        return Recorder(path, "run-x", occupancy, names, 2.0, None, trail_ticks=20)

    one = recorder(tmp_path / "one.rrd")
    for tick in range(1, 31):
        one.log_tick(_moving(tick), _belief(tick))
    one.close()

    def restarted(name: str, keep_state: bool) -> Path:
        first = recorder(tmp_path / f"{name}-1.rrd")
        for tick in range(1, 13):
            first.log_tick(_moving(tick), _belief(tick))
        first.close()
        state = msgpack.unpackb(msgpack.packb(first.state(), use_bin_type=True), raw=False)
        then = recorder(tmp_path / f"{name}-13.rrd")
        then.follow(_moving(12), state if keep_state else None)
        for tick in range(13, 31):
            then.log_tick(_moving(tick), _belief(tick))
        then.close()
        merge([tmp_path / f"{name}-1.rrd", tmp_path / f"{name}-13.rrd"], tmp_path / f"{name}.rrd")
        return tmp_path / f"{name}.rrd"

    assert diff_runs(tmp_path / "one.rrd", restarted("kept", True)).same
    without = diff_runs(tmp_path / "one.rrd", restarted("lost", False))
    # (a trail cut short; what held still, and a clear of the links, logged again)
    assert without.entities == [
        "/comms/links", "/ugv/0/trail", "/ugv/1", "/ugv/1/belief", "/ugv/1/plan", "/ugv/1/trail",
        "/ugv/1/vision",
    ]  # fmt: skip
