"""`vpm bench soak`: a long distributed run with every process's memory sampled, as figures.

A run left going overnight must not grow: this runs `--ticks N` ticks (default 20,000, random
UGVs so that ticks are quick) as real processes, reads every process's resident memory from
/proc every few seconds (processes.json says who runs now, restarts included) and the world's
tick from its reports, and prints per process the RSS at 10% and at 100% of the run and the
slope after warm-up in MB per 1000 ticks, the recording's size per tick, and the wall time per
tick at the start and at the end of the run. Figures, never asserted here (tests/deploy/
test_soak.py guards a loose bound).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import statistics
import tempfile
import threading
import time
from pathlib import Path

import zenoh

from comms.keys import Keys
from comms.messages import BadMessage, TickReport, decode
from comms.session import open_client
from deploy.bench import add_run_arguments
from deploy.runtime.child import PROCESSES_FILE, READY_FILE, cpu_state
from deploy.runtime.distributed import default_endpoint, run_distributed
from deploy.runtime.local import run_id
from deploy.scenario.config import Scenario, load_scenario

DEFAULT_TICKS = 20_000
DEFAULT_SET = ('ugv.planner="random"',)  # before the user's --set, which may change it
SAMPLE_S = 2.0  # how often every process's RSS is read
TICK_POLL_S = 0.25  # how often the world's tick is read (finer, for the wall time per tick)
WARM_UP = 0.1  # the first 10% of the ticks: imports, caches, allocator pools fill up
TARGET_MB_PER_1000_TICKS = 1.0
SAMPLES_FILE = "soak.json"  # (seconds, tick) and (seconds, tick, {process: MB}) as sampled  # issue 14: growth of any process after warm-up


def _proc_mb(path: str, field: str) -> float | None:
    """The kB figure on the `field` line of a /proc file, in MB; None when the file cannot be
    read (the process is gone) or has no such line."""
    try:
        with open(path) as f:
            for line in f:
                if line.startswith(field):
                    return int(line.split()[1]) / 1024
    except (OSError, ValueError):
        return None
    return None


def rss_mb(pid: int) -> float | None:
    """Resident memory of `pid` in MB (VmRSS), None when it is gone (a zombie has no VmRSS)."""
    return _proc_mb(f"/proc/{pid}/status", "VmRSS:")


def pss_mb(pid: int) -> float | None:
    """Proportional set size of `pid` in MB: its private pages plus its share of the pages it
    shares (with the zygote it was forked from, say), None when it is gone."""
    return _proc_mb(f"/proc/{pid}/smaps_rollup", "Pss:")


def _processes(out: Path) -> dict[str, int]:
    try:
        return {p["name"]: int(p["pid"]) for p in json.loads((out / PROCESSES_FILE).read_text())}
    except (OSError, ValueError, KeyError, TypeError):
        return {}


@dataclasses.dataclass
class Samples:
    """What the sampler saw: (seconds, world tick) often, (seconds, tick, {name: MB}) less often."""

    ticks: list[tuple[float, int]] = dataclasses.field(default_factory=list)
    rss: list[tuple[float, int, dict[str, float]]] = dataclasses.field(default_factory=list)
    pss: list[tuple[float, int, dict[str, float]]] = dataclasses.field(default_factory=list)
    cpu: list[tuple[float, int, dict[str, int]]] = dataclasses.field(default_factory=list)


class Sampler(threading.Thread):
    """Watches a run from this process: its tick through a plain client subscribed to the world's
    reports (a ring that keeps only the newest, so it can never hold the run back), and the RSS of
    every process in processes.json."""

    def __init__(
        self,
        out: Path,
        endpoint: str,
        run: str,
        ticks: int,
        sample_s: float,
        pss: bool = False,
        cpu: bool = False,
    ) -> None:
        super().__init__(name="soak-sampler", daemon=True)
        self.out, self.endpoint, self.run_key, self.total = out, endpoint, run, ticks
        self.sample_s = sample_s
        self.pss = pss  # also sample PSS (slower to read: the kernel walks the page tables)
        self.cpu = cpu  # also sample each process's CPU time (clock ticks)
        self.samples = Samples()
        self.stop = threading.Event()
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self._watch()
        except BaseException as e:  # noqa: BLE001  (reported by the caller, not lost in a thread)
            self.error = e

    def _watch(self) -> None:
        # Connect once the world listens: a client that tried before then retries with a growing
        # backoff, and could join after a short run is over.
        while not (self.out / READY_FILE).is_file():
            if self.stop.wait(0.02):
                return
        with open_client(self.endpoint, connect_timeout_ms=600_000) as session:
            sub = session.declare_subscriber(
                Keys(self.run_key).metrics, zenoh.handlers.RingChannel(64)
            )
            t0 = time.monotonic()
            tick, next_rss = 0, 0.0
            try:
                while not self.stop.is_set():
                    newest = None
                    while (sample := sub.try_recv()) is not None:
                        newest = sample
                    if newest is not None:
                        with contextlib.suppress(BadMessage):
                            tick = max(tick, decode(newest.payload.to_bytes(), TickReport).tick)
                    now = time.monotonic() - t0
                    self.samples.ticks.append((now, tick))
                    if now >= next_rss:  # from tick 0: a short run may be over within a second
                        self._sample_rss(now, tick)
                        next_rss = now + self.sample_s
                    self.stop.wait(TICK_POLL_S)
            finally:
                sub.undeclare()

    def _sample_rss(self, now: float, tick: int) -> None:
        # The supervisor runs in this process: its figure includes the sampler's own memory.
        rss, pss, cpu = {}, {}, {}
        for name, pid in _processes(self.out).items():
            mb = rss_mb(pid)
            if mb is not None:
                rss[name] = mb
            mb = pss_mb(pid) if self.pss else None
            if mb is not None:
                pss[name] = mb
            used = cpu_state(pid)[1] if self.cpu else None
            if used is not None:
                cpu[name] = used
        # Samples before the warm-up's end count for the peak, not for the figures per tick
        # (memory_figures).
        if rss:
            self.samples.rss.append((now, tick, rss))
        if pss:
            self.samples.pss.append((now, tick, pss))
        if cpu:
            self.samples.cpu.append((now, tick, cpu))


def cpu_ms_per_tick(samples: Samples, ticks: int, lo: float = 0.2, hi: float = 0.9) -> dict:
    """Each process's CPU time per tick, in ms, between the first sample at or past `lo` of the
    ticks and the last at or before `hi` (start-up and the end left out); {} without two such
    samples. A process restarted in between (a new pid, CPU from 0) is left out."""
    inside = [c for c in samples.cpu if lo * ticks <= c[1] <= hi * ticks]
    if len(inside) < 2 or inside[-1][1] == inside[0][1]:
        return {}
    (_, t0, first), (_, t1, last) = inside[0], inside[-1]
    hz = os.sysconf("SC_CLK_TCK")
    return {
        name: round((last[name] - first[name]) / hz / (t1 - t0) * 1e3, 3)
        for name in last
        if name in first and last[name] >= first[name]
    }


def _slope(points: list[tuple[int, float]]) -> float | None:
    """Least-squares MB per 1000 ticks through (tick, MB) points; None with fewer than three."""
    if len(points) < 3 or len({t for t, _ in points}) < 2:
        return None
    xs, ys = [t for t, _ in points], [m for _, m in points]
    mx, my = statistics.fmean(xs), statistics.fmean(ys)
    sxx = sum((x - mx) ** 2 for x in xs)
    return 1000 * sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / sxx


def memory_figures(samples: Samples, ticks: int) -> dict[str, dict]:
    """Per process: RSS at 10% and at 100% of the ticks, its peak, and the slope after warm-up.

    "At 10%" is the first sample at or past 10% of the ticks, "at 100%" the first at the last tick
    (the coordinator may record on after it: `coordinator_finish_s` says for how long)."""
    names = sorted({n for _, _, rss in samples.rss for n in rss})
    warm = WARM_UP * ticks
    out = {}
    for name in names:
        series = [(t, rss[name]) for _, t, rss in samples.rss if name in rss]
        # While the world ticks, and its last tick once: the coordinator may record on for a
        # while after, and what it holds then is in its peak, not in a figure per tick.
        ticking = [
            p for i, p in enumerate(series) if p[0] < ticks or i == 0 or series[i - 1][0] < ticks
        ]
        after = [(t, mb) for t, mb in ticking if t >= warm]
        slope = _slope(after)
        late = _slope([(t, mb) for t, mb in ticking if t >= ticks / 2])
        out[name] = {
            "rss_mb_at_10pct": round(after[0][1], 1) if after else None,
            "rss_mb_at_100pct": round(after[-1][1], 1) if after else None,
            "rss_mb_peak": round(max(mb for _, mb in series), 1) if series else None,
            "mb_per_1000_ticks": round(slope, 3) if slope is not None else None,
            # Over the second half only: a long warm-up (Rerun's buffers) shows as a gap here.
            "mb_per_1000_ticks_2nd_half": round(late, 3) if late is not None else None,
            "samples": len(after),
        }
    return out


def _ms_per_tick(points: list[tuple[float, int]], lo: int, hi: int) -> float | None:
    """Wall ms per tick between the first moments the world was at tick `lo` and at `hi`."""
    start = next((s for s, t in points if t >= lo), None)
    end = next(((s, t) for s, t in points if t >= hi), None)
    if start is None or end is None or end[1] <= lo:
        return None
    first_lo = next(t for s, t in points if t >= lo)
    return round(1e3 * (end[0] - start) / (end[1] - first_lo), 3)


def wall_figures(samples: Samples, ticks: int) -> dict:
    """Wall time per tick over the first 10% of the ticks past warm-up (10% to 20%) and over the
    last 10% (90% to 100%): a run that slows down over time shows it as end > start."""
    points = samples.ticks
    tenth = max(1, ticks // 10)
    start = _ms_per_tick(points, tenth, 2 * tenth)
    end = _ms_per_tick(points, ticks - tenth, ticks)
    first = next((s for s, t in points if t >= 1), None)
    last = next((s for s, t in points if t >= ticks), None)
    return {
        "wall_ms_per_tick_start": start,
        "wall_ms_per_tick_end": end,
        "wall_end_over_start": round(end / start, 3) if start and end else None,
        "ticks_s": round(last - first, 3) if first is not None and last is not None else None,
    }


def bench_soak(
    ticks: int = DEFAULT_TICKS,
    overrides: list[str] | None = None,
    scenario: str = "paper-ugv",
    sample_s: float = SAMPLE_S,
    listen: str | None = None,
    out: str | Path | None = None,
) -> dict:
    """Run the soak (see the module's docstring); returns the figures. `out` keeps the run."""
    sets = [*DEFAULT_SET, *(overrides or []), f"ticks={ticks}"]
    sc = load_scenario(scenario, sets)
    endpoint = listen or default_endpoint()
    with tempfile.TemporaryDirectory(prefix="vpm-soak-") as tmp:
        run_dir = Path(out) if out is not None else Path(tmp) / "run"
        return _soak(sc, run_dir, endpoint, sample_s, sets)


def _soak(sc: Scenario, run_dir: Path, endpoint: str, sample_s: float, sets: list[str]) -> dict:
    sampler = Sampler(run_dir, endpoint, run_id(sc, "distributed"), sc.ticks, sample_s)
    sampler.start()
    t0 = time.monotonic()
    try:
        summary = run_distributed(sc, run_dir, listen=endpoint, progress=False)
    finally:
        sampler.stop.set()
        sampler.join(10)
    ended = time.monotonic() - t0
    if sampler.error is not None:
        raise RuntimeError(f"the soak's sampler failed: {sampler.error}") from sampler.error
    samples = sampler.samples
    # Beside the run, the raw series for a closer look (with --out it outlives the bench).
    (run_dir / SAMPLES_FILE).write_text(json.dumps(dataclasses.asdict(samples)) + "\n")
    memory = memory_figures(samples, sc.ticks)
    rrd = run_dir / "run.rrd"
    rrd_bytes = rrd.stat().st_size if rrd.is_file() else 0
    last_tick_at = next((s for s, t in samples.ticks if t >= sc.ticks), None)
    slopes = [m["mb_per_1000_ticks"] for m in memory.values() if m["mb_per_1000_ticks"] is not None]
    return {
        "benchmark": "soak",
        "scenario": f"{sc.name}: {sc.ticks} ticks, {sc.ugv.count} UGVs ({sc.ugv.planner})"
        + (f" + UAV ({sc.uav.policy})" if sc.uav.enabled else ""),
        "set": sets,
        "complete": summary.get("complete"),
        "deadline_misses": summary.get("deadline_misses"),
        "restarts": summary.get("restarts"),
        "wall_s": summary.get("wall_s"),
        **wall_figures(samples, sc.ticks),
        # The sampler's clock starts when it does, a little before the run's: near enough.
        "coordinator_finish_s": (
            round(ended - last_tick_at, 3) if last_tick_at is not None else None
        ),
        "rrd_bytes": rrd_bytes,
        "rrd_bytes_per_tick": round(rrd_bytes / sc.ticks, 1),
        "sample_s": sample_s,
        "warm_up_ticks": int(WARM_UP * sc.ticks),
        "max_mb_per_1000_ticks": max(slopes) if slopes else None,
        "target_mb_per_1000_ticks": TARGET_MB_PER_1000_TICKS,
        "processes": memory,
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_run_arguments(parser, DEFAULT_TICKS, ", ".join(DEFAULT_SET))
    parser.add_argument("--scenario", default="paper-ugv", help="a .toml file or a packaged name")
    parser.add_argument(
        "--sample",
        dest="sample_s",
        type=float,
        default=SAMPLE_S,
        help="seconds between RSS samples",
    )
    parser.add_argument(
        "--listen", default=None, help="the world's endpoint (default: a free port)"
    )
    parser.add_argument("--out", default=None, type=Path, help="keep the run in this folder")
