"""The world server: the lockstep tick loop over Zenoh, with the world's truth held in a Lockstep.

Each tick it publishes every live agent its own Observation, collects one Command per agent until
all are in or the deadline passes (a missing one means "stay" and is counted by the Lockstep),
advances the Lockstep, and publishes the TickReport on the metrics key. Liveliness tokens say who
is up: an agent that goes down is not waited for, and one that comes up mid-tick (a restart) is sent
the current tick's observation at once and rejoins there. The run starts only once the coordinator
and every agent are up, and ends only when the coordinator, having recorded every report, is gone. At the end every live
agent is sent the observation of the tick past the last, which tells it the run is over.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from typing import Any

from comms.keys import COORDINATOR, WORLD, Keys
from comms.messages import Command
from comms.transport import Presence, Receiver, Sender
from world.lockstep import Lockstep

log = logging.getLogger(__name__)


class ServerError(RuntimeError):
    """The run cannot go on (an agent or the coordinator never came up)."""


@dataclass(frozen=True)
class ServerParams:
    deadline_s: float = 10.0  # how long to wait for the commands of one tick
    start_timeout_s: float = 180.0  # how long to wait for everyone to come up
    end_timeout_s: float = 60.0  # how long to wait for the coordinator to finish recording
    rate_hz: float | None = None  # at most this many ticks a second (None: as fast as they come)


@dataclass
class ServerStats:
    ready_at: float = 0.0  # time.time() when everyone was up
    first_tick_at: float = 0.0  # time.time() when tick 0's observations went out
    tick_s: list[float] = field(default_factory=list)  # wall time of each tick, publish to report
    late: int = 0  # commands for a past tick (their agent missed its deadline)
    rejected: int = 0  # bad payloads and commands for a future tick, a duplicate or no agent
    rejoined: list[tuple[str, int]] = field(default_factory=list)  # (agent, tick) of each rejoin


class WorldServer:
    def __init__(self, lock: Lockstep, session: Any, keys: Keys, params: ServerParams) -> None:
        """`session`: an open session from comms.session (the run's router)."""
        self.lock = lock
        self.keys = keys
        self.params = params
        self.stats = ServerStats()
        self._names = lock.names
        self._commands_in = Receiver(session, keys.all_cmd, Command)
        self._obs_out = {n: Sender(session, keys.obs(n)) for n in self._names}
        self._metrics_out = Sender(session, keys.metrics, express=False)
        self.presence = Presence(session, keys, WORLD)

    def run(self, ticks: int) -> ServerStats:
        """Wait for everyone, run `ticks` ticks, wait for the coordinator to finish."""
        missing = self.presence.wait_for([COORDINATOR, *self._names], self.params.start_timeout_s)
        if missing:
            raise ServerError(
                f"not up after {self.params.start_timeout_s:g} s: {', '.join(sorted(missing))}"
            )
        self.stats.ready_at = time.time()
        self.presence.poll()  # the start is not a rejoin
        period = 1.0 / self.params.rate_hz if self.params.rate_hz else 0.0
        for _ in range(ticks):
            started = time.perf_counter()
            if not self.stats.first_tick_at:
                self.stats.first_tick_at = time.time()
            commands = self._collect()
            report = self.lock.advance(commands)
            self.stats.rejected = self._commands_in.rejected
            self._metrics_out.send(
                dataclasses.replace(report, rejected_bad=report.rejected_bad + self.stats.rejected)
            )
            self.stats.tick_s.append(time.perf_counter() - started)
            if period:
                time.sleep(max(0.0, started + period - time.perf_counter()))
        self._announce_end()
        if self.presence.wait_gone(COORDINATOR, self.params.end_timeout_s):
            log.warning("the coordinator did not finish within %g s", self.params.end_timeout_s)
        return self.stats

    def _announce_end(self) -> None:
        """Tell every live agent the run is over: the observation of the tick past the last."""
        self.presence.poll()
        for name in self._names:
            if name in self.presence.alive:
                self._publish(name)

    def _publish(self, name: str) -> None:
        self._obs_out[name].send(self.lock.observation(name))

    def _changes(self, tick: int) -> list[tuple[str, bool]]:
        """Liveliness changes of agents since the last look; an agent coming up has rejoined."""
        changes = [(n, up) for n, up in self.presence.poll() if n in self._obs_out]
        self.stats.rejoined += [(n, tick) for n, up in changes if up]
        return changes

    def _collect(self) -> dict[str, Command]:
        """This tick's commands: publish every live agent's observation, then gather answers."""
        tick = self.lock.tick
        self._changes(tick)
        waiting = {n for n in self._names if n in self.presence.alive}
        for name in self._names:
            if name in waiting:
                self._publish(name)
        commands: dict[str, Command] = {}
        deadline = time.monotonic() + self.params.deadline_s
        while waiting:
            for name, up in self._changes(tick):
                if name in commands:
                    continue
                if up and name not in waiting:  # a restarted agent: it rejoins at this tick
                    self._publish(name)
                    waiting.add(name)
                elif not up:
                    waiting.discard(name)
            left = deadline - time.monotonic()
            if left <= 0:
                break
            got = self._commands_in.recv(min(left, 0.05))
            if got is None:
                continue
            key, cmd = got
            name = self.keys.last_chunk(key)
            if cmd.tick < tick:
                self.stats.late += 1
            elif name not in self._obs_out or cmd.tick > tick or name in commands:
                self._commands_in.reject(key, f"command for tick {cmd.tick} at tick {tick}")
            else:
                commands[name] = cmd
                waiting.discard(name)
        return commands

    def close(self) -> None:
        self.presence.close()
        self._commands_in.close()
        for sender in (*self._obs_out.values(), self._metrics_out):
            sender.close()
