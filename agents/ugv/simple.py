"""Baseline UGVs without beliefs: one that stays put and one that random-walks."""

from __future__ import annotations

import numpy as np

from comms.messages import Beacon, Command, Envelope, Observation, Telemetry
from world.grid import DELTAS, apply_move

BASELINES = ("random", "stay")  # the planner names of RandomWalkUGV and StayUGV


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
    """`speed` unit moves a tick, each uniform over the directions that lead to a free cell."""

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
        for _ in range(self.speed):
            options = [
                m for m in range(1, len(DELTAS)) if apply_move(self.occupancy, pos, m) != pos
            ]
            move = int(self.rng.choice(options)) if options else 0
            pos = apply_move(self.occupancy, pos, move)
            moves.append(move)
        beacon = Envelope(self.name, obs.tick, Beacon(obs.position))
        return Command(self.name, obs.tick, tuple(moves), (beacon,))

    def telemetry(self) -> Telemetry:
        return Telemetry(self.name, self._tick)
