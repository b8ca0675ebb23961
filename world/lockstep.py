"""The world's side of one lockstep tick, shared by the in-process runner and the world server.

At tick t each agent gets an Observation (its own position, its radio inbox, and for the UAV its
sightings); then `advance` takes whatever commands arrived, applies the radio to the outboxes
using positions at t (delivery at t+1), moves the robots and updates latency. A missing command
means "stay" and counts as a deadline miss; a command for another agent or tick, with moves the
robot cannot make, or an envelope not from its sender, is ignored and counted as rejected.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from comms.messages import Command, Envelope, Observation, TickReport
from comms.radio import Node, RadioParams, RadioStats, deliver
from world.sim import World
from world.visibility import line_of_sight


def moves_a_tick(aerial: bool, ugv_speed: int) -> int:
    """How many unit moves a robot makes a tick: a UGV `ugv_speed`, the UAV one. A command with
    more is dropped whole (and a plug-in's is refused before it is sent, agents.process)."""
    return 1 if aerial else ugv_speed


@dataclass(frozen=True)
class Member:
    name: str
    comm_range: float
    aerial: bool = False


class Lockstep:
    def __init__(
        self,
        world: World,
        ugv_names: list[str],
        ugv_comm_range: float,
        uav_name: str | None = None,
        uav_comm_range: float = 0.0,
        radio: RadioParams = RadioParams(),
        oracle_positions: bool = False,
    ) -> None:
        if len(ugv_names) != world.n_ugvs:
            raise ValueError(f"{len(ugv_names)} UGV names for {world.n_ugvs} UGVs")
        if (uav_name is None) != (world.uav_position is None):
            raise ValueError("a UAV name is needed exactly when the world has a UAV")
        self.world = world
        self.members = [Member(n, ugv_comm_range) for n in ugv_names]
        if uav_name is not None:
            self.members.append(Member(uav_name, uav_comm_range, aerial=True))
        self.uav_name = uav_name
        self.radio = radio
        self.oracle_positions = oracle_positions  # VPM-T: UGVs are told every true position
        self.stats = RadioStats()
        self.deadline_misses = 0
        self.misses = {m.name: 0 for m in self.members}  # deadline misses per agent
        self.rejected = 0
        self._inboxes: dict[str, tuple[Envelope, ...]] = {m.name: () for m in self.members}

    @property
    def names(self) -> list[str]:
        return [m.name for m in self.members]

    @property
    def tick(self) -> int:
        return self.world.tick

    def position(self, name: str) -> tuple[int, int]:
        if name == self.uav_name:
            return self.world.uav_position
        # Each member's index, made at the first look (not in __init__: a lockstep pickled
        # before it had one); `names.index` rebuilt the list at every call, 1600 a tick at 40.
        index = self.__dict__.get("_index")
        if index is None:
            index = self._index = {m.name: i for i, m in enumerate(self.members)}
        i = index.get(name)
        if i is None:
            raise ValueError(f"{name!r} is not a member of this run")
        return int(self.world.ugv_positions[i, 0]), int(self.world.ugv_positions[i, 1])

    def observation(self, name: str) -> Observation:
        sightings = ()
        if name == self.uav_name:
            sightings = tuple((i, r, c) for i, (r, c) in sorted(self.world.detections().items()))
        team = ()
        if self.oracle_positions and name != self.uav_name:
            team = tuple((i, int(r), int(c)) for i, (r, c) in enumerate(self.world.ugv_positions))
        return Observation(
            name, self.tick, self.position(name), self._inboxes[name], sightings, team
        )

    def _accept(self, member: Member, cmd: Command | None) -> Command | None:
        """The command if it is valid for this member and tick, else None (and counted)."""
        if cmd is None:
            self.deadline_misses += 1
            self.misses[member.name] += 1
            return None
        limit = self.move_limit(member.name)
        if cmd.agent != member.name or cmd.tick != self.tick or len(cmd.moves) > limit:
            self.rejected += 1
            return None
        return cmd

    def move_limit(self, name: str) -> int:
        """How many unit moves agent `name`'s robot makes a tick (`moves_a_tick`)."""
        return moves_a_tick(name == self.uav_name, self.world.params.ugv_speed)

    def _outbox(self, member: Member, cmd: Command | None) -> list[Envelope]:
        if cmd is None:
            return []
        good = [e for e in cmd.outbox if e.sender == member.name and e.tick == self.tick]
        self.rejected += len(cmd.outbox) - len(good)
        return good

    def _line_of_sight(self, a: tuple[int, int], b: tuple[int, int]) -> bool:
        return line_of_sight(self.world.occupancy, a, b)

    def advance(self, commands: Mapping[str, Command | None]) -> TickReport:
        """Apply one tick of commands; returns the world's report of the new tick."""
        accepted = {m.name: self._accept(m, commands.get(m.name)) for m in self.members}
        nodes = [Node(m.name, self.position(m.name), m.comm_range, m.aerial) for m in self.members]
        outboxes = {m.name: self._outbox(m, accepted[m.name]) for m in self.members}
        delivery = deliver(nodes, outboxes, self.tick, self.radio, self._line_of_sight)
        self.stats.add(delivery.stats)
        ugv_moves = [
            accepted[m.name].moves if accepted[m.name] is not None else ()
            for m in self.members
            if not m.aerial
        ]
        uav_move = None
        if self.uav_name is not None and accepted[self.uav_name] is not None:
            uav_move = next(iter(accepted[self.uav_name].moves), 0)
        result = self.world.step(ugv_moves, uav_move)
        self._inboxes = dict(delivery.inboxes)
        lat = self.world.latency.values
        l_max = self.world.params.latency.l_max
        return TickReport(
            tick=result.tick,
            avg_latency=result.avg_latency,
            ugv_positions=self.world.ugv_positions.astype(np.int32),
            uav_position=self.world.uav_position,
            latency_q=np.round(lat / l_max * 255).astype(np.uint8),
            links=delivery.links,
            sent=self.stats.sent,
            delivered=self.stats.delivered,
            dropped_range=self.stats.dropped_range,
            dropped_other=self.stats.dropped_other,
            deadline_misses=self.deadline_misses,
            rejected_bad=self.rejected,
        )
