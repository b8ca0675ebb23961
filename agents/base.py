"""What every agent is: a seeded object whose `step(observation)` returns a command."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from comms.messages import Command, Observation, Telemetry

if TYPE_CHECKING:  # (world.visibility imports numba, which a supervisor need not: agents/params.py)
    from world.visibility import VisibilityTable


class Agent(Protocol):
    """A decision maker. It holds all its state, never reads the truth, another agent's memory or
    a clock; the same object runs in the in-process runner and in its own process."""

    name: str

    def step(self, obs: Observation) -> Command: ...

    def telemetry(self) -> Telemetry: ...


@dataclass(frozen=True, eq=False)
class UGVContext:
    """What a UGV planner is built from: `factory(ctx, rng) -> Agent` for a plug-in planner
    (scenario key `ugv.planner = "module:factory"`). All of it is common knowledge: the map, the
    team's start, the scenario. Nothing here is the truth of a running world."""

    name: str  # "ugv-<index>": the name its commands must carry
    index: int
    occupancy: np.ndarray  # (rows, cols) bool, True = blocked
    table: VisibilityTable  # exact visibility at ugv.vis_range: table.mask((r, c)) -> bool grid
    ugv_starts: np.ndarray  # (N, 2) every UGV's start cell (row, col), this one's included
    scenario: Any  # the whole deploy.scenario.config.Scenario, e.g. scenario.ugv.tq, scenario.latency.rate


def ugv_name(index: int) -> str:
    return f"ugv-{index}"


UAV_NAME = "uav"


def ugv_index(name: str) -> int | None:
    """The index in `ugv-<i>`, or None for any other name."""
    prefix = "ugv-"
    if name.startswith(prefix) and name[len(prefix) :].isdigit():
        return int(name[len(prefix) :])
    return None
