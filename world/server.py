"""The world server: the lockstep tick loop over Zenoh, with the world's truth held in a Lockstep.

Each tick it publishes every live agent its own Observation, collects one Command per agent until
all are in or the deadline passes (a missing one means "stay" and is counted by the Lockstep),
advances the Lockstep, and publishes the TickReport on the metrics key. Liveliness tokens say who
is up: an agent that goes down is not waited for, and one that comes up mid-tick (a restart) is sent
the current tick's observation at once and rejoins there; until it answers it is asked again every
REASK_S, since the first observation a rejoining agent is sent can be lost (see REASK_S). The run
starts only once the coordinator and every agent are up, and ends only when the coordinator,
having recorded every report, is gone. At the end every live agent is sent the observation of the
tick past the last, which tells it the run is over.

Every report is kept in a journal until the coordinator acknowledges it (an Ack: it is in a sealed
segment of the recording) and sent again whenever a coordinator comes up, so a coordinator that
crashed and was restarted misses nothing. The world runs at most `ahead_max` ticks past the last
ack, which bounds the journal and the coordinator's backlog, and finishes once the last tick is
acked.

An agent host on another machine whose supervisor gives up on its agents says so (a GaveUp):
under `wait` the run stops with the host's reason, since the clock would otherwise wait for agents
that will not come back; under `skip` their robots stay, as for any absent agent.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from comms import trace
from comms.keys import COORDINATOR, WORLD, Keys
from comms.messages import Ack, Command, GaveUp, TickReport
from comms.transport import Presence, Receiver, Sender
from world.lockstep import Lockstep

log = logging.getLogger(__name__)

# Per-tick wall times kept in full for the first TICK_S_KEPT ticks only (world.json's `tick_s`:
# `vpm bench transport` takes medians over runs of a few hundred ticks), then as running totals
# and the last TICK_S_LAST: a list of every tick would grow 32 bytes a tick, a GB over a week.
TICK_S_KEPT = 10_000
TICK_S_LAST = 1_000
# An agent that comes back (a healed partition, a restarted host) is sent the tick's observation
# when its liveliness token reaches the world, and that can be before the routes to the agent's
# subscriptions are whole again: Zenoh delivers a message only along the routes it knows when it
# is sent. Seen in about one of a few dozen emulated partitions on a 2-core machine: the world
# waited out its fault timeout for three rejoined agents it had sent the observation to, which
# never came (docs/distributed.md, Faults). So an agent that came back in the last BACK_S is
# asked again this often until it answers; it answers a repeated observation with the same
# command, which is taken once.
REASK_S = 0.5
BACK_S = 5.0  # how long after it came back an agent is asked again (its routes are whole by then)
REASKED_KEPT = 100  # ticks for which a late answer to a repeated observation is not counted late


class ServerError(RuntimeError):
    """The run cannot go on (an agent or the coordinator never came up, or a host gave up)."""


@dataclass(frozen=True)
class ServerParams:
    deadline_s: float = 10.0  # how long to wait for the commands of one tick (under "skip")
    start_timeout_s: float = 180.0  # how long to wait for everyone to come up
    end_timeout_s: float = 60.0  # how long to wait for the coordinator to finish recording
    rate_hz: float | None = None  # at most this many ticks a second (None: as fast as they come)
    on_fault: str = "wait"  # "wait": the clock pauses for an absent agent; "skip": it stays
    fault_timeout_s: float = 120.0  # how long "wait" waits for an absent agent, per tick
    # How far the world may run past the coordinator's last ack. More than the coordinator's
    # segment (which it seals by time, too, so this never deadlocks), a few of them.
    ahead_max: int = 1000


class Journal(Protocol):
    """Where the world keeps the reports the coordinator has not acknowledged."""

    def append(self, report: TickReport) -> None: ...

    def acked(self, tick: int) -> None:
        """Forget the reports up to `tick`."""

    def unacked(self) -> list[TickReport]:
        """The reports kept, in tick order."""


class MemoryJournal:
    """A Journal in memory (a world that is never restarted)."""

    def __init__(self) -> None:
        self._reports: deque[TickReport] = deque()

    def append(self, report: TickReport) -> None:
        self._reports.append(report)

    def acked(self, tick: int) -> None:
        while self._reports and self._reports[0].tick <= tick:
            self._reports.popleft()

    def unacked(self) -> list[TickReport]:
        return list(self._reports)


@dataclass
class ServerStats:
    ready_at: float = 0.0  # time.time() when everyone was up
    first_tick_at: float = 0.0  # time.time() when tick 0's observations went out
    # Wall time of a tick, publish to report: of each of the first TICK_S_KEPT ticks in tick_s,
    # of every tick in the totals, of the last TICK_S_LAST in tick_s_last (see add_tick).
    tick_s: list[float] = field(default_factory=list)
    ticks: int = 0
    tick_total_s: float = 0.0
    tick_max_s: float = 0.0
    tick_s_last: deque[float] = field(default_factory=lambda: deque(maxlen=TICK_S_LAST))
    late: int = 0  # commands for a past tick (their agent missed its deadline)
    rejected: int = 0  # bad payloads and commands for a future tick, a duplicate or no agent
    rejoined: list[tuple[str, int]] = field(default_factory=list)  # (agent, tick) of each rejoin
    # Under "skip", each host that gave up on its agents: {host, agents, tick, reason}. A tuple
    # with a class default, so that a world checkpointed before the field existed loads with ().
    gave_up: tuple[dict, ...] = ()

    def for_checkpoint(self) -> ServerStats:
        """The counters a restarted world goes on from, without the wall-time samples."""
        return dataclasses.replace(self, tick_s=[], tick_s_last=deque(maxlen=TICK_S_LAST))

    def add_tick(self, seconds: float) -> None:
        """Count one tick's wall time, in memory that does not grow with the run."""
        if self.ticks < TICK_S_KEPT:
            self.tick_s.append(seconds)
        self.ticks += 1
        self.tick_total_s += seconds
        self.tick_max_s = max(self.tick_max_s, seconds)
        self.tick_s_last.append(seconds)


def advance(lock: Lockstep, commands: dict[str, Command], rejected: int) -> TickReport:
    """One tick of the world: `lock` advanced by `commands`; its report counts the server's
    `rejected` payloads too. A restarted world steps its restored lockstep again through the
    ticks it logged with this."""
    report = lock.advance(commands)
    return dataclasses.replace(report, rejected_bad=report.rejected_bad + rejected)


class WorldServer:
    def __init__(
        self,
        lock: Lockstep,
        session: Any,
        keys: Keys,
        params: ServerParams,
        checkpoint: Callable[[int, tuple, list[tuple[str, bytes]]], None] | None = None,
        resumed: tuple[ServerStats, TickReport | None] | None = None,
        journal: Journal | None = None,
    ) -> None:
        """`session`: an open session from comms.session (the run's router). `checkpoint(tick,
        state, commands)` is called after every tick, before its report goes out, with the
        tick's commands as they came (agent, payload), which `advance` steps a restored lockstep
        again with (deploy.runtime.checkpoint.WorldStore); `resumed` is the stats
        and last report of a checkpoint `lock` was restored from, and `journal` holds the
        reports not yet acknowledged (kept on disk, deploy.runtime.checkpoint.ReportLog, for a
        world that may be restarted)."""
        self.lock = lock
        self.keys = keys
        self.params = params
        self.stats = ServerStats()
        self._checkpoint = checkpoint
        self.journal = journal if journal is not None else MemoryJournal()
        kept = self.journal.unacked()
        if resumed is not None:
            self.stats, report = resumed
            if report is not None and (not kept or kept[-1].tick < report.tick):
                self.journal.append(report)  # the crash came before it was journaled
                kept.append(report)
        # The coordinator's last ack: the tick before the first report kept (none: all acked).
        self.acked = kept[0].tick - 1 if kept else lock.tick
        self._rejected_before = self.stats.rejected
        self._back: dict[str, float] = {}  # agents that came back in the last BACK_S: when
        self._resumed = resumed is not None
        self._reasked: set[tuple[str, int]] = set()  # (agent, tick) asked again (REASK_S)
        self._names = lock.names
        self._commands_in = Receiver(session, keys.all_cmd, Command)
        self._obs_out = {n: Sender(session, keys.obs(n)) for n in self._names}
        self._shared_tick, self._shared = -1, {}  # see _publish
        self._metrics_out = Sender(session, keys.metrics, express=False)
        self._acks_in = Receiver(session, keys.ack, Ack)
        self._gave_up_in = Receiver(session, keys.gave_up, GaveUp)
        self.presence = Presence(session, keys, WORLD)

    def run(self, ticks: int) -> ServerStats:
        """Wait for everyone, run `ticks` ticks, wait for the coordinator to finish."""
        self._wait_start()
        self.stats.ready_at = self.stats.ready_at or time.time()
        self.presence.poll()  # the start is not a rejoin
        if self._resumed:  # but after a restart the routes to every agent are new
            self._back = dict.fromkeys(self.presence.alive & self._obs_out.keys(), time.monotonic())
        self._resend()  # restarted: what the coordinator may not have had
        period = 1.0 / self.params.rate_hz if self.params.rate_hz else 0.0
        while self.lock.tick < ticks:
            self._keep_pace()
            started = time.perf_counter()
            if not self.stats.first_tick_at:
                self.stats.first_tick_at = time.time()
            tick = self.lock.tick
            if trace.ON:
                trace.mark("tick", tick)
            commands, payloads = self._collect()
            if trace.ON:
                trace.mark("collected", tick)
            self.stats.rejected = (
                self._rejected_before
                + self._commands_in.rejected
                + self._acks_in.rejected
                + self._gave_up_in.rejected
            )
            report = advance(self.lock, commands, self.stats.rejected)
            if trace.ON:
                trace.mark("advanced", tick)
            if self._checkpoint is not None:
                state = (self.lock, self.stats.for_checkpoint(), report)
                self._checkpoint(self.lock.tick, state, payloads)
            if trace.ON:
                trace.mark("saved", tick)
            self.journal.append(report)
            self._metrics_out.send(report)
            if trace.ON:
                trace.mark("reported", tick)
            self.stats.add_tick(time.perf_counter() - started)
            if period:
                time.sleep(max(0.0, started + period - time.perf_counter()))
        self._announce_end()
        self._wait_recorded(ticks)
        return self.stats

    def _wait_start(self) -> None:
        """Wait for the coordinator and every agent to be up, for `start_timeout_s`."""
        wanted = [COORDINATOR, *self._names]
        deadline = time.monotonic() + self.params.start_timeout_s
        while missing := self.presence.wait_for(wanted, 0.1):
            self._take_gave_up(self.lock.tick, starting=True)
            if time.monotonic() >= deadline:
                raise ServerError(
                    f"not up after {self.params.start_timeout_s:g} s: {', '.join(sorted(missing))}"
                )

    def _take_gave_up(self, tick: int, starting: bool = False) -> None:
        """Act on a host that gave up on its agents (a GaveUp): stop under `wait`, or before the
        start (the run could not begin without them); under `skip` say so, their robots stay."""
        while (got := self._gave_up_in.recv(0)) is not None:
            key, msg = got
            unknown = [a for a in msg.agents if a not in self._obs_out]
            if not msg.agents or unknown:
                self._gave_up_in.reject(
                    key, f"GaveUp for agents not all of the run: {list(msg.agents)}"
                )
                continue
            host = f"host {msg.host}" if msg.host else "an agent host"
            agents = ", ".join(msg.agents)
            if starting or self.params.on_fault == "wait":
                raise ServerError(
                    f"{host} gave up on {agents} at tick {tick}, saying: {msg.reason}"
                )
            log.warning("%s gave up on %s at tick %d: %s; their robots stay", host, agents, tick,
                        msg.reason)  # fmt: skip
            gone = {
                "host": msg.host,
                "agents": list(msg.agents),
                "tick": tick,
                "reason": msg.reason,
            }
            self.stats.gave_up = (*self.stats.gave_up, gone)

    def _resend(self) -> None:
        """Send every report not yet acknowledged again (a coordinator came up)."""
        kept = self.journal.unacked()
        if kept:
            log.info("sending reports of ticks %d..%d again", kept[0].tick, kept[-1].tick)
        for report in kept:
            self._metrics_out.send(report)

    def _tend_coordinator(self, changes: list[tuple[str, bool]]) -> None:
        """Take the coordinator's acks; send what it lacks when one (re)appears."""
        acked = self.acked
        while (got := self._acks_in.recv(0)) is not None:
            key, ack = got
            if ack.tick > self.lock.tick:  # no coordinator has what was never sent
                self._acks_in.reject(key, f"ack of tick {ack.tick} at tick {self.lock.tick}")
            else:
                acked = max(acked, ack.tick)
        if acked > self.acked:
            self.acked = acked
            self.journal.acked(acked)
        if (COORDINATOR, True) in changes:
            self._resend()

    def _keep_pace(self) -> None:
        """Wait while the world is `ahead_max` ticks past the coordinator's last ack (acks are
        taken every tick while commands are collected: only a world that is ahead looks here)."""
        since = None
        while self.lock.tick - self.acked >= self.params.ahead_max:
            self._tend_coordinator(self._changes(self.lock.tick))  # an ack may be waiting
            now = time.monotonic()
            if self.lock.tick - self.acked >= self.params.ahead_max and (
                since is None or now - since > 30.0
            ):
                log.warning("waiting for the coordinator: recorded to tick %d of %d",
                            self.acked, self.lock.tick)  # fmt: skip
                since = now
            time.sleep(0.01)

    def _wait_recorded(self, ticks: int) -> None:
        """Wait for the coordinator to ack the last tick (sending again to a restarted one), or
        to be gone without coming back for `end_timeout_s`."""
        gone_at = None
        while self.acked < ticks:
            changes = self._changes(ticks)
            self._tend_coordinator(changes)
            if COORDINATOR in self.presence.alive:
                gone_at = None
            else:
                gone_at = gone_at or time.monotonic()
                if time.monotonic() - gone_at > self.params.end_timeout_s:
                    log.warning("the coordinator is gone; the recording stops at tick %d",
                                self.acked)  # fmt: skip
                    return
            time.sleep(0.01)

    def _announce_end(self) -> None:
        """Tell every live agent the run is over: the observation of the tick past the last."""
        self.presence.poll()
        for name in self._names:
            if name in self.presence.alive:
                self._publish(name)

    def _publish(self, name: str) -> None:
        # One tick's observations share their inboxes' envelopes: each is converted once.
        if self._shared_tick != self.lock.tick:
            self._shared_tick, self._shared = self.lock.tick, {}
        self._obs_out[name].send(self.lock.observation(name), self._shared)
        if trace.ON:
            trace.mark("obs", self.lock.tick, name)

    def _changes(self, tick: int) -> list[tuple[str, bool]]:
        """Liveliness changes since the last look; an agent coming up has rejoined."""
        changes = self.presence.poll()
        if changes:
            now = time.monotonic()
            for name, up in changes:
                if up and name in self._obs_out:
                    self.stats.rejoined.append((name, tick))
                    self._back[name] = now
        return changes

    def _collect(self) -> tuple[dict[str, Command], list[tuple[str, bytes]]]:
        """This tick's commands, and each one's (agent, payload) in the order they came: publish
        every live agent's observation, then gather answers.

        Under the `skip` fault policy an agent that is down is not waited for: its command is a
        miss. Under `wait` (the default) the simulated clock pauses for it: the world waits for
        it to come back (a restart, a healed partition), sends it this tick's observation again,
        and takes its answer, for up to `fault_timeout_s` before counting a miss."""
        tick = self.lock.tick
        self._tend_coordinator(self._changes(tick))
        self._take_gave_up(tick)
        # Agents that came back lately (in this tick, an earlier one, or between ticks) are
        # asked again until they answer: when each was last sent this tick's observation.
        asked: dict[str, float] = {}
        if self._back:
            now = time.monotonic()
            self._back = {n: at for n, at in self._back.items() if now - at < BACK_S}
        if self._reasked:
            self._reasked = {(n, t) for n, t in self._reasked if t >= tick - REASKED_KEPT}
        wait = self.params.on_fault == "wait"
        # Under "wait" a live agent that does not answer is waited for as long as an absent one:
        # a hung process is its supervisor's to notice, kill and restart from its checkpoint.
        patience = self.params.fault_timeout_s if wait else self.params.deadline_s
        now = time.monotonic()
        # Each agent still owed an answer, and until when it may take to give it.
        due: dict[str, float] = {}
        for name in self._names:
            if name in self.presence.alive:
                self._publish(name)
                due[name] = now + patience
                if name in self._back:
                    asked[name] = now
            elif wait:
                due[name] = now + self.params.fault_timeout_s
        if trace.ON:
            trace.mark("published", tick)
        commands: dict[str, Command] = {}
        payloads: list[tuple[str, bytes]] = []
        while due:
            now = time.monotonic()
            changes = self._changes(tick)
            self._tend_coordinator(changes)
            for name, up in changes:
                if name in commands or name not in self._obs_out:
                    continue
                if up and (wait or name not in due):  # back: it answers this tick
                    self._publish(name)
                    due[name] = now + patience
                    asked[name] = now
                elif not up and name in due:
                    if wait:
                        due[name] = now + self.params.fault_timeout_s
                        log.warning("%s is gone at tick %d: waiting for it", name, tick)
                    else:
                        del due[name]
            if wait and not due.keys() <= self.presence.alive:  # waiting for an absent agent
                self._take_gave_up(tick)
            for name in [n for n, at in due.items() if at <= now]:
                del due[name]
                if wait:
                    log.warning("no command from %s for tick %d: it stays", name, tick)
            if not due:
                break
            for name, at in asked.items():  # (values change, keys do not)
                if now - at >= REASK_S and name in due and name in self.presence.alive:
                    if (name, tick) not in self._reasked:
                        log.info("%s came back at tick %d and has not answered: asking again "
                                 "every %g s", name, tick, REASK_S)  # fmt: skip
                    self._publish(name)
                    asked[name] = now
                    self._reasked.add((name, tick))
            got = self._commands_in.recv_payload(min(max(0.0, min(due.values()) - now), 0.05))
            if got is None:
                continue
            key, cmd, payload = got
            name = self.keys.last_chunk(key)
            if cmd.tick < tick:
                if (name, cmd.tick) not in self._reasked:
                    self.stats.late += 1
            elif name not in self._obs_out or cmd.tick > tick or name in commands:
                if name in commands and dict(payloads)[name] == payload:
                    continue  # the same answer again (to an observation sent again): taken once
                self._commands_in.reject(key, f"command for tick {cmd.tick} at tick {tick}")
            else:
                commands[name] = cmd
                payloads.append((name, payload))
                if trace.ON:
                    trace.mark("cmd", tick, name)
                due.pop(name, None)
        return commands, payloads

    def close(self) -> None:
        self.presence.close()
        self._commands_in.close()
        self._acks_in.close()
        self._gave_up_in.close()
        for sender in (*self._obs_out.values(), self._metrics_out):
            sender.close()
