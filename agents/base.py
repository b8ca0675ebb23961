"""What every agent is: a seeded object whose `step(observation)` returns a command."""

from __future__ import annotations

from typing import Protocol

from comms.messages import Command, Observation, Telemetry


class Agent(Protocol):
    """A decision maker. It holds all its state, never reads the truth, another agent's memory or
    a clock; the same object runs in the in-process runner and in its own process."""

    name: str

    def step(self, obs: Observation) -> Command: ...

    def telemetry(self) -> Telemetry: ...


def ugv_name(index: int) -> str:
    return f"ugv-{index}"


UAV_NAME = "uav"


def ugv_index(name: str) -> int | None:
    """The index in `ugv-<i>`, or None for any other name."""
    prefix = "ugv-"
    if name.startswith(prefix) and name[len(prefix) :].isdigit():
        return int(name[len(prefix) :])
    return None
