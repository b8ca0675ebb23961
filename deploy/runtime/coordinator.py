"""The coordinator process: records a distributed run into run.rrd and writes summary.json.

It hears every TickReport on the metrics key and every agent's Telemetry on its own key, logs each
tick through deploy.output.recorder.Recorder (a report together with the telemetry of the step behind
it), shows progress, and when the last tick's report is in (or the world is gone) merges the
recording and writes summary.json.

It records in segments (deploy.output.segments) and, each time one is sealed, publishes an Ack of
its last tick: the world and the agents keep every report and telemetry message not yet acked,
and send them again when a coordinator comes up. So a coordinator killed at any point is
restarted by its supervisor, takes up the sealed segments and its counters from disk, and records
the rest as if it had never stopped.
"""

from __future__ import annotations

import argparse
import dataclasses
import heapq
import json
import logging
import shutil
import sys
import time
from array import array
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from tqdm import tqdm

from agents.base import ugv_index
from comms import trace
from comms.keys import COORDINATOR, WORLD, Keys
from comms.messages import (
    DEFAULT_MAX_BYTES,
    Ack,
    Telemetry,
    TelemetryBatch,
    TickReport,
    decode,
    encode,
)
from comms.session import open_client
from comms.transport import (
    TELEMETRY_BATCH,
    TELEMETRY_MAX_BYTES,
    Presence,
    Receiver,
    Sender,
)
from deploy.output.segments import SEGMENTS_DIR, load_sealed, seal, segment_path
from deploy.runtime.child import (
    CONNECT_TIMEOUT_MS,
    INCOMPLETE,
    PROCESSES_FILE,
    add_child_arguments,
    agent_names,
    credentials,
    exit_now,
    lower_priority,
    read_scenario,
    run_main,
    start_child,
)
from deploy.runtime.summary import make_summary, write_summary
from deploy.scenario.config import Scenario
from deploy.scenario.ground import build_map

if TYPE_CHECKING:
    from deploy.output.recorder import Recorder

RECORDER_NICENESS = 10
# What the world and the agents send is taken out of Zenoh's queues at every look (at most
# FLUSH_BATCH recorded ticks apart), as bytes: a sample left waiting in Zenoh's queue may pin a
# whole 64 kB receive buffer, and a report with its step's telemetry takes about 8 kB decoded
# against 3 kB as bytes. Only the next PENDING reports are decoded, and kept decoded only the
# telemetry of their steps: a batch that begins past them is checked (decoded) as it comes and
# kept as bytes until they reach it (TelemetryIntake), decoded again then. Zenoh's queues are not
# let fill before BACKLOG reports wait here (its thread would wait, then the world's router,
# which drops a link blocked for 5 s: whole stretches of reports lost), so a recorder slower than
# the world keeps a backlog of about 3 kB per tick it is behind, bounded by how far the world
# may run past the last ack (its ahead_max).
BACKLOG = 1 << 20
PENDING = 64
FLUSH_BATCH = 4
# Rerun encodes and writes what is logged on threads of its own; on a busy machine they fall
# behind and what waits for them grew by tens of MB. Waiting for them this often bounds it (the
# recorder's own batch of rows is bounded by its BATCH ticks and BATCH_BYTES).
RRD_FLUSH_S = 1.0
# A segment is sealed (and acked) after this many ticks or seconds, whichever comes first: what a
# crash can cost is re-recording one segment, and what the world and agents keep is about that much.
# Under the world's ahead_max (1000), and above a paper episode's 500 ticks: a run of one segment
# needs no `rerun rrd merge` at its end, which with 250 took 0.13-0.50 s of a 7-9 s `vpm run`.
SEGMENT_TICKS = 600
SEGMENT_S = 10.0
WORLD_GONE_S = 300.0  # how long a world gone mid-run is waited for (a restart, a partition)
# A report waits for the telemetry of its step (each agent sends its telemetry in batches:
# comms.transport) until it is in, or is not coming: the agent sent telemetry of a later step
# already (TelemetryIntake says when that tells), or the report TELEMETRY_BATCH + 1 ticks on came
# TELEMETRY_GRACE_S ago (an agent gone, the world going on without it). A restarted coordinator
# gets the reports the world kept all at once, and each agent's kept telemetry a little later:
# the grace covers that. TELEMETRY_WAIT_S bounds the wait on a world that stopped.
TELEMETRY_GRACE_S = 1.0
TELEMETRY_WAIT_S = 10.0
log = logging.getLogger(__name__)


class Inbox(Receiver):
    """A polled Receiver whose messages are taken out of Zenoh's queue as bytes as soon as they
    are there (freeing its receive buffer) and decoded one by one, in order, when asked for."""

    def __init__(
        self,
        session,
        key_expr: str,
        kind: type,
        limit: int = BACKLOG,
        max_bytes: int = DEFAULT_MAX_BYTES,
    ) -> None:
        super().__init__(session, key_expr, kind, max_bytes, maxsize=limit, polled=True)
        self.limit = limit
        self.raw: deque[tuple[str, bytes | None]] = deque()  # None: an oversized payload

    def take(self, timeout: float = 0.0) -> int:
        """Move what waits in Zenoh's queue here (waiting up to `timeout` for a first message if
        none is here); returns how many."""
        taken = 0
        wait = 0.0 if self.raw else timeout
        while len(self.raw) < self.limit and (item := self._next(wait)) is not None:
            self.raw.append((sys.intern(item[0]), item[1]))  # one key string per sender
            taken += 1
            wait = 0.0
        return taken

    def next(self) -> tuple[str, Any] | None:
        """The oldest valid (key, message) taken, or None when none is left."""
        got = self.next_payload()
        return None if got is None else (got[0], got[1])

    def next_payload(self) -> tuple[str, Any, bytes] | None:
        """The oldest valid (key, message, payload) taken, or None when none is left."""
        while self.raw:
            key, payload = self.raw.popleft()
            message = self.decode(key, payload)
            if message is not None:
                return key, message, payload
        return None


class TelemetryIntake:
    """The agents' telemetry on its way to the recorder, by step: decoded into place up to a
    horizon (decoded, a step's telemetry takes about three times its bytes), set aside as bytes
    past it, and what each agent's stream tells of the steps still missing.

    An agent sends its telemetry in step order; it sends again what it kept, from the oldest not
    acked on, whenever a coordinator comes up, and a restarted agent sends again from its
    checkpoint on. So once an agent's stream has reached back to the first step needed, the
    latest step it sent tells that every step before it has come or was never taken (the world
    went on without the agent). Before that it tells nothing: a restarted coordinator may get an
    agent's newest batches before the kept ones sent again, far behind them."""

    def __init__(self, names: list[str], first_step: int) -> None:
        """`first_step`: the first step whose telemetry is needed (the one behind the first tick
        not recorded)."""
        self.names = names
        self.steps: dict[int, dict[str, Telemetry]] = {}  # decoded, not recorded yet
        self._later: list[tuple[int, int, bytes]] = []  # a heap of (first step, order, payload)
        self._arrived = 0
        self._first_step = first_step
        self._latest: dict[str, int] = {}  # only for agents whose stream is in order since then

    def take(self, batch: TelemetryBatch, payload: bytes, logged: int, horizon: int) -> None:
        """A valid batch that came (its bytes `payload`): placed, or set aside when it begins
        past step `horizon`. Steps before `logged` were recorded already."""
        name = batch.agent
        for tel in batch.items:
            if name in self._latest or tel.tick <= self._first_step:
                self._latest[name] = tel.tick  # lower again where the stream goes back
        first = batch.items[0].tick
        if first > horizon:
            self._arrived += 1
            heapq.heappush(self._later, (first, self._arrived, payload))
        else:
            self._place(batch, logged)

    def release(self, logged: int, horizon: int) -> None:
        """Decode into place the batches set aside that now begin within `horizon`."""
        while self._later and self._later[0][0] <= horizon:
            payload = heapq.heappop(self._later)[2]
            self._place(decode(payload, TelemetryBatch, TELEMETRY_MAX_BYTES), logged)

    def _place(self, batch: TelemetryBatch, logged: int) -> None:
        for tel in batch.items:
            if tel.tick >= logged:
                self.steps.setdefault(tel.tick, {})[tel.agent] = tel

    def complete(self, step: int) -> bool:
        return len(self.steps.get(step, ())) == len(self.names)

    def not_coming(self, step: int) -> bool:
        """Whether every agent whose telemetry of `step` is not in has sent a later step's since
        its stream reached back to the first step needed (the latest in the order they came)."""
        got = self.steps.get(step, {})
        return all(n in got or self._latest.get(n, -1) > step for n in self.names)

    def unheard(self, step: int) -> bool:
        """Whether an agent whose telemetry of `step` is not in has not been heard from back to
        the first step needed: it may still be sending what it kept."""
        got = self.steps.get(step, {})
        return any(n not in got and n not in self._latest for n in self.names)

    def pop(self, step: int) -> dict[str, Telemetry]:
        return self.steps.pop(step, {})

    def drop_before(self, step: int) -> None:
        for s in [s for s in self.steps if s < step]:
            del self.steps[s]


def read_processes(out_dir: Path) -> tuple[list[dict], int]:
    """processes.json as the supervisor last wrote it: the process list and the total restarts."""
    try:
        data = json.loads((out_dir / PROCESSES_FILE).read_text())
    except (OSError, ValueError):
        return [], 0
    procs = [{"name": p["name"], "pid": p["pid"]} for p in data]
    return procs, sum(int(p.get("restarts", 0)) for p in data)


class Coordinator:
    """Records each report as soon as it may and then drops it: what the summary needs is kept
    as it goes (the latency of each tick, 8 bytes a tick, and the latest report's counters), so
    the coordinator's memory does not grow with the length of the run. Started again after a
    crash, it goes on from its sealed segments."""

    def __init__(
        self,
        sc: Scenario,
        session,
        keys: Keys,
        out_dir: Path,
        run_id: str,
        live: str | None = None,
        on_present: Callable[[], None] | None = None,
    ) -> None:
        """`on_present` is called once the world can see the coordinator, before the recorder is
        made."""
        occupancy = build_map(sc)  # the recorder needs the map only, not the visibility table
        self.sc = sc
        self.names = agent_names(sc)
        # What a report of this run holds: a latency map of the map's shape, a row per UGV.
        self._report_shape = occupancy.shape, sum(ugv_index(n) is not None for n in self.names)
        self.out_dir = out_dir
        self.segments_dir = out_dir / SEGMENTS_DIR
        self.segments_dir.mkdir(parents=True, exist_ok=True)
        sealed = load_sealed(self.segments_dir)
        self.segments = sealed.paths  # sealed, in tick order
        self.pending: dict[int, TickReport] = {}  # decoded, not yet recorded: past `logged`
        self.per_tick = array("d", sealed.per_tick)  # avg_latency of each recorded tick, in order
        counters = sealed.counters
        self.received = counters.get("received", 0)  # reports accepted: each tick at most once
        last = counters.get("last")
        # The report of the highest tick accepted.
        self.last: TickReport | None = None if last is None else decode(last, TickReport)
        self.lost = counters.get("lost", 0)  # ticks given up on (never came while later ones did)
        self.resent = counters.get("resent", 0)  # reports for a tick had already (sent again)
        self.agent_rejected: dict[str, int] = dict(counters.get("agent_rejected", {}))
        self._rejected_before = counters.get("rejected", 0)
        self.logged = sealed.last  # the last tick handed to the recorder (or given up on)
        self.resumed = sealed.last  # ticks taken from sealed segments at start
        self._segment_first = self.logged + 1
        self._segment_at = time.monotonic()
        self._waiting_since: float | None = None
        self._rrd_flushed = time.monotonic()
        self._recorded = self.last  # the report of the last tick recorded
        self._keys = keys
        self._metrics = Inbox(session, keys.metrics, TickReport)
        self._telemetry = Inbox(
            session, keys.all_telemetry, TelemetryBatch, max_bytes=TELEMETRY_MAX_BYTES
        )
        self.intake = TelemetryIntake(self.names, self.logged)
        self._started = time.monotonic()
        self._decoded_at: dict[int, float] = {}  # when each pending report was decoded
        # Agent steps recorded without their telemetry (it came too late, or never).
        self.telemetry_missing = counters.get("telemetry_missing", 0)
        self._ack = Sender(session, keys.ack, express=False)
        self.presence = Presence(session, keys, COORDINATOR)
        self._ack.send(Ack(self.logged))  # what the world and agents may forget already
        if on_present is not None:
            on_present()
        # The recorder is made once the coordinator is present, so that the world, which starts
        # when it is, does not wait for Rerun's import (0.35 s, the last thing between a
        # paper-ugv run's processes and its tick 0); the reports meanwhile wait in the inbox.
        self.recorder: Recorder | None = None
        if self.logged < sc.ticks:
            from deploy.output.recorder import Recorder

            self.recorder = Recorder.for_scenario(
                segment_path(self.segments_dir, self._segment_first),
                run_id,
                sc,
                occupancy,
                self.names,
                live,
            )
            self.recorder.follow(self._recorded, counters.get("recorder"))

    @property
    def rejected(self) -> int:
        return self._rejected_before + self._metrics.rejected + self._telemetry.rejected

    def _counters(self) -> dict:
        """What a restarted coordinator goes on from, as of the last tick recorded (reports of
        later ticks may be pending: they are sent again)."""
        return {
            "received": self.logged - self.lost,
            "last": None if self._recorded is None else encode(self._recorded),
            "lost": self.lost,
            "resent": self.resent,
            "agent_rejected": self.agent_rejected,
            "rejected": self.rejected,
            "telemetry_missing": self.telemetry_missing,
            "recorder": None if self.recorder is None else self.recorder.state(),
        }

    def _seal(self, final: bool = False) -> None:
        """Seal the segment being written (its ticks are then recorded for good), tell the world
        and the agents, and go on in a new one unless the run is recorded whole (or `final`)."""
        path = self.recorder.path
        last_one = self.logged == self.sc.ticks or final
        if last_one:
            self.recorder.close()
        else:  # the same stream goes on in the next segment's file; this one is then complete
            self.recorder.rotate(segment_path(self.segments_dir, self.logged + 1))
        first = self._segment_first
        seal(path, first, self.logged, list(self.per_tick[first - 1 :]), self._counters())
        self.segments.append(path)
        self._ack.send(Ack(self.logged))
        self._segment_first = self.logged + 1
        self._segment_at = time.monotonic()
        if last_one:
            self.recorder = None

    def _seen(self, tick: int) -> bool:
        """Whether a report for `tick` was accepted already. Every tick up to `logged` was (or was
        given up on), and the rest are pending: no record of all past ticks is needed. Reports are
        decoded in the order they came, so a second one for a tick is always decoded after it."""
        return tick <= self.logged or tick in self.pending

    def _take(self, timeout: float) -> int:
        """Take everything that came (waiting up to `timeout` for a report if none is waiting),
        then decode the next reports and their telemetry; returns how many messages came."""
        came = self._metrics.take(timeout) + self._telemetry.take()
        self._decode()
        return came

    def _resent(self, report: TickReport) -> bool:
        """Whether a report for a tick had already is the world's sending it again (what it kept
        for a coordinator that may have lost it): the same as the one had, where that is still
        at hand (pending, or the latest); a tick recorded and dropped cannot be told apart."""
        have = self.pending.get(report.tick)
        if have is None and self.last is not None and self.last.tick == report.tick:
            have = self.last
        return have is None or (
            report.avg_latency == have.avg_latency
            and report.sent == have.sent
            and np.array_equal(report.ugv_positions, have.ugv_positions)
        )

    def _decode(self) -> None:
        while len(self.pending) < PENDING and (got := self._metrics.next()) is not None:
            key, report = got
            if not 1 <= report.tick <= self.sc.ticks:
                self._metrics.reject(key, f"report for tick {report.tick}")
                continue
            if (report.latency_q.shape, len(report.ugv_positions)) != self._report_shape:
                # (the recorder would fail on it, and the coordinator with it)
                self._metrics.reject(key, f"report of another map or team at tick {report.tick}")
                continue
            if self._seen(report.tick):
                if self._resent(report):
                    self.resent += 1
                else:
                    self._metrics.reject(key, f"a second, different report for tick {report.tick}")
                continue
            self.pending[report.tick] = report
            self._decoded_at[report.tick] = time.monotonic()
            self.received += 1
            if self.last is None or report.tick > self.last.tick:
                self.last = report
        horizon = self.logged + PENDING
        self.intake.release(self.logged, horizon)
        while (got := self._telemetry.next_payload()) is not None:
            key, batch, payload = got
            name = self._keys.last_chunk(key)
            if batch.agent != name or name not in self.names:
                self._telemetry.reject(key, f"telemetry of {batch.agent}")
                continue
            bad = [t.tick for t in batch.items if not 0 <= t.tick < self.sc.ticks]
            if bad:
                self._telemetry.reject(key, f"telemetry of {name} at tick {bad[0]}")
                continue
            for tel in batch.items:
                self.agent_rejected[name] = max(self.agent_rejected.get(name, 0), tel.rejected_bad)
            self.intake.take(batch, payload, self.logged, horizon)

    def _skip_gap(self) -> None:
        """Give up on the ticks before the earliest pending one. Reports come in order on one
        reliable publisher, so a tick missing while PENDING later ones wait is not coming (and
        waiting for it would stop decoding reports for good)."""
        first = min(self.pending)
        self.lost += first - self.logged - 1
        log.error("no report for ticks %d..%d: recording without them", self.logged + 1, first - 1)
        self.intake.drop_before(first - 1)
        self.logged = first - 1

    def _ready(self) -> bool:
        """Whether the next tick may be recorded now without waiting for its telemetry."""
        tick = self.logged + 1
        if tick not in self.pending:
            return len(self.pending) >= PENDING  # a gap that will not fill (see _skip_gap)
        if self.intake.complete(tick - 1):
            return True
        now = time.monotonic()
        later = self._decoded_at.get(tick + TELEMETRY_BATCH + 1)
        # An agent not heard from since this coordinator came up resends what it kept at its next
        # look, after the step it is in (seconds, at a round start of 40 UGVs): the grace is not
        # for it until TELEMETRY_WAIT_S after the start.
        if (
            later is not None
            and now - later >= TELEMETRY_GRACE_S
            and (now - self._started >= TELEMETRY_WAIT_S or not self.intake.unheard(tick - 1))
        ):
            return True
        return self.intake.not_coming(tick - 1)

    def _flush(self, final: bool = False) -> int:
        """Record reports whose telemetry is in (or waited long enough), at most FLUSH_BATCH of
        them unless `final`; returns how many."""
        done = 0
        while self.pending and (final or done < FLUSH_BATCH):
            # (a gap skipped, or a final flush, may move past what was set aside)
            self.intake.release(self.logged, self.logged + PENDING)
            tick = self.logged + 1
            if tick not in self.pending:
                if not (final or len(self.pending) >= PENDING):
                    break
                self._skip_gap()
                continue
            if not (final or self._ready()):
                now = time.monotonic()
                self._waiting_since = self._waiting_since or now
                if now - self._waiting_since < TELEMETRY_WAIT_S:
                    break
            step = self.intake.pop(tick - 1)
            self.telemetry_missing += len(self.names) - len(step)
            report = self.pending.pop(tick)
            self._decoded_at.pop(tick, None)
            if trace.ON:
                trace.mark("record", report.tick)
            self.recorder.log_tick(report, [step[n] for n in self.names if n in step])
            if trace.ON:
                trace.mark("recorded", report.tick)
            self.per_tick.append(report.avg_latency)
            self.logged = tick
            self._recorded = report
            self._waiting_since = None
            done += 1
            now = time.monotonic()
            full = tick - self._segment_first + 1 >= SEGMENT_TICKS
            if full or now - self._segment_at > SEGMENT_S or tick == self.sc.ticks:
                self._seal()
            elif now - self._rrd_flushed > RRD_FLUSH_S:
                self.recorder.keep_up()
                self._rrd_flushed = now
        return done

    def run(self, bar: tqdm, start_timeout_s: float = 180.0) -> None:
        """Record until the last report is in, or the world went away and its reports are used up."""
        if self.resumed:
            log.info("resumed from sealed segments: ticks 1..%d recorded", self.resumed)
            bar.update(self.resumed)
        started = time.monotonic()
        gone_since: float | None = None
        while self.logged < self.sc.ticks:
            self._take(0.0 if self._ready() else 0.05)
            bar.update(self._flush())
            if self.presence.gone(WORLD):
                # Before the last tick that is a crash (the supervisor restarts the world from
                # its checkpoint) or a partition: wait for it, a while.
                gone_since = gone_since or time.monotonic()
                if time.monotonic() - gone_since > WORLD_GONE_S:
                    break
            else:
                gone_since = None
            if WORLD not in self.presence.seen and time.monotonic() - started > start_timeout_s:
                break
        # Behind (recording is the slowest part): whatever is still queued was sent before the
        # world left, so take it all, recording as it comes, until nothing more comes.
        while self.received < self.sc.ticks:
            came = self._take(0.0 if self._ready() else 0.5)
            done = self._flush()
            bar.update(done)
            if not came and not done:
                break
        while True:  # the rest, without waiting for telemetry any more
            self._decode()
            if not self.pending:
                break
            bar.update(self._flush(final=True))
        if self.recorder is not None and self.logged >= self._segment_first:
            self._seal(final=True)  # an incomplete run: what did come is kept

    def finish(self) -> None:
        """Merge the sealed segments into run.rrd, then remove them."""
        if not self.segments:
            return
        from deploy.output.net import merge  # (Rerun: see __init__)

        merge(self.segments, self.out_dir / "run.rrd")
        shutil.rmtree(self.segments_dir)
        self.segments = []

    def summary(self, wall_s: float, endpoint: str) -> dict:
        last = self.last
        world_bad = last.rejected_bad if last is not None else 0
        agents_bad = sum(self.agent_rejected.values())
        if last is not None:
            total = world_bad + self.rejected + agents_bad
            last = dataclasses.replace(last, rejected_bad=total)
        processes, restarts = read_processes(self.out_dir)
        return make_summary(
            self.sc,
            "distributed",
            self.per_tick,
            last,
            wall_s,
            processes=processes,
            restarts=restarts,
            listen=endpoint,
            # Each tick of 1..T is taken at most once, so T of them are every one of them.
            complete=self.received == self.sc.ticks,
            reports_resent=self.resent,
            telemetry_missing=self.telemetry_missing,
            rejected_bad_by={
                "world": world_bad,
                "coordinator": self.rejected,
                "agents": agents_bad,
            },
        )

    def close(self) -> None:
        if self.recorder is not None:
            self.recorder.close()  # a segment not sealed: recorded again by a restart
        self._ack.close()
        self._metrics.close()
        self._telemetry.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.runtime.coordinator")
    add_child_arguments(parser)
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--t0", type=float, default=None, help="time.time() the run started")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--live", metavar="URL", help="also stream to the viewer at this gRPC URL")
    parser.add_argument(
        "--log", type=Path, help="log to this file (warnings also to stderr, which shows progress)"
    )
    args = parser.parse_args(argv)
    start_child("coordinator", args.log)
    trace.start(COORDINATOR)
    t0 = args.t0 or time.time()
    sc = read_scenario(args.scenario)
    secure = credentials(args, COORDINATOR)
    with open_client(args.endpoint, CONNECT_TIMEOUT_MS, secure) as session:

        def present() -> None:
            log.info("up: recording to %s", args.out / "run.rrd")
            # Recording is off the lockstep's critical path: let the world and the agents go
            # first, and catch up (every report waits in the channel) whenever a core is free.
            # Only from here: the world starts when the coordinator is up, and niced from the
            # start it came up last, 0.25 s after the agents of a paper-ugv run, starved by the
            # zygote's preparation. Every thread (Zenoh's are running by now; Rerun's, started
            # next, take this one's).
            lower_priority(RECORDER_NICENESS)

        coord = Coordinator(sc, session, Keys(args.run), args.out, args.run, args.live, present)
        bar = tqdm(
            total=sc.ticks,
            desc=f"{sc.name} distributed",
            unit="tick",
            disable=args.no_progress,
            leave=False,
        )
        try:
            coord.run(bar)
        finally:
            bar.close()
            coord.close()
        coord.finish()
        summary = coord.summary(time.time() - t0, args.endpoint)
        write_summary(args.out, summary)
        coord.presence.close()  # tells the world the record is complete
    if not summary["complete"]:
        log.error("recorded %d of %d ticks", summary["ticks"], sc.ticks)
        return INCOMPLETE
    return 0


if __name__ == "__main__":
    exit_now(run_main(main, "coordinator"))
