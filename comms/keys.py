"""Every Zenoh key of a run, built in one place: `vpm/<run>/<kind>[/<agent>]`."""

from __future__ import annotations

import re
from dataclasses import dataclass

PREFIX = "vpm"
# One key chunk: no '/', no wildcard or selector characters.
_CHUNK = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")

WORLD = "world"  # liveliness names of the two non-agent processes
COORDINATOR = "coordinator"


def _chunk(text: str, what: str) -> str:
    if not _CHUNK.fullmatch(text):
        raise ValueError(
            f"{what} {text!r} is not a valid key chunk (letters, digits, '.', '_', '-')"
        )
    return text


# A host knows only the world's endpoint, not the run id: it asks every run behind it.
ANY_RUN_SPEC = f"{PREFIX}/*/spec"


@dataclass(frozen=True)
class Keys:
    """The key layout of run `run` (docs/design.md, Keys)."""

    run: str

    def __post_init__(self) -> None:
        _chunk(self.run, "run id")

    @property
    def root(self) -> str:
        return f"{PREFIX}/{self.run}"

    def obs(self, agent: str) -> str:
        """World -> agent: the agent's Observation for the current tick."""
        return f"{self.root}/obs/{_chunk(agent, 'agent')}"

    def cmd(self, agent: str) -> str:
        """Agent -> world: the agent's Command for the current tick."""
        return f"{self.root}/cmd/{_chunk(agent, 'agent')}"

    def telemetry(self, agent: str) -> str:
        """Agent -> coordinator: the agent's Telemetry after each step."""
        return f"{self.root}/telemetry/{_chunk(agent, 'agent')}"

    def alive(self, name: str) -> str:
        """Liveliness token of a process of the run (an agent, the world or the coordinator)."""
        return f"{self.root}/alive/{_chunk(name, 'process')}"

    @property
    def spec(self) -> str:
        """World -> hosts (a queryable): the run's RunSpec, scenario and files."""
        return f"{self.root}/spec"

    @property
    def metrics(self) -> str:
        """World -> coordinator: one TickReport per tick."""
        return f"{self.root}/metrics"

    @property
    def ack(self) -> str:
        """Coordinator -> world and agents: the Ack of the last tick recorded for good."""
        return f"{self.root}/ack"

    @property
    def gave_up(self) -> str:
        """Agent host -> world: a GaveUp, the host's supervisor has stopped some agents for good."""
        return f"{self.root}/gaveup"

    @property
    def all_cmd(self) -> str:
        return f"{self.root}/cmd/*"

    @property
    def all_obs(self) -> str:
        return f"{self.root}/obs/*"

    @property
    def all_telemetry(self) -> str:
        return f"{self.root}/telemetry/*"

    @property
    def all_alive(self) -> str:
        return f"{self.root}/alive/*"

    @property
    def everything(self) -> str:
        return f"{self.root}/**"

    def last_chunk(self, key: str) -> str:
        """The agent (or process) name a concrete key ends with."""
        return key.rsplit("/", 1)[-1]
