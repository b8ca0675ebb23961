"""Baseline UGVs without beliefs: one that stays put and one that random-walks."""

from __future__ import annotations

import numpy as np

from comms.messages import Beacon, Command, Envelope, Observation, Telemetry
from world.grid import STAY, apply_move, random_walk_moves


class StayUGV:
    """Never moves; still beacons, so the radio has something to carry."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._tick = 0

    def step(self, obs: Observation) -> Command:
        self._tick = obs.tick
        return Command(
            self.name, obs.tick, (), (Envelope(self.name, obs.tick, Beacon(obs.position)),)
        )

    def telemetry(self) -> Telemetry:
        return Telemetry(self.name, self._tick)


class RandomWalkUGV:
    """`speed` unit moves a tick, each uniform over stay, N, S, E, W, a blocked move being a stay:
    the UGV random walk of world.grid.random_walk_moves, the very model the UAV's L-PF assumes."""

    def __init__(self, name: str, occupancy: np.ndarray, speed: int, rng: np.random.Generator):
        self.name = name
        self.occupancy = occupancy
        self.speed = speed
        self.rng = rng
        self._tick = 0

    def step(self, obs: Observation) -> Command:
        self._tick = obs.tick
        pos = obs.position
        moves = []
        for move in random_walk_moves(self.rng, self.speed).tolist():
            new = apply_move(self.occupancy, pos, move)
            # A blocked move is sent as the stay it amounts to, so the world counts no refusal.
            moves.append(move if new != pos else STAY)
            pos = new
        beacon = Envelope(self.name, obs.tick, Beacon(obs.position))
        return Command(self.name, obs.tick, tuple(moves), (beacon,))

    def telemetry(self) -> Telemetry:
        return Telemetry(self.name, self._tick)
