"""A UGV that patrols on its own beliefs (the paper's VPM, VPM-T and VPM-O planners).

It holds a position belief (particles per teammate) and a latency belief (a value and the tick
of the observation behind it, per free cell), both built only from what it sees, hears on the
radio and predicts. Each tick:

1. read the inbox: a teammate's beacon means it was in range (its particles collapse onto where it
   said it was, and it is sent our latency belief if it has not had it this round); a teammate's
   latency belief is merged cell by cell, the more recent observation winning; the UAV's sightings
   collapse the particles of the UGVs it saw;
2. latency belief: every cell grows by `rate`, the cells it sees now are 0 (observed now);
3. at the start of a planning round (every tp ticks): fold in what the last round's simulations
   expected the teammates to have seen, re-anchor on relayed positions (gossip), carry every
   teammate's particles from the tick they describe to now by the UGV random walk (a position
   heard, seen or relayed k ticks ago is k ticks old), then run Algorithm 1 (agents.ugv.planner)
   and keep the first tp ticks of the best path;
4. send a beacon; take one unit step toward the plan's next cell.

The plan is a queue of target cells, not of moves, and the observed position is the truth: each
step heads for the first target from where the robot is, and a target is consumed only once the
robot is seen on it after a command aimed at it. So a missed command (the world never got it, or
the agent missed ticks) is retried instead of shifting the rest of the plan off its cells; a
robot off course walks a shortest free path back to the target. Without faults this issues
exactly the moves of the planned path.
"""

from __future__ import annotations

import time
from collections import deque

import numpy as np

from agents.base import ugv_index
from agents.params import PlannerParams, UGVParams
from agents.uav.lpf import motion_kernel
from agents.ugv.planner import PlannerMap, plan_round
from comms.messages import (
    Beacon,
    Command,
    Detections,
    Envelope,
    LatencyShare,
    Observation,
    Telemetry,
)
from world.grid import DELTAS, random_walk_moves
from world.visibility import VisibilityTable


def ugv_params(sc_ugv, latency) -> UGVParams:
    """UGVParams from a scenario's [ugv] section and latency parameters (duck-typed, so agents/
    needs nothing from deploy/)."""
    return UGVParams(
        planner=sc_ugv.planner,
        particles=sc_ugv.particles,
        speed=sc_ugv.speed,
        gossip=sc_ugv.gossip,
        planner_params=PlannerParams(
            tp=sc_ugv.tp,
            tq=sc_ugv.tq,
            simulations=sc_ugv.simulations,
            rrt_nodes=sc_ugv.rrt_nodes,
            rrt_edge=sc_ugv.rrt_edge,
            rate=latency.rate,
            l_max=latency.l_max,
            rollout=sc_ugv.rollout,
            prune=sc_ugv.prune,
        ),
    )


class LatencyBelief:
    """Believed latency of every free cell and the tick of the observation behind it (-1: none)."""

    def __init__(self, n_free: int, initial: float, l_max: float, rate: float) -> None:
        self.values = np.full(n_free, float(initial))
        self.stamps = np.full(n_free, -1, dtype=np.int32)
        self.l_max = l_max
        self.rate = rate

    def grow(self) -> None:
        np.minimum(self.values + self.rate, self.l_max, out=self.values)

    def observe(self, cells: np.ndarray, tick: int) -> None:
        self.values[cells] = 0.0
        self.stamps[cells] = tick

    def expect(self, expected: np.ndarray) -> None:
        """Fold in predicted latency (the teammates' likely sightings): never raises a value."""
        np.minimum(self.values, expected, out=self.values)

    def share(self) -> LatencyShare:
        q = np.round(self.values / self.l_max * 255.0).astype(np.uint8)
        return LatencyShare(q, self.stamps.copy())

    def merge(self, share: LatencyShare) -> int:
        """Take the partner's value wherever its observation is more recent; returns how many."""
        if share.values_q.shape != self.values.shape:
            return 0
        newer = share.stamps > self.stamps
        self.values[newer] = share.values_q[newer].astype(np.float64) / 255.0 * self.l_max
        self.stamps[newer] = share.stamps[newer]
        return int(newer.sum())


class VPMAgent:
    # Read-only map knowledge a fresh build holds too: not copied into checkpoints.
    checkpoint_static = ("pm",)

    def __init__(
        self,
        name: str,
        index: int,
        table: VisibilityTable,
        ugv_starts: np.ndarray,
        params: UGVParams,
        rng: np.random.Generator,
        initial_latency: float = 1.0,
        planner_map: PlannerMap | None = None,
    ) -> None:
        self.name = name
        self.index = index
        self.params = params
        self.rng = rng
        pp = params.planner_params
        self.pm = planner_map or PlannerMap(table, pp.rrt_edge)
        starts = np.array([self.pm.row(tuple(p)) for p in np.asarray(ugv_starts)])
        # Deployment is common knowledge: every UGV starts out knowing where the team starts.
        self.particles = np.repeat(starts[:, None], params.particles, axis=1)
        # Freshest known position of every UGV (table row, tick), and the tick of the knowledge
        # each teammate's particles were last anchored to.
        self.known = np.stack([starts, np.zeros_like(starts)], axis=1)
        self.anchor = np.zeros(len(starts), dtype=np.int64)
        # The tick each UGV's particles describe: a collapse's (when it was heard or seen), or
        # the next round start's after a round's updatePosition. Aged to now before planning.
        self.belief_tick = np.zeros(len(starts), dtype=np.int64)
        self.latency = LatencyBelief(self.pm.n_free, initial_latency, pp.l_max, pp.rate)
        self._expected: np.ndarray | None = None
        # The planned cells still to reach (table rows), and the target the last command aimed
        # at (-1: none); see the module docstring.
        self._targets: deque[int] = deque()
        self._aimed = -1
        self._path = np.zeros(0, dtype=np.int64)
        self._plan_end = (-1, -1)  # (table row, tick): where the current plan ends, and when
        self._last_share: dict[str, int] = {}
        self._tick = 0
        self._plan_s = 0.0

    @property
    def n_ugvs(self) -> int:
        return len(self.particles)

    def _collapse(self, who: int, cell: tuple[int, int], tick: int) -> None:
        """Direct knowledge that UGV `who` was on `cell` at `tick` (none older than what its
        particles are anchored to displaces them)."""
        if 0 <= who < self.n_ugvs and who != self.index and tick >= self.anchor[who]:
            self.particles[who, :] = self.pm.row(cell)
            self.belief_tick[who] = tick
            self._learn(who, cell, tick)
            self.anchor[who] = tick

    def _learn(self, who: int, cell: tuple[int, int], tick: int) -> None:
        if 0 <= who < self.n_ugvs and who != self.index and tick > self.known[who, 1]:
            row = self.pm.row(cell)
            if row >= 0:
                self.known[who] = (row, tick)

    def _read_inbox(self, obs: Observation) -> list[str]:
        """Apply what the radio brought; returns the teammates heard (in range last tick)."""
        heard = []
        for env in obs.inbox:
            body, sender = env.body, ugv_index(env.sender)
            if isinstance(body, Beacon) and sender is not None:
                self._collapse(sender, body.position, env.tick)
                heard.append(env.sender)
                if self.params.gossip:
                    for who, r, c, tick in body.known:
                        self._learn(who, (r, c), tick)
            elif isinstance(body, LatencyShare) and env.to == self.name:
                self.latency.merge(body)
            elif isinstance(body, Detections):
                for who, r, c in body.ugvs:
                    self._collapse(who, (r, c), body.seen_tick)
        for who, r, c in obs.teammates:  # VPM-T: the oracle tells every true position
            self._collapse(who, (r, c), obs.tick)
        return heard

    def _use_gossip(self) -> None:
        """At a round start: re-anchor every teammate whose freshest known position is newer
        than what its particles come from (a plan's end, or a sighting relayed by others)."""
        for who in range(self.n_ugvs):
            row, tick = self.known[who]
            if who != self.index and tick > self.anchor[who]:
                self.particles[who, :] = row
                self.anchor[who] = tick
                self.belief_tick[who] = tick

    def _age_beliefs(self, t: int) -> None:
        """Carry each teammate's particles from the tick they describe to `t` by the UGV random
        walk (world.grid.random_walk_moves: stay included, a blocked move a stay), `speed` unit
        moves a tick, each particle on its own: a point heard `age` ticks ago becomes a cloud of
        where the teammate may be now. Draws from the agent's generator, teammates in order."""
        steps = self.params.speed
        for who in range(self.n_ugvs):
            age = t - int(self.belief_tick[who])
            if who == self.index or age <= 0:
                continue
            cells = self.pm.cells(self.particles[who])
            moves = random_walk_moves(self.rng, (len(cells), age * steps))
            motion_kernel(self.pm.table.occupancy, cells, moves, DELTAS)
            self.particles[who] = self.pm.free_index_grid[cells[:, 0], cells[:, 1]]
            self.belief_tick[who] = t

    def load_kernels(self) -> None:
        """Load (from numba's cache) the one kernel a later step needs that the first does not:
        the teammates' random walk (`_age_beliefs`). The agent is left as it was. A host's zygote
        calls it before it forks the agents, which then share the loaded kernel instead of each
        loading it (about 3 ms) at its first aging of a belief."""
        cells = self.pm.cells(self.particles[self.index, :1])
        motion_kernel(
            self.pm.table.occupancy,
            cells,
            random_walk_moves(np.random.default_rng(0), (1, 1)),
            DELTAS,
        )

    def plans(self, tick: int) -> bool:
        """Whether the step of `tick` starts a planning round (what is worth a thread of its
        own, deploy.runtime.local.Stepper)."""
        return tick % self.params.planner_params.tp == 0

    def step(self, obs: Observation) -> Command:
        t = obs.tick
        self._tick = t
        self._plan_s = 0.0
        me = self.pm.row(obs.position)
        self.particles[self.index, :] = me
        heard = self._read_inbox(obs)
        if t > 0:
            self.latency.grow()
        vp = self.pm.sight.vis_ptr
        self.latency.observe(self.pm.sight.vis_idx[vp[me] : vp[me + 1]], t)
        # Only a reached target is consumed: a stay step or a revisit of the current cell is
        # still the plan's next cell until a command has aimed at it.
        if self._targets and me == self._aimed == self._targets[0]:
            self._targets.popleft()
        tp = self.params.planner_params.tp
        if self.plans(t):
            self._plan_round(me)
        move = self._move_toward_target(me)
        outbox = [Envelope(self.name, t, self._beacon(obs.position, t))]
        for partner in heard:
            if t - self._last_share.get(partner, -tp) >= tp:
                outbox.append(Envelope(self.name, t, self.latency.share(), to=partner))
                self._last_share[partner] = t
        return Command(self.name, t, (move,), tuple(outbox))

    def _beacon(self, position: tuple[int, int], t: int) -> Beacon:
        if not self.params.gossip:
            return Beacon(position)
        row, end = self._plan_end
        self.known[self.index] = (row, end) if end > t else (self.pm.row(position), t)
        cells = self.pm.cells(self.known[:, 0])
        known = tuple(
            (k, int(cells[k, 0]), int(cells[k, 1]), int(self.known[k, 1]))
            for k in range(self.n_ugvs)
        )
        return Beacon(position, known)

    def _plan_round(self, me: int) -> None:
        t0 = time.perf_counter()
        if self._expected is not None:
            self.latency.expect(self._expected)
        if self.params.gossip and self.params.planner == "vpm":
            self._use_gossip()
        if self.params.planner != "vpm-o":  # VPM-O keeps no position belief
            self._age_beliefs(self._tick)
        pp = self.params.planner_params
        result = plan_round(
            self.pm,
            self.index,
            self.particles,
            self.latency.values,
            pp,
            self.rng,
            n_particles=self.params.particles,
            alone=self.params.planner == "vpm-o",
        )
        if result.particles is not None and self.params.planner == "vpm":
            mine = self.particles[self.index].copy()
            self.particles = result.particles
            self.particles[self.index] = mine
            self.belief_tick[:] = self._tick + pp.tp  # updatePosition: positions at tp
        self._expected = result.expected_latency
        self._path = result.path[: pp.tp]
        self._plan_end = (int(self._path[-1]), self._tick + pp.tp)
        self._targets = deque(int(row) for row in self._path)
        self._aimed = -1
        self._plan_s = time.perf_counter() - t0

    def _move_toward_target(self, me: int) -> int:
        """One unit move from table row `me` toward the plan's next cell; 0 without a plan."""
        if not self._targets:
            self._aimed = -1
            return 0
        self._aimed = self._targets[0]
        here, goal = self.pm.cells(np.array([me, self._aimed]))
        step = (int(goal[0] - here[0]), int(goal[1] - here[1]))
        if step in _MOVE_CODE:  # on it (a stay step) or next to it: the common, on-course case
            return _MOVE_CODE[step]
        # Off course (missed commands): walk back along a shortest free path.
        return _first_step(
            self.pm.free_index_grid, (int(here[0]), int(here[1])), (int(goal[0]), int(goal[1]))
        )

    def telemetry(self) -> Telemetry:
        particles = self.pm.cells(self.particles.reshape(-1)).reshape(self.n_ugvs, -1, 2)
        if self.params.planner == "vpm-o":  # keeps no position belief
            particles = np.zeros((0, 0, 2), dtype=np.int32)
        return Telemetry(
            self.name,
            self._tick,
            plan_s=self._plan_s,
            path=self.pm.cells(self._path).astype(np.int32).reshape(-1, 2),
            particles=particles.astype(np.int32),
        )


_MOVE_CODE = {(int(dr), int(dc)): m for m, (dr, dc) in enumerate(DELTAS)}


def _first_step(grid_index: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> int:
    """The first unit move of a shortest 4-connected path over free cells (grid_index >= 0)
    from start to goal, 0 (stay) when there is none or start is goal. Neighbours are tried in
    DELTAS order, so the choice is deterministic."""
    if start == goal:
        return 0
    rows, cols = grid_index.shape
    first: dict[tuple[int, int], int] = {start: 0}  # cell -> first move of the path to it
    queue = deque([start])
    while queue:
        cell = queue.popleft()
        for move in range(1, len(DELTAS)):
            r, c = cell[0] + int(DELTAS[move, 0]), cell[1] + int(DELTAS[move, 1])
            nxt = (r, c)
            if not (0 <= r < rows and 0 <= c < cols) or grid_index[r, c] < 0 or nxt in first:
                continue
            first[nxt] = first[cell] or move
            if nxt == goal:
                return first[nxt]
            queue.append(nxt)
    return 0
