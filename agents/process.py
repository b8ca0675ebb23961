"""One agent in its own OS process: the lockstep loop around an already-built Agent.

It waits for its observation, steps the agent, and answers with the command and then telemetry.
It knows nothing of Zenoh or scenarios: the entry module (deploy/runtime/agent_main.py) builds the agent and
the link. A fresh process (a restart) takes whatever tick the world is at; afterwards it takes only
newer ticks, and never one past the end of the run, so a forged far-future observation cannot
derail it.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Protocol

from agents.base import Agent
from comms.messages import Command, Observation, Telemetry


class Link(Protocol):
    """What the loop needs from the transport (comms.transport.AgentLink)."""

    @property
    def rejected(self) -> int: ...

    def observations(self, timeout: float) -> list[Observation]: ...

    def ignore(self, why: str) -> None: ...

    def send_command(self, cmd: Command) -> None: ...

    def send_telemetry(self, telemetry: Telemetry) -> None: ...

    def world_seen(self) -> bool: ...

    def world_gone(self) -> bool: ...


def usable(obs: Observation, name: str, last: int, ticks: int) -> bool:
    """An observation this agent should act on: its own, newer than the last, inside the run."""
    return obs.agent == name and last < obs.tick < ticks


def run_agent(
    agent: Agent,
    link: Link,
    ticks: int,
    poll_s: float = 0.2,
    world_timeout_s: float = 60.0,
) -> int:
    """Step `agent` on every observation until the world is gone, then return 0.

    Returns 1 if the world never showed up within `world_timeout_s`. A world that goes away early
    is the world's failure, reported by whoever watches it, not this agent's.
    """
    last = -1
    started = time.monotonic()
    while True:
        batch = link.observations(poll_s)
        good = []
        for obs in batch:
            if usable(obs, agent.name, last, ticks):
                good.append(obs)
            else:
                link.ignore(f"observation for {obs.agent} at tick {obs.tick} (last {last})")
        if good:
            good.sort(key=lambda o: o.tick)
            obs = good.pop()  # behind after a slow step: act on the newest
            for stale in good:
                link.ignore(f"superseded observation for tick {stale.tick}")
            link.send_command(agent.step(obs))
            telemetry = dataclasses.replace(agent.telemetry(), rejected_bad=link.rejected)
            link.send_telemetry(telemetry)
            last = obs.tick
            continue
        if link.world_gone():
            return 0
        if not link.world_seen() and time.monotonic() - started > world_timeout_s:
            return 1
