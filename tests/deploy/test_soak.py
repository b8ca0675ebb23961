"""A short soak: `vpm bench soak` as real processes, every process's memory flat over the run."""

from __future__ import annotations

import dataclasses
import json
import os
import statistics
import subprocess

import numpy as np
import pytest
from launching import kill_run, vpm_command

from comms.messages import encode
from comms.session import free_port
from deploy.bench.soak import (
    Samples,
    _slope,
    cpu_ms_per_tick,
    memory_figures,
    rss_mb,
    wall_figures,
)

TICKS = 3000
# Generous: keeping every report cost the coordinator 40-100 MB per 1000 ticks; now every process
# stays within a few MB past the warm-up.
MAX_MB_PER_1000_TICKS = 15.0


def _growth(samples: list, name: str) -> float:
    """MB per 1000 ticks from the median RSS over 30-45% of the ticks to the median over 85-100%:
    past the warm-up (Rerun's buffers fill over the first thousand ticks or so), and medians, so
    that one sample caught in a passing peak cannot fail the test."""

    def median(lo: float, hi: float) -> float:
        return statistics.median(
            rss[name] for _, tick, rss in samples if lo * TICKS <= tick < hi * TICKS and name in rss
        )

    return (median(0.85, 1.0) - median(0.30, 0.45)) / (0.55 * TICKS / 1000)


@pytest.mark.timeout(150)
def test_short_soak_keeps_every_process_flat(tmp_path):
    out = tmp_path / "run"
    argv = [*vpm_command(), "bench", "soak", "--ticks", str(TICKS), "--sample", "0.5"]
    argv += ["--listen", f"tcp/127.0.0.1:{free_port()}", "--out", str(out)]
    proc = subprocess.Popen(
        argv,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "RERUN_ANALYTICS": "0"},
        start_new_session=True,
    )
    try:
        stdout, stderr = proc.communicate(timeout=140)
    finally:
        kill_run(proc, out)
    assert proc.returncode == 0, f"rc {proc.returncode}\n{stdout}\n{stderr}"
    figures = json.loads(stdout)
    assert figures["complete"] is True
    assert figures["rrd_bytes_per_tick"] > 0
    assert figures["wall_ms_per_tick_start"] and figures["wall_ms_per_tick_end"]
    procs = figures["processes"]
    assert {"world", "coordinator", "supervisor", "uav", "ugv-0"} <= set(procs)
    samples = json.loads((out / "soak.json").read_text())["rss"]
    for name, p in procs.items():
        assert p["samples"] >= 5, name
        assert _growth(samples, name) < MAX_MB_PER_1000_TICKS, (name, p)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ticks"] == TICKS and len(summary["latency_per_tick"]) == TICKS


def test_figures_from_samples():
    samples = Samples(
        ticks=[(0.1 * i, 10 * i) for i in range(101)],  # 10 ticks per 0.1 s: 10 ms a tick
        rss=[(0.1 * i, 10 * i, {"w": 100 + 0.002 * 10 * i}) for i in range(1, 101)],
    )
    memory = memory_figures(samples, 1000)["w"]
    assert memory["mb_per_1000_ticks"] == pytest.approx(2.0)
    assert memory["rss_mb_at_10pct"] == pytest.approx(100.2)
    assert memory["rss_mb_at_100pct"] == pytest.approx(102.0)
    wall = wall_figures(samples, 1000)
    assert wall["wall_ms_per_tick_start"] == pytest.approx(10.0)
    assert wall["wall_ms_per_tick_end"] == pytest.approx(10.0)
    assert _slope([(1, 5.0)]) is None


def test_cpu_per_tick_from_samples_leaves_out_the_ends_and_restarts():
    hz = os.sysconf("SC_CLK_TCK")
    # "w" uses 2 ms of CPU a tick throughout; "a" was restarted (its count fell): left out.
    cpu = [(0.1 * i, 10 * i, {"w": int(0.002 * hz * 10 * i), "a": 1000 - i}) for i in range(101)]
    figures = cpu_ms_per_tick(Samples(cpu=cpu), 1000)
    assert set(figures) == {"w"} and figures["w"] == pytest.approx(2.0, rel=0.05)
    assert cpu_ms_per_tick(Samples(cpu=cpu[:1]), 1000) == {}


def test_rss_of_this_process_and_of_none():
    assert rss_mb(os.getpid()) > 1
    assert rss_mb(2**22 + 1) is None  # above the kernel's pid_max: never a process


# --- the coordinator keeps no report once recorded ---------------------------------------------


class _Inbox:
    """Stands in for the coordinator's Inbox: messages put in by the test, already decoded."""

    def __init__(self, *args, **kwargs) -> None:
        self.items: list[tuple[str, object]] = []
        self.rejected = 0

    @property
    def raw(self) -> list[tuple[str, object]]:
        return self.items

    def take(self, timeout: float = 0.0) -> int:
        return 0

    def next(self) -> tuple[str, object] | None:
        return self.items.pop(0) if self.items else None

    def next_payload(self) -> tuple[str, object, bytes] | None:
        got = self.next()
        return None if got is None else (*got, encode(got[1]))

    def reject(self, key: str, why: str) -> None:
        self.rejected += 1

    def close(self) -> None:
        pass


class _Recorder:
    def __init__(self, path) -> None:
        self.ticks: list[int] = []
        self.path = path
        self.rec = self

    def log_tick(self, report, telemetry) -> None:
        self.ticks.append(report.tick)

    def follow(self, report, state=None) -> None:
        pass

    def state(self) -> dict:
        return {"last": {}, "trails": {}}

    def rotate(self, path) -> None:
        self.close()  # the old file is complete
        self.path = path

    def flush(self) -> None:
        pass

    def keep_up(self) -> None:
        pass

    def close(self) -> None:
        self.path.write_bytes(b"rrd")  # a segment file, as Rerun leaves it on close


class _Sender:
    def __init__(self, *args, **kwargs) -> None:
        self.sent: list = []

    def send(self, message) -> None:
        self.sent.append(message)

    def close(self) -> None:
        pass


def _report(tick: int):
    import numpy as np

    from comms.messages import TickReport

    return TickReport(
        tick, 0.5 + tick / 1000, np.zeros((5, 2), np.int32), None, np.zeros((50, 50), np.uint8),
        (), sent=tick, delivered=tick, dropped_range=0, dropped_other=0,
    )  # fmt: skip


@pytest.fixture
def coordinator(monkeypatch, tmp_path):
    import deploy.runtime.coordinator as coord_mod
    from comms.keys import Keys
    from deploy.scenario.config import load_scenario

    recorder = _Recorder(tmp_path / "segments" / "seg-000000001.rrd")
    monkeypatch.setattr(coord_mod, "Inbox", _Inbox)
    monkeypatch.setattr(coord_mod, "Sender", _Sender)
    monkeypatch.setattr(coord_mod, "Presence", lambda *a, **k: None)
    from deploy.output.recorder import Recorder  # (the coordinator imports it once present)

    monkeypatch.setattr(Recorder, "for_scenario", lambda *a, **k: recorder)
    sc = load_scenario("paper-ugv", ['ugv.planner="random"', "ticks=20"])
    coord = coord_mod.Coordinator(sc, None, Keys("t"), tmp_path, "t")
    return coord, recorder


def _feed(coord, ticks) -> None:
    coord._metrics.items += [("vpm/t/metrics", _report(t)) for t in ticks]
    coord._take(0)
    while coord.pending:
        coord._flush(final=True)
        coord._decode()


def test_coordinator_drops_recorded_reports_and_still_rejects_duplicates(coordinator):
    coord, recorder = coordinator
    _feed(coord, range(1, 11))
    assert recorder.ticks == list(range(1, 11)) and not coord.pending
    # A seen (and dropped) tick is the world sending again what it kept; two are out of the run.
    _feed(coord, [3, 0, 21])
    assert coord._metrics.rejected == 2 and coord.resent == 1
    # The latest report again, unchanged, is a resend too, taken silently. Another report for
    # that tick is not.
    _feed(coord, [10])
    assert coord._metrics.rejected == 2 and coord.resent == 2
    coord._metrics.items.append(
        ("vpm/t/metrics", dataclasses.replace(_report(10), avg_latency=0.9))
    )
    coord._take(0)
    assert coord._metrics.rejected == 3
    _feed(coord, range(11, 21))
    summary = coord.summary(1.0, "tcp/127.0.0.1:1")
    assert summary["complete"] is True and summary["ticks"] == 20
    assert summary["latency_per_tick"] == [0.5 + t / 1000 for t in range(1, 21)]
    assert summary["messages"]["sent"] == 20
    assert summary["rejected_bad_by"]["coordinator"] == 3 and summary["reports_resent"] == 2
    # The run's end sealed the last segment and said so.
    assert coord._ack.sent[0].tick == 0 and coord._ack.sent[-1].tick == 20
    assert coord.segments and coord.recorder is None


def test_a_report_of_another_map_or_team_is_rejected_not_recorded(coordinator):
    """Well formed, but the recorder could not draw it (and would take the coordinator down)."""
    coord, recorder = coordinator
    other_map = dataclasses.replace(_report(1), latency_q=np.zeros((40, 50), np.uint8))
    other_team = dataclasses.replace(_report(1), ugv_positions=np.zeros((4, 2), np.int32))
    coord._metrics.items += [("vpm/t/metrics", other_map), ("vpm/t/metrics", other_team)]
    coord._take(0)
    assert coord._metrics.rejected == 2 and not coord.pending
    _feed(coord, [1])
    assert recorder.ticks == [1]


def test_a_restarted_coordinator_goes_on_from_its_sealed_segments(coordinator, monkeypatch):
    import deploy.runtime.coordinator as coord_mod
    from comms.keys import Keys

    monkeypatch.setattr(coord_mod, "SEGMENT_TICKS", 5)
    coord, recorder = coordinator
    _feed(coord, range(1, 13))  # sealed: 1..5 and 6..10; 11 and 12 are in an open segment
    assert [a.tick for a in coord._ack.sent] == [0, 5, 10]
    coord.close()  # killed: the open segment is not sealed
    again = coord_mod.Coordinator(coord.sc, None, Keys("t"), coord.out_dir, "t")
    assert again.logged == 10 and again._ack.sent[0].tick == 10
    assert list(again.per_tick) == [0.5 + t / 1000 for t in range(1, 11)]
    assert not (coord.out_dir / "segments" / "seg-000000011.rrd").exists()
    _feed(again, range(9, 21))  # what the world kept is sent again: 9 and 10 were sealed
    summary = again.summary(1.0, "e")
    assert (
        summary["complete"]
        and summary["latency_per_tick"]
        == coord_mod.array("d", [0.5 + t / 1000 for t in range(1, 21)]).tolist()
    )
    assert summary["reports_resent"] == 2 and summary["messages"]["sent"] == 20


def test_coordinator_backlog_is_bounded_and_a_lost_tick_is_given_up(coordinator, monkeypatch):
    import deploy.runtime.coordinator as coord_mod

    monkeypatch.setattr(coord_mod, "PENDING", 4)
    monkeypatch.setattr(coord_mod, "TELEMETRY_WAIT_S", 0.0)  # no agent sends any here
    coord, recorder = coordinator
    coord._metrics.items += [("k", _report(t)) for t in (1, 2, 4, 5, 6, 7, 8, 9)]  # 3 is lost
    coord._take(0)
    assert len(coord.pending) == 4 and len(coord._metrics.items) == 4  # the rest: as bytes
    coord._flush()
    assert recorder.ticks == [1, 2]  # 3 may still come while there is room
    coord._take(0)
    coord._flush()
    assert recorder.ticks == [1, 2, 4, 5, 6, 7] and coord.lost == 1  # full: 3 is not coming
    _feed(coord, [3])  # too late: taken for a resend of a tick given up on
    assert coord._metrics.rejected == 0 and coord.resent == 1
    summary = coord.summary(1.0, "e")
    assert summary["complete"] is False and summary["ticks"] == 8


def test_an_agent_not_heard_from_since_the_start_is_waited_for_once(coordinator, monkeypatch):
    """A coordinator (re)started gets the world's kept reports at once; an agent in a long step
    resends its kept telemetry only after it. The 1 s grace (here 0.05 s) does not give up on an
    agent not heard from since the start until TELEMETRY_WAIT_S (here 0.6 s) after it; then it
    does, for an agent that sends nothing at all."""
    import time

    import deploy.runtime.coordinator as coord_mod
    from comms.messages import Telemetry, TelemetryBatch

    monkeypatch.setattr(coord_mod, "TELEMETRY_GRACE_S", 0.05)
    monkeypatch.setattr(coord_mod, "TELEMETRY_WAIT_S", 0.6)
    coord, recorder = coordinator
    coord._started = time.monotonic()

    def send(agent: str, steps) -> None:
        items = tuple(Telemetry(agent, s) for s in steps)
        coord._telemetry.items.append((f"vpm/t/telemetry/{agent}", TelemetryBatch(agent, items)))

    for agent in coord.names:
        if agent not in ("ugv-3", "uav"):
            send(agent, range(20))
    coord._metrics.items += [("vpm/t/metrics", _report(t)) for t in range(1, 21)]
    coord._take(0)
    time.sleep(0.1)  # the grace is over
    coord._take(0)
    assert coord._flush() == 0  # ugv-3 and the UAV have not been heard from
    send("ugv-3", range(20))  # ugv-3's step is over: it sends what it kept
    coord._take(0)
    assert coord._flush() == 0  # the UAV, still not
    while time.monotonic() - coord._started < 0.6:
        time.sleep(0.02)
    coord._take(0)
    while coord._flush():
        coord._take(0)
    assert recorder.ticks == list(range(1, 12))  # (each with a report 9 ticks on)
    assert coord.telemetry_missing == 11  # the UAV's, and only its
    coord._flush(final=True)  # (the world gone: the rest without waiting)
    assert recorder.ticks == list(range(1, 21)) and coord.telemetry_missing == 20


def test_inbox_takes_bytes_now_and_decodes_them_in_order():
    import time

    from comms.messages import TickReport, encode
    from comms.session import free_port, loopback_endpoint, open_router
    from deploy.runtime.coordinator import Inbox

    with open_router(loopback_endpoint(free_port())) as session:
        inbox = Inbox(session, "vpm/t/metrics", TickReport, limit=3)
        pub = session.declare_publisher("vpm/t/metrics")
        for payload in (encode(_report(1)), b"\xc1 not msgpack", encode(_report(2)), b"x"):
            pub.put(payload)  # delivered in this session, into Zenoh's queue of 3
            deadline = time.monotonic() + 10
            while not inbox.take(0.1) and len(inbox.raw) < 3 and time.monotonic() < deadline:
                pass
        assert len(inbox.raw) == 3  # at its limit: the fourth waits in Zenoh's queue
        assert inbox.next()[1].tick == 1
        assert inbox.next()[1].tick == 2 and inbox.rejected == 1  # the garbage between
        assert inbox.take(1.0) == 1 and inbox.next() is None and inbox.rejected == 2
        inbox.close()
