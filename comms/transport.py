"""Typed publishers and subscribers over Zenoh; callbacks only hand bytes to a channel.

A Zenoh callback runs on a Zenoh thread: it checks the payload size and enqueues (key, bytes), no
more. The tick loop drains the channel, decoding every payload with the strict codec; a payload
that is too big, not msgpack, or not the expected message kind is dropped, counted in `rejected`,
and logged once per key. Publishers are reliable and block rather than drop under congestion, so
lockstep traffic is never lost silently.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Iterable
from typing import Any

import zenoh

from comms.keys import ANY_RUN_SPEC, COORDINATOR, WORLD, Keys
from comms.messages import (
    DEFAULT_MAX_BYTES,
    TELEMETRY_BATCH_MAX,
    Ack,
    BadMessage,
    Observation,
    RunSpec,
    decode,
    encode,
    encode_batch,
)

log = logging.getLogger(__name__)

CHANNEL_SIZE = 1 << 14
POLL_S = 0.002  # how often a polled receiver looks
# An agent's telemetry goes out in a TelemetryBatch of up to this many steps, or sooner once its
# oldest waited TELEMETRY_FLUSH_S, or reached TELEMETRY_BATCH_BYTES: a message a step cost a
# tick 12-15% of its time with 11 agent processes on two cores (docs/distributed.md).
TELEMETRY_BATCH = 8
TELEMETRY_FLUSH_S = 0.25
TELEMETRY_BATCH_BYTES = DEFAULT_MAX_BYTES // 2
AGAIN_S = 1.0  # how long after a coordinator came back what was sent again goes with every batch
# A batch of one may be a full-size Telemetry and its batch's own few bytes.
TELEMETRY_MAX_BYTES = DEFAULT_MAX_BYTES + 1024


class Channel:
    """What a subscriber callback hands over: (key, payload bytes), at most `maxsize` waiting
    (give or take one a Zenoh thread, which may put at once).

    A `queue.SimpleQueue`, in C: `queue.Queue`'s lock and conditions are Python, and a message
    took 1.0-1.9 us to put and 0.9-1.3 us to take through them against 0.1-0.3 us each (a round
    trip between two threads through two: 21-33 against 14-15 us), on the path of every
    observation and command (docs/performance-log.md, A sixteenth pass).
    """

    def __init__(self, max_bytes: int = DEFAULT_MAX_BYTES, maxsize: int = CHANNEL_SIZE) -> None:
        self.max_bytes = max_bytes
        self.maxsize = maxsize
        self._queue: queue.SimpleQueue[tuple[str, bytes | None]] = queue.SimpleQueue()
        self.oversized = 0  # counted in the callback, reported by the reader
        self.overflowed = 0

    def on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if len(sample.payload) > self.max_bytes:
            self.oversized += 1
            item = (key, None)  # the reader counts and logs it; the bytes are never copied
        else:
            item = (key, sample.payload.to_bytes())
        if self._queue.qsize() < self.maxsize:
            self._queue.put(item)
            return
        if not self.overflowed:
            log.error("channel for %s is full: dropping messages (reader too slow)", key)
        self.overflowed += 1

    def get(self, timeout: float | None) -> tuple[str, bytes | None] | None:
        """The next item, waiting up to `timeout` (None: forever; 0 or less: not at all). One
        reader a channel: what it finds waiting stays there until it takes it."""
        if timeout is not None and timeout <= 0:
            return None if self._queue.empty() else self._queue.get_nowait()
        try:
            return self._queue.get(timeout=timeout)
        except queue.Empty:
            return None


class Receiver:
    """A subscriber on `key_expr` whose messages must decode as `kind`.

    By default a Python callback hands samples to the channel: a blocked reader wakes at once.
    With `polled`, samples wait in a Zenoh FIFO instead and the reader polls it: receiving then
    needs no GIL, so a reader busy with its own work (the recorder) never slows Zenoh's threads, and
    through them the publishers, which block rather than drop.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key_expr: str,
        kind: type,
        max_bytes: int = DEFAULT_MAX_BYTES,
        maxsize: int = CHANNEL_SIZE,
        polled: bool = False,
    ) -> None:
        self.kind = kind
        self.key_expr = key_expr
        self.channel = Channel(max_bytes, maxsize)
        self.rejected = 0
        self._logged: set[str] = set()
        self._polled = polled
        handler = zenoh.handlers.FifoChannel(maxsize) if polled else self.channel.on_sample
        self._sub = session.declare_subscriber(key_expr, handler)

    def _next(self, timeout: float | None) -> tuple[str, bytes | None] | None:
        if not self._polled:
            return self.channel.get(timeout)
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            sample = self._sub.try_recv()
            if sample is not None:
                key = str(sample.key_expr)
                if len(sample.payload) > self.channel.max_bytes:
                    return key, None
                return key, sample.payload.to_bytes()
            if deadline is not None and time.monotonic() >= deadline:
                return None
            time.sleep(POLL_S)

    def reject(self, key: str, why: str) -> None:
        """Count a dropped payload; log the first one on each key."""
        self.rejected += 1
        if key not in self._logged:
            self._logged.add(key)
            log.warning("dropped a bad payload on %s: %s (further ones are only counted)", key, why)

    def recv(self, timeout: float | None) -> tuple[str, Any] | None:
        """The next valid (key, message), waiting up to `timeout` seconds (None: forever)."""
        got = self.recv_payload(timeout)
        return None if got is None else (got[0], got[1])

    def recv_payload(self, timeout: float | None) -> tuple[str, Any, bytes] | None:
        """`recv`, with the bytes the message was decoded from."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            item = self._next(left)
            if item is None:
                return None
            message = self.decode(*item)
            if message is not None:
                return item[0], message, item[1]

    def decode(self, key: str, payload: bytes | None) -> Any:
        """The message in `payload`, or None after counting and logging why it is bad (None:
        a payload the callback found too big)."""
        if payload is None:
            self.reject(key, f"payload larger than {self.channel.max_bytes} bytes")
            return None
        try:
            return decode(payload, self.kind, self.channel.max_bytes)
        except BadMessage as e:
            self.reject(key, str(e))
            return None

    def drain(self) -> list[tuple[str, Any]]:
        """Every valid message waiting now, in arrival order."""
        out = []
        while (item := self.recv(0)) is not None:
            out.append(item)
        return out

    def close(self) -> None:
        self._sub.undeclare()


class Sender:
    """A reliable publisher of messages on one key."""

    def __init__(self, session: zenoh.Session, key: str, express: bool = True) -> None:
        self.key = key
        self._pub = session.declare_publisher(
            key,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
            express=express,
        )

    def send(self, message: Any, shared: dict[int, Any] | None = None) -> None:
        """Encode and send `message` (`shared`: see comms.messages.encode)."""
        self._pub.put(encode(message, shared))

    def put(self, payload: bytes) -> None:
        """Send a message already encoded."""
        self._pub.put(payload)

    def close(self) -> None:
        self._pub.undeclare()


class Presence:
    """Who of a run is up, from liveliness tokens: its own token plus a watch on everyone's."""

    def __init__(self, session: zenoh.Session, keys: Keys, name: str | None = None) -> None:
        self.keys = keys
        self._events: queue.SimpleQueue[tuple[str, bool]] = queue.SimpleQueue()
        self.alive: set[str] = set()
        self.seen: set[str] = set()  # every name that was ever up
        self._sub = session.liveliness().declare_subscriber(
            keys.all_alive, self._on_sample, history=True
        )
        # Declared after the caller's subscribers, so whoever sees this token can reach them.
        self._token = None if name is None else session.liveliness().declare_token(keys.alive(name))

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self._events.put(
            (self.keys.last_chunk(str(sample.key_expr)), sample.kind == zenoh.SampleKind.PUT)
        )

    def poll(self) -> list[tuple[str, bool]]:
        """Changes since the last poll, in order: (name, up); `alive` and `seen` follow them."""
        changes = []
        while not self._events.empty():  # (polled every tick, mostly empty: no exception)
            name, up = self._events.get_nowait()
            if up:
                self.alive.add(name)
                self.seen.add(name)
            else:
                self.alive.discard(name)
            changes.append((name, up))
        return changes

    def wait_for(self, names: Iterable[str], timeout: float) -> set[str]:
        """Wait until every name is up or `timeout` passes; returns the names still missing."""
        names = set(names)
        deadline = time.monotonic() + timeout
        while True:
            self.poll()
            missing = names - self.alive
            if not missing or time.monotonic() >= deadline:
                return missing
            time.sleep(0.01)

    def wait_gone(self, name: str, timeout: float) -> bool:
        """Wait until `name` is down; True if it is still up after `timeout`."""
        deadline = time.monotonic() + timeout
        while True:
            self.poll()
            if name not in self.alive:
                return False
            if time.monotonic() >= deadline:
                return True
            time.sleep(0.01)

    def gone(self, name: str, poll: bool = True) -> bool:
        """`name` was up once and is not now (as of the last poll, with `poll=False`: for a
        caller that takes the changes from poll() itself)."""
        if poll:
            self.poll()
        return name in self.seen and name not in self.alive

    def close(self) -> None:
        if self._token is not None:
            self._token.undeclare()
        self._sub.undeclare()


class AgentLink:
    """An agent process's side of the lockstep: its observations in, its command and telemetry out.

    Telemetry goes out in batches (TELEMETRY_BATCH steps, or TELEMETRY_FLUSH_S, whichever comes
    first; `flush_telemetry` sends what waits now). It is kept (encoded) until the coordinator
    acks its tick, and sent again whenever a coordinator comes up: a restarted coordinator
    records what its predecessor lost. A coordinator seen coming back (after a partition, or
    restarted) can be seen before the routes to it are whole again (world.server.REASK_S), so
    what was sent again then may be lost as well: each batch sent in the next AGAIN_S carries
    it once more, ahead of the new steps, which the coordinator must not see first (a later step
    tells it the earlier ones are not coming), and so does the first batch after that, unless
    the coordinator has acked it by then. A coordinator's first appearance starts none of this.
    With a `log` (deploy.runtime.checkpoint.TelemetryLog) what is kept is on disk as well, and a
    restarted agent starts with what its earlier life kept: it sends that again, and not the
    telemetry of the steps it steps again."""

    def __init__(self, session: zenoh.Session, keys: Keys, name: str, log: Any = None) -> None:
        self.name = name
        self._world = WORLD
        self._obs_in = Receiver(session, keys.obs(name), Observation)
        self._acks_in = Receiver(session, keys.ack, Ack)
        self._cmd_out = Sender(session, keys.cmd(name))
        self._telemetry_out = Sender(session, keys.telemetry(name), express=False)
        self._log = log
        # (tick, payload) not yet acked: at start, what an earlier life kept, sent again when a
        # coordinator is seen to be up (as all that is kept is).
        self._kept: deque[tuple[int, bytes]] = deque()
        if log is not None:
            self._kept.extend(log.kept)
            log.kept = []  # (held here only)
        self._unsent = 0  # the newest of those, not sent yet
        self._again_to: int | None = None  # kept ticks up to this go with batches (AGAIN_S)
        self._again_since = 0.0  # when the coordinator came back
        self._unsent_since = 0.0  # when the oldest of them was kept
        self.acked = -1  # the coordinator's last ack (a tick of the world's reports)
        self._latest = self._kept[-1][0] if self._kept else -1  # the latest telemetry's tick
        self._had = self._latest  # telemetry up to this tick came with the log
        self.presence = Presence(session, keys, name)  # after the subscriber: then we are reachable

    @property
    def rejected(self) -> int:
        """Observations dropped: bad payloads, and ones for another agent or an impossible tick."""
        return self._obs_in.rejected

    def observations(self, timeout: float) -> list:
        """Every observation waiting, after waiting up to `timeout` for the first."""
        first = self._obs_in.recv(timeout)
        return [] if first is None else [first[1]] + [m for _, m in self._obs_in.drain()]

    def ignore(self, why: str) -> None:
        """Drop a well-formed observation the agent cannot use; counted and logged like bad ones."""
        self._obs_in.reject(self._obs_in.key_expr, why)

    def send_command(self, cmd: Any) -> None:
        self._cmd_out.send(cmd)

    def send_telemetry(self, telemetry: Any) -> None:
        """Keep `telemetry` to send with the next batch, and send the batch if it is due."""
        if telemetry.tick <= self._had:  # a step stepped again: its earlier life's is kept
            return
        payload = encode(telemetry)
        if self._log is not None:
            self._log.append(telemetry.tick, payload)
        self._kept.append((telemetry.tick, payload))
        self._latest = max(self._latest, telemetry.tick)
        if not self._unsent:
            self._unsent_since = time.monotonic()
        self._unsent += 1
        if self._unsent >= TELEMETRY_BATCH:
            self.flush_telemetry()
        self._tend()

    def flush_telemetry(self) -> None:
        """Send the telemetry kept and not sent yet, now."""
        if self._unsent:
            kept = len(self._kept)
            payloads = [self._kept[i][1] for i in range(kept - self._unsent, kept)]
            if self._again_to is not None:  # ahead of them, what was sent again (all older)
                old = [p for tick, p in self._kept if tick <= self._again_to]
                payloads = old + payloads
                if time.monotonic() - self._again_since >= AGAIN_S:
                    self._again_to = None  # that went after its routes had time to be whole
            self._put_batches(payloads)
            self._unsent = 0

    def _put_batches(self, payloads: list[bytes]) -> None:
        """`payloads` in order, as few TelemetryBatch messages as their sizes allow."""
        batch: list[bytes] = []
        size = 0
        for payload in payloads:
            full = len(batch) >= TELEMETRY_BATCH_MAX
            if batch and (full or size + len(payload) > TELEMETRY_BATCH_BYTES):
                self._telemetry_out.put(encode_batch(self.name, batch))
                batch, size = [], 0
            batch.append(payload)
            size += len(payload)
        if batch:
            self._telemetry_out.put(encode_batch(self.name, batch))

    def _tend(self) -> None:
        """Forget acked telemetry (that of step t goes with the report of tick t + 1); send a
        batch that waited TELEMETRY_FLUSH_S; send all that is kept again when a coordinator
        comes up."""
        if self._unsent and time.monotonic() - self._unsent_since >= TELEMETRY_FLUSH_S:
            self.flush_telemetry()
        while (got := self._acks_in.recv(0)) is not None:
            # Past the next report there is nothing to ack yet (the world counts forged ones).
            if got[1].tick <= self._latest + 1:
                self.acked = max(self.acked, got[1].tick)
        while self._kept and self._kept[0][0] < self.acked:
            self._kept.popleft()  # (a tick recorded without it, unsent ones too: not needed)
        if self._again_to is not None and self.acked > self._again_to:
            self._again_to = None  # all recorded
        if self._log is not None:
            self._log.acked(self.acked)
        self._unsent = min(self._unsent, len(self._kept))
        back = COORDINATOR in self.presence.seen  # (before this poll: up once already)
        if (COORDINATOR, True) in self.presence.poll():
            self._put_batches([payload for _, payload in self._kept])
            self._unsent = 0
            if back and self._kept:
                self._again_to, self._again_since = self._kept[-1][0], time.monotonic()

    def world_seen(self) -> bool:
        self._tend()
        return self._world in self.presence.seen

    def world_gone(self) -> bool:
        self._tend()  # polls presence, and acts on a coordinator coming up
        return self.presence.gone(self._world, poll=False)

    def settle(self, ticks: int, timeout: float) -> bool:
        """Wait until the coordinator has acked the run's last tick, `ticks` (so no telemetry
        kept is needed any more), for up to `timeout`; False if it did not."""
        deadline = time.monotonic() + timeout
        while self.acked < ticks:
            if time.monotonic() >= deadline:
                return False
            self._tend()
            time.sleep(0.02)
        return True

    def close(self) -> None:
        if self._log is not None:
            self._log.close()
        self.presence.close()
        self._acks_in.close()
        self._obs_in.close()
        self._cmd_out.close()
        self._telemetry_out.close()


SPEC_MAX_BYTES = 1 << 27  # a RunSpec carries a map and perhaps a policy checkpoint


class SpecServer:
    """The world's answer to hosts asking what to run: a queryable on the run's spec key.

    Queries wait in a Zenoh FIFO and a thread of ours answers them with the spec encoded once, so no
    work runs inside a Zenoh callback. A host that joins late, or again after a crash, asks again.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, spec: RunSpec) -> None:
        self.key = keys.spec
        self.served = 0
        self._payload = encode(spec)
        self._queryable = session.declare_queryable(self.key, zenoh.handlers.FifoChannel(64))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="spec-server", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            query = self._queryable.try_recv()
            if query is None:
                time.sleep(0.02)
                continue
            try:
                query.reply(self.key, self._payload)
                self.served += 1
            except zenoh.ZError as e:  # the asker went away: nothing to do
                log.info("could not answer a spec query: %s", e)
            finally:
                query.drop()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self._queryable.undeclare()


class SpecError(RuntimeError):
    """No usable run spec could be had from the endpoint."""


def fetch_spec(session: zenoh.Session, timeout: float, ask_every: float = 1.0) -> RunSpec:
    """Ask every run behind this session's router for its RunSpec, until one answers.

    Raises SpecError if none answered within `timeout` seconds, if several runs answered (the
    endpoint is ambiguous), or if the answer is not a valid spec whose key names its run."""
    deadline = time.monotonic() + timeout
    bad = ""
    while True:
        left = deadline - time.monotonic()
        replies = session.get(ANY_RUN_SPEC, timeout=max(0.1, min(ask_every, left)))
        found: dict[str, RunSpec] = {}
        for reply in replies:
            sample = reply.ok
            if sample is None:
                continue
            key = str(sample.key_expr)
            try:
                spec = decode(sample.payload.to_bytes(), RunSpec, SPEC_MAX_BYTES)
            except BadMessage as e:
                bad = f"a bad spec on {key}: {e}"
                continue
            if Keys(spec.run).spec != key:
                bad = f"the spec on {key} names run {spec.run!r}"
                continue
            found[spec.run] = spec
        if len(found) > 1:
            raise SpecError(f"several runs answered: {', '.join(sorted(found))}")
        if found:
            return next(iter(found.values()))
        if time.monotonic() >= deadline:
            raise SpecError(f"no run answered within {timeout:g} s" + (f" ({bad})" if bad else ""))
        time.sleep(min(0.2, max(0.0, deadline - time.monotonic())))
