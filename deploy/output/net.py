"""Per-host network traffic of an emulated run, recorded beside the run's own recording.

The coordinator records the run from inside the world's host and cannot see other hosts'
interfaces, so the emulator writes the bytes each host sent and received per tick to a second
`.rrd` with the run's recording id, and merges it into `run.rrd` when the run is over (Rerun opens
files with one recording id as one recording, and `rerun rrd merge` joins them). It also sends
the default layout again, with a network plot added, so the merged recording opens with it.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import rerun as rr

from deploy.output.layout import blueprint


def rerun_binary() -> str | None:
    """The `rerun` viewer that came with the rerun-sdk package (next to this Python), or on PATH."""
    beside = Path(sys.executable).with_name("rerun")
    return str(beside) if beside.is_file() else shutil.which("rerun")


def rerun_rrd(*args: str | Path, timeout_s: float) -> subprocess.CompletedProcess:
    """`rerun rrd ARGS`, its output captured (as text) and Rerun's analytics off. Raises
    RuntimeError, saying why, when the rerun binary is missing, cannot start, or runs past
    `timeout_s`; its exit code is the caller's to judge."""
    viewer = rerun_binary()
    if viewer is None:
        raise RuntimeError("the rerun binary (from the rerun-sdk package) is not installed")
    try:
        return subprocess.run(
            [viewer, "rrd", *map(str, args)],
            capture_output=True,
            text=True,
            timeout=timeout_s,
            env={**os.environ, "RERUN_ANALYTICS": "0"},
            stdin=subprocess.DEVNULL,
        )
    except subprocess.TimeoutExpired:
        raise RuntimeError(f"rerun rrd {args[0]} took over {timeout_s:g} s") from None
    except OSError as e:
        raise RuntimeError(f"rerun rrd {args[0]} could not start: {e}") from None


class NetRecording:
    """`metrics/net/<host>/bytes_sent` and `.../bytes_received`: bytes in each tick."""

    def __init__(self, path: str | Path, run_id: str, hosts: list[str], l_max: float = 1.0) -> None:
        self.path = Path(path)
        self.rec = rr.RecordingStream("vpm", recording_id=run_id)
        self.rec.save(str(self.path))
        self.rec.send_blueprint(blueprint(l_max, hosts))
        self._last: dict[str, tuple[int, int]] = {}
        for host in hosts:
            for what in ("bytes_sent", "bytes_received"):
                self.rec.log(
                    f"metrics/net/{host}/{what}",
                    rr.SeriesLines(names=f"{host} {what.replace('_', ' ')} (bytes per tick)"),
                    static=True,
                )

    def log(self, tick: int, host: str, sent: int, received: int) -> None:
        """Log the counters' growth since the host's last sample (totals as read now)."""
        last_sent, last_received = self._last.get(host, (sent, received))
        self._last[host] = (sent, received)
        self.rec.set_time("tick", sequence=tick)
        self.rec.log(f"metrics/net/{host}/bytes_sent", rr.Scalars(max(0, sent - last_sent)))
        self.rec.log(
            f"metrics/net/{host}/bytes_received", rr.Scalars(max(0, received - last_received))
        )

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()


def merge(paths: list[Path], out: Path, timeout_s: float = 600.0) -> None:
    """Write the recordings `paths` (one recording id) as one `.rrd` at `out`, atomically: `out`
    may be one of them. Raises RuntimeError, saying why."""
    tmp = out.with_name(out.name + ".tmp")
    if len(paths) == 1:
        tmp.write_bytes(paths[0].read_bytes())
    else:
        try:
            done = rerun_rrd("merge", "-o", tmp, *paths, timeout_s=timeout_s)
        except RuntimeError as e:
            tmp.unlink(missing_ok=True)
            raise RuntimeError(f"rerun rrd merge failed: {e}") from None
        if done.returncode != 0:
            tmp.unlink(missing_ok=True)
            raise RuntimeError(f"rerun rrd merge failed: {done.stderr.strip()[-300:]}")
    os.replace(tmp, out)


def merge_into(run_rrd: Path, extra: Path, timeout_s: float = 120.0) -> str | None:
    """Merge `extra` into `run_rrd` in place; returns None, or why it could not (both files are
    then left as they were)."""
    try:
        merge([run_rrd, extra], run_rrd, timeout_s)
    except RuntimeError as e:
        return str(e)
    extra.unlink()
    return None
