"""One agent in its own OS process: the lockstep loop around an already-built Agent.

It waits for its observation, steps the agent, and answers with the command and then telemetry.
It knows nothing of Zenoh or scenarios: the entry module (deploy/runtime/agent_main.py) builds the
agent and the link. A fresh process (a restart) takes whatever tick the world is at; afterwards it
takes only newer ticks, and never one past the end of the run, so a forged far-future observation
cannot derail it.

A plug-in's command and telemetry (`check`) are checked in its own process as their receivers
would decode them: what cannot be encoded, or would be refused, or is a command not its own for
this tick, ends the process with AGENT_OUTPUT and the reason in its log. A restart would step the
same way again, and the world, dropping what it refuses, would wait for an answer that never came.

With a checkpoint store, every step is saved (the observation logged, or the whole state) before
its command is sent; a process restarted from them resumes at the step it last took, and answers
the world asking again for that tick with the same command: it never steps twice. The world asks
again, too, when a rejoined agent has not answered for a while (world.server.REASK_S); an
observation that comes twice is stepped once and is not counted as refused.

The run is over when the world sends the observation of tick `ticks` (one past the last), or when
the world, gone after the agent's last tick, stays gone. A world that vanishes mid-run is waited
for: across machines that is what a network partition looks like, and the agent rejoins, keeping
its beliefs, when the link heals.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Sequence
from typing import Protocol

from agents.base import UAV_NAME, Agent
from comms import trace
from comms.messages import BadMessage, Command, Observation, Telemetry, decode, encode

log = logging.getLogger(__name__)

WORLD_LOST = 3  # exit code: the world went away mid-run and did not come back
AGENT_OUTPUT = 5  # exit code: the agent's own output cannot go on the wire (AgentOutputError)


class AgentOutputError(ValueError):
    """An agent's command or telemetry that is not a valid message on the wire."""


def on_the_wire(message, kind: type, name: str, tick: int, max_moves: int | None = None):
    """`message` as its receiver would decode it, or AgentOutputError naming the agent and the
    tick: for what msgpack cannot encode, what the codec refuses, and a command the world would
    drop (world.lockstep): one that is not `name`'s for `tick` (under `wait` the world would then
    wait on it), or has more than `max_moves` moves, or sends an envelope not from `name` at
    `tick` (the robot would stay, or the envelope vanish, counted only in `rejected_bad`)."""
    if not isinstance(message, kind):
        raise AgentOutputError(
            f"{name}, tick {tick}: it gave a {type(message).__name__}, not a {kind.__name__}"
        )
    try:
        payload = encode(message)
    except (TypeError, ValueError, OverflowError) as e:  # what msgpack raises for what it cannot
        raise AgentOutputError(
            f"{name}, tick {tick}: its {kind.__name__} cannot be encoded: {type(e).__name__}: {e}"
        ) from e
    try:
        decoded = decode(payload, kind)
    except BadMessage as e:
        raise AgentOutputError(f"{name}, tick {tick}: its {kind.__name__} is refused: {e}") from e
    if kind is Command:
        _commanded(decoded, name, tick, max_moves)
    return decoded


def _commanded(command: Command, name: str, tick: int, max_moves: int | None) -> None:
    """AgentOutputError for a decoded command the world would drop, in whole or in part."""
    if (command.agent, command.tick) != (name, tick):
        raise AgentOutputError(
            f"{name}, tick {tick}: its Command is for {command.agent} at tick {command.tick}"
        )
    if max_moves is not None and len(command.moves) > max_moves:
        raise AgentOutputError(
            f"{name}, tick {tick}: its Command has {len(command.moves)} moves, and {name} makes "
            f"at most {max_moves} a tick" + ("" if name == UAV_NAME else " (ugv.speed)")
        )
    for envelope in command.outbox:
        if (envelope.sender, envelope.tick) != (name, tick):
            raise AgentOutputError(
                f"{name}, tick {tick}: its outbox holds an envelope from {envelope.sender} at "
                f"tick {envelope.tick} (an agent sends only its own, of this tick)"
            )


class Store(Protocol):
    """Where each step goes before its command is sent (deploy.runtime.checkpoint.StepStore)."""

    def save(self, agent: Agent, obs: Observation, command: Command) -> None: ...

    def full_due(self) -> bool:
        """Whether the next save is of the whole state (a restart resumes from it)."""
        ...


class Link(Protocol):
    """What the loop needs from the transport (comms.transport.AgentLink)."""

    @property
    def rejected(self) -> int: ...

    def observations(self, timeout: float) -> list[Observation]: ...

    def ignore(self, why: str) -> None: ...

    def send_command(self, cmd: Command) -> None: ...

    def send_telemetry(self, telemetry: Telemetry) -> None: ...

    def flush_telemetry(self) -> None: ...

    def world_seen(self) -> bool: ...

    def world_gone(self) -> bool: ...


def _refused(message, kind: type, name: str, tick: int, max_moves: int | None = None) -> bool:
    """Whether `on_the_wire` refuses `message`; logs why."""
    try:
        on_the_wire(message, kind, name, tick, max_moves)
    except AgentOutputError as e:
        log.error("%s", e)
        return True
    return False


def usable(obs: Observation, name: str, last: int, ticks: int) -> bool:
    """An observation this agent should act on: its own, newer than the last, inside the run."""
    return obs.agent == name and last < obs.tick < ticks


def _log_gap(name: str, tick: int, last: int, gaps: int) -> None:
    """Say that `name` steps `tick` without having stepped every tick since `last`: the world
    went on without it (`--on-fault skip`, or a step slower than the ticks), or it came back from
    a checkpoint older than the world's tick, which a power cut can leave (checkpoints are not
    fsynced). Under `--on-fault wait` after a kill neither happens, and the run is the clean
    run's; with a gap it is not. The first gap is a warning; under skip gaps can come every tick,
    so of the later ones only the 2nd, 4th, 8th, ... are logged (info), with their count."""
    if gaps > 1 and gaps & (gaps - 1):
        return
    missed = f"tick {last + 1}" if tick == last + 2 else f"ticks {last + 1}..{tick - 1}"
    log.log(
        logging.WARNING if gaps == 1 else logging.INFO,
        "%s steps tick %d without having stepped %s: the world went on without it, or its "
        "checkpoint was behind the world's (a power cut); the run is not the clean run's from here"
        "%s",
        name, tick, missed, "" if gaps == 1 else f" (gap {gaps}; logged at powers of two)",
    )  # fmt: skip


def run_agent(
    agent: Agent,
    link: Link,
    ticks: int,
    poll_s: float = 0.2,
    world_timeout_s: float = 60.0,
    rejoin_timeout_s: float = 300.0,
    store: Store | None = None,
    resume: tuple[int, Command] | None = None,
    check: bool = False,
    max_moves: int | None = None,
    replayed: Sequence[Telemetry] = (),
) -> int:
    """Step `agent` on every observation until the run is over, then return 0.

    `resume` is (tick, command) of the step a restored agent last took; `check`: pass each
    command and telemetry through `on_the_wire` first (for a plug-in's), with `max_moves` the
    robot's moves a tick. Returns 1 if the world never showed up within `world_timeout_s`,
    WORLD_LOST if it went away before the run's last tick and stayed away for
    `rejoin_timeout_s`, and AGENT_OUTPUT (after logging why) if a check failed.

    Telemetry goes out in batches (comms.transport.AgentLink), sent early where waiting could
    lose it or hold up the recording: before a whole save (a restart resumes from it and can make
    again only the telemetry of the steps after it: `replayed`, sent first), before a step that
    plans, and after the run's last step.
    """
    last, answered = resume if resume is not None else (-1, None)
    gaps = 0  # times it stepped a tick with the one before it not stepped (see _log_gap)
    for telemetry in replayed:
        if check and _refused(telemetry, Telemetry, agent.name, telemetry.tick):
            return AGENT_OUTPUT
        link.send_telemetry(dataclasses.replace(telemetry, rejected_bad=link.rejected))
    link.flush_telemetry()
    plans = getattr(agent, "plans", None)
    started = time.monotonic()
    gone_since: float | None = None
    while True:
        batch = link.observations(poll_s)
        good = []
        again = False
        for obs in batch:
            if obs.agent == agent.name and obs.tick == ticks:
                return 0  # the world's word that the run is over
            if usable(obs, agent.name, last, ticks):
                good.append(obs)
            elif obs.agent == agent.name and obs.tick == last and answered is not None:
                again = True  # the world did not get our answer (a restart, a partition)
            else:
                link.ignore(f"observation for {obs.agent} at tick {obs.tick} (last {last})")
        if good:
            good.sort(key=lambda o: o.tick)
            obs = good.pop()  # behind after a slow step: act on the newest
            if good:  # the others: each older tick is superseded (one twice: asked again)
                for stale in sorted({o.tick for o in good} - {obs.tick}):
                    link.ignore(f"superseded observation for tick {stale}")
            if obs.tick > last + 1:
                gaps += 1
                _log_gap(agent.name, obs.tick, last, gaps)
            if trace.ON:
                trace.mark("obs", obs.tick)
            if plans is not None and plans(obs.tick):
                link.flush_telemetry()  # the recording need not wait for a planning step
            answered = agent.step(obs)
            if trace.ON:
                trace.mark("stepped", obs.tick)
            if check and _refused(answered, Command, agent.name, obs.tick, max_moves):
                return AGENT_OUTPUT
            last = obs.tick
            if store is not None:
                if store.full_due():
                    link.flush_telemetry()  # a restart cannot make what came before again
                store.save(agent, obs, answered)  # before it is sent: exactly once
                if trace.ON:
                    trace.mark("saved", obs.tick)
            again = True
        if again:
            telemetry = agent.telemetry()
            if check and _refused(telemetry, Telemetry, agent.name, last):
                return AGENT_OUTPUT
            telemetry = dataclasses.replace(telemetry, rejected_bad=link.rejected)
            link.send_command(answered)
            if trace.ON:
                trace.mark("sent", last)
            link.send_telemetry(telemetry)
            if last >= ticks - 1:
                link.flush_telemetry()
            if trace.ON:
                trace.mark("telemetry", last)
            continue
        now = time.monotonic()
        if link.world_gone():
            if last >= ticks - 1:
                return 0
            if gone_since is None:
                gone_since = now
                log.warning(
                    "the world is gone after tick %d of %d: waiting up to %g s for it",
                    last,
                    ticks,
                    rejoin_timeout_s,
                )
            elif now - gone_since > rejoin_timeout_s:
                log.error("the world did not come back within %g s", rejoin_timeout_s)
                return WORLD_LOST
            continue
        if gone_since is not None:
            log.info("the world is back (%.1f s away)", now - gone_since)
            gone_since = None
        if not link.world_seen() and now - started > world_timeout_s:
            return 1
