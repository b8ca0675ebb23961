"""An example plug-in planner: what `ugv.planner = "module:factory"` expects, in a page.

    vpm run --set 'ugv.planner="agents.ugv.examples:GreedyLatencyUGV"'

`GreedyLatencyUGV(ctx, rng)` is the factory: the class itself. Each tick it steps to whichever of
staying or its four neighbours would show it the most believed latency, where its belief is
only what it has seen itself (no radio, no teammates): a cell last seen k ticks ago is believed
at min(l_max, k * rate), a cell never seen at the scenario's initial latency. Ties are broken at
random with the agent's own generator, so a run is still a pure function of the scenario's seed.
It is a one-step-greedy baseline, not a good planner: compare it with `vpm` in
`vpm experiment horizon --planners vpm,agents.ugv.examples:GreedyLatencyUGV`.
"""

from __future__ import annotations

import numpy as np

from agents.base import UGVContext
from comms.messages import Beacon, Command, Envelope, Observation, Telemetry
from world.grid import DELTAS, apply_move


class GreedyLatencyUGV:
    def __init__(self, ctx: UGVContext, rng: np.random.Generator) -> None:
        self.name = ctx.name  # commands must carry the agent's own name
        self.occupancy = ctx.occupancy
        self.table = ctx.table
        self.rng = rng
        lat = ctx.scenario.latency
        self.l_max, self.rate, self.initial = lat.l_max, lat.rate, lat.initial_latency
        self.last_seen = np.full(ctx.occupancy.shape, -1, dtype=np.int64)  # -1: never
        self._tick = 0
        self._path = np.zeros((0, 2), dtype=np.int32)

    def _belief(self, t: int) -> np.ndarray:
        seen = self.last_seen >= 0
        out = np.full(self.occupancy.shape, self.initial)
        out[seen] = np.minimum(self.l_max, (t - self.last_seen[seen]) * self.rate)
        out[self.occupancy] = 0.0
        return out

    def step(self, obs: Observation) -> Command:
        t, here = obs.tick, obs.position
        self._tick = t
        self.last_seen[self.table.mask(here)] = t  # what it sees now
        belief = self._belief(t + 1)  # after this tick's move
        options: dict[tuple[int, int], int] = {}
        for m in range(len(DELTAS)):  # a blocked move lands on `here`: staying (0) keeps it
            options.setdefault(apply_move(self.occupancy, here, m), m)
        scores = {cell: float(belief[self.table.mask(cell)].sum()) for cell in options}
        best = max(scores.values())
        ties = [cell for cell, score in scores.items() if score == best]
        target = ties[int(self.rng.integers(len(ties)))]
        self._path = np.array([target], dtype=np.int32)
        beacon = Envelope(self.name, t, Beacon(here))  # heard by teammates, if they listen
        return Command(self.name, t, (options[target],), (beacon,))

    def telemetry(self) -> Telemetry:
        return Telemetry(self.name, self._tick, path=self._path)
