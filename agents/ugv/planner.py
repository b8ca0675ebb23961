"""Algorithm 1 of the paper: one UGV's planning round on its own beliefs.

    for i in 1..I:  X <- sample(P_r);  S_i <- simulate(X, L_r)
    L_r <- updateLatency(S);  P_r <- updatePosition(S);  path <- findBestPath(r, S)

Positions are table rows (indices of free cells, see world.visibility); `positions` of a robot are
the cells it stands on at ticks 1..tq of the extended horizon. Randomness comes only from the `rng`
passed in: RRT samples are drawn here and handed to the kernels.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from fractions import Fraction
from typing import NamedTuple

import numba
import numpy as np
from numba import njit, prange

from agents.params import PlannerParams
from agents.ugv.objective import (
    TICK,
    Horizon,
    Sight,
    SightArrays,
    add_path,
    base_costs_near,
    latency_after,
    or_path,
)
from agents.ugv.rrt import (
    build_rrt,
    distinct_candidates,
    greedy_chain,
    greedy_chain_in,
    rrt_tree_paths,
    with_chain,
)
from agents.ugv.tree import tree_gains, tree_gains_in
from world.visibility import VisibilityTable, disk_offsets


class RRTMap(NamedTuple):
    """What growing an RRT needs of the map besides its cells (see rrt.build_rrt), by name."""

    grid_index: np.ndarray
    """(rows, cols): each cell's table row, -1 for obstacles."""
    edge_masks: np.ndarray
    """Visibility masks within one RRT edge of each cell."""
    offset_k: np.ndarray
    """(2 reach + 1, 2 reach + 1): an offset's bit in edge_masks, -1 beyond an edge."""
    reach: int
    """The longest edge, in whole cells."""


class PlannerMap:
    """What planning needs of the (known) map, computed once per agent."""

    def __init__(self, table: VisibilityTable, rrt_edge: float, sight: Sight | None = None) -> None:
        """`sight` is `Sight(table)` if it was built already (the world's latency field walks
        the same lists): read only, so both may hold one."""
        self.table = table
        self.sight = sight if sight is not None else Sight(table)
        self.lists = SightArrays.of(self.sight)
        self.n_free = self.sight.n_free
        self.free_rc = self.sight.free_rc
        self.free_index_grid = self.sight.grid_index
        edge_table = VisibilityTable.build(table.occupancy, rrt_edge)
        self.edge_masks = edge_table.masks
        self.reach = int(np.floor(rrt_edge))
        side = 2 * self.reach + 1
        self.offset_k = np.full((side, side), -1, dtype=np.int64)
        for k, (dr, dc) in enumerate(disk_offsets(rrt_edge)):
            self.offset_k[dr + self.reach, dc + self.reach] = k
        self.rrt = RRTMap(self.free_index_grid, self.edge_masks, self.offset_k, self.reach)

    def row(self, cell: tuple[int, int]) -> int:
        return int(self.free_index_grid[cell[0], cell[1]])

    def cells(self, rows: np.ndarray) -> np.ndarray:
        return self.free_rc[np.asarray(rows, dtype=np.int64)]


def grow_tree(
    pm: PlannerMap,
    root: int,
    params: PlannerParams,
    rng: np.random.Generator,
    l0: np.ndarray | None = None,
):
    """An RRT rooted at `root`: (nodes, parent, paths (n, tq), length); path 0 is staying put.
    With `params.rollout` and the believed latency `l0`, a greedy rollout hangs from the root."""
    samples = rng.integers(0, pm.n_free, size=20 * params.rrt_nodes)
    nodes, parent = build_rrt(
        root,
        samples,
        params.rrt_nodes,
        params.rrt_edge,
        pm.free_rc,
        pm.free_index_grid,
        pm.edge_masks,
        pm.offset_k,
        pm.reach,
    )
    if params.rollout and l0 is not None:
        chain = greedy_chain(
            root, params.tq, l0, params.rate, params.l_max, pm.free_rc, pm.free_index_grid,
            pm.lists.vis_ptr, pm.lists.vis_idx,
        )  # fmt: skip
        nodes, parent = with_chain(nodes, parent, chain)
    paths, length = rrt_tree_paths(nodes, parent, params.tq, pm.free_rc, pm.free_index_grid)
    return nodes, parent, paths, length


def grow_rrt(pm: PlannerMap, root: int, params: PlannerParams, rng: np.random.Generator):
    """The distinct candidate paths (k, tq) of an RRT rooted at `root`; row 0 is staying put."""
    nodes, parent, paths, length = grow_tree(pm, root, params, rng)
    return paths[distinct_candidates(parent, length, params.tq)]


def reach_limits(vis_range: float, tq: int) -> tuple[int, int]:
    """The interaction reach of robots with vision `vis_range` over a horizon of `tq` ticks, as
    the two integers `apart` compares with: (2 tq, the largest integer <= 2 (2 vis_range)^2).

    A robot stands, at ticks 1..tq, on cells at most tq unit moves from where it starts (RRT paths
    and rollouts are 4-connected walks): inside the L1 ball of radius tq around its start. It sees
    cells at most `vis_range` (Euclidean) from where it stands. Two robots starting at a and b see
    a common cell only if two of their standing cells are at most 2 vis_range apart, and the
    differences of their standing cells all lie in the L1 ball of radius 2 tq around b - a. So if
    that ball is farther than 2 vis_range from the origin, no cell is seen by both within the
    horizon: the path one of them chooses changes none of the other's gains. See `beyond_reach`.
    """
    return 2 * int(tq), int(math.floor(2 * (2 * Fraction(vis_range)) ** 2))


@njit(cache=True, nogil=True)
def apart(dr: int, dc: int, two_tq: int) -> int:
    """Twice the squared Euclidean distance from the offset (dr, dc) to the nearest point of the
    L1 ball of radius two_tq around the origin (0 inside it); an integer, so compared exactly."""
    x, y = abs(dr), abs(dc)
    if x + y <= two_tq:
        return 0
    if x - y > two_tq:  # nearest to the corner (two_tq, 0)
        return 2 * ((x - two_tq) ** 2 + y * y)
    if y - x > two_tq:  # nearest to the corner (0, two_tq)
        return 2 * (x * x + (y - two_tq) ** 2)
    d = x + y - two_tq  # nearest to the side x + y = two_tq, at distance d / sqrt(2)
    return d * d


def beyond_reach(dr: int, dc: int, vis_range: float, tq: int) -> bool:
    """Robots whose starts are (dr, dc) apart cannot see a common cell within the horizon."""
    two_tq, limit = reach_limits(vis_range, tq)
    return apart(dr, dc, two_tq) > limit


def sample(position_belief: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One particle per robot from (N, P) particles (table rows) -> (N,) positions."""
    n, p = position_belief.shape
    return position_belief[np.arange(n), rng.integers(0, p, size=n)]


@njit(cache=True, nogil=True)
def _simulated(xs, me, free_rc, two_tq, limit) -> np.ndarray:
    """(S, N): robot j is simulated in simulation s, sampled on xs[s, j]: robot `me` always, a
    teammate unless it is beyond the interaction reach of `me` (two_tq and limit from
    `reach_limits`; a negative two_tq: nobody is)."""
    sims, n = xs.shape
    kept = np.ones((sims, n), dtype=np.bool_)
    if two_tq < 0:
        return kept
    for s in range(sims):
        for j in range(n):
            dr = free_rc[xs[s, j], 0] - free_rc[xs[s, me], 0]
            dc = free_rc[xs[s, j], 1] - free_rc[xs[s, me], 1]
            kept[s, j] = j == me or apart(dr, dc, two_tq) <= limit
    return kept


def simulation_samples(
    pm: PlannerMap, xs: np.ndarray, me: int, params: PlannerParams, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """The RRT samples of the robots simulated in each simulation, drawn for them alone: a
    teammate beyond the interaction reach (with `params.prune`) is not simulated, and at 40 UGVs
    that is 84% of them, whose 10 x 40 x 1000 samples a round were drawn for nothing (1.3 ms of a
    27 ms round). Returns (rows (R, 20 rrt_nodes), row (S, N)): robot j's samples in simulation s are
    rows[row[s, j]], and row[s, j] is -1 for a teammate not simulated.

    The rows come, in (s, j) order, from a generator seeded by one draw of `rng`, so `rng` moves
    on by that one draw however many robots are simulated: what the round draws after the
    simulations (the robot's own RRT) does not depend on the pruning."""
    two_tq, limit = reach_limits(pm.table.radius, params.tq) if params.prune else (-1, 0)
    kept = _simulated(xs, me, pm.free_rc, two_tq, limit)
    row = np.full(kept.shape, -1, dtype=np.int64)
    row[kept] = np.arange(int(kept.sum()))
    own = np.random.default_rng(int(rng.integers(2**63)))
    rows = own.integers(0, pm.n_free, size=(int(kept.sum()), 20 * params.rrt_nodes))
    return rows, row


class Work(NamedTuple):
    """Map-sized scratch for simulations, one row per slot (a slot runs one simulation at a
    time), kept from round to round. Made afresh for every simulation, its nine arrays took up
    to 4 ms at 250x250 when the OS had to hand over and zero new pages, and 2-7% of a 40-UGV
    round's simulations as measured. Between simulations every array is as `new_work` made it
    except `base` and `base_cost`, which a simulation sets itself, and `touched`, whose contents
    are never read before written."""

    visits: np.ndarray  # (slots, n_free) uint64, 0: a path's visits being gathered (path_visits)
    touched: np.ndarray  # (slots, n_free) int64: the cells those visits touch
    since: np.ndarray  # (slots, n_free) int64, -1: the tick a cell came into a path's view
    base: np.ndarray  # (slots, n_free) uint64: the visits of the paths given so far
    base_cost: np.ndarray  # (slots, n_free) float: each cell's cost given `base`
    seen_at: np.ndarray  # (slots, n_free) TICK, -1: the greedy rollout's scratch
    walk_since: np.ndarray  # (slots, n_free) int64, -1: the tree walk's state (walk_state)
    walk_seen: np.ndarray  # (slots, n_free) uint64, 0
    walk_cur: np.ndarray  # (slots, 1, n_free) float, 0


def new_work(n_free: int, slots: int) -> Work:
    """Scratch for `slots` simulations at a time on a map of `n_free` cells."""
    return Work(
        visits=np.zeros((slots, n_free), dtype=np.uint64),
        touched=np.zeros((slots, n_free), dtype=np.int64),
        since=np.full((slots, n_free), -1, dtype=np.int64),
        base=np.zeros((slots, n_free), dtype=np.uint64),
        base_cost=np.zeros((slots, n_free)),
        seen_at=np.full((slots, n_free), -1, dtype=TICK),
        walk_since=np.full((slots, n_free), -1, dtype=np.int64),
        walk_seen=np.zeros((slots, n_free), dtype=np.uint64),
        walk_cur=np.zeros((slots, 1, n_free)),
    )


_kept = threading.local()  # each thread's Work, reused from round to round


def _work(n_free: int, slots: int) -> Work:
    """This thread's scratch for the map size and slot count, kept for the next round (one per
    thread: in-process, every agent on the same map shares it)."""
    work = getattr(_kept, "work", None)
    if work is None or work.visits.shape != (slots, n_free):
        work = _kept.work = new_work(n_free, slots)
    return work


@njit(cache=True, nogil=True)
def _rollout_starts(xs, row) -> tuple[np.ndarray, np.ndarray]:
    """The distinct cells the simulated robots start on, in any simulation, and which of them
    each starts on: (cells (K,), which (S, N), -1 where a robot is not simulated). A greedy
    rollout (rrt.greedy_chain) depends only on its start and the round's believed latency, and
    the robots' samples share their starts: at 40 UGVs on 250x250, the 74 robots simulated in a
    round (the planning robot in each of the 10 simulations among them) started on 14 cells."""
    sims, n = xs.shape
    starts = np.empty(sims * n, dtype=np.int64)
    m = 0
    for s in range(sims):
        for j in range(n):
            if row[s, j] >= 0:
                starts[m] = xs[s, j]
                m += 1
    cells = np.unique(starts[:m])
    which = np.full((sims, n), -1, dtype=np.int64)
    for s in range(sims):
        for j in range(n):
            if row[s, j] >= 0:
                which[s, j] = np.searchsorted(cells, xs[s, j])
    return cells, which


@njit(cache=True, nogil=True)
def _simulate_one(
    x, rows, row, order, me, n_nodes, edge, chains, lengths, which, sight, rrt, h, l0_cost,
    positions, team, work, slot,
):  # fmt: skip
    """One simulation: RRTs from the sampled positions x (N,), then robot by robot in `order`
    the path that lowers the objective most given those already given. Fills `positions`
    (N, tq) and `team` (n_free,): the ticks on which robot `me`'s teammates see each cell.
    Robot j's RRT samples are rows[row[j]]; a teammate with none (row[j] < 0: beyond the
    interaction reach, see `simulation_samples`) is not simulated: it stays on x[j] and sees
    nothing. Robot j's greedy rollout, hung from its RRT's root, is chains[which[j]] (made by
    `_simulate_all` for the starts `_rollout_starts` found; -1: no rollout). Uses row `slot` of
    the scratch `work` and leaves it as `Work` says. Returns how many were skipped."""
    free_rc, vis_ptr, vis_idx = sight.free_rc, sight.vis_ptr, sight.vis_idx
    step_ptr, step_idx = sight.step_ptr, sight.step_idx
    grid_index = rrt.grid_index
    prefix, tq, rate, l_max, sat = h.prefix, h.tq, h.rate, h.l_max, h.sat
    n_free = free_rc.shape[0]
    visits, touched, since = work.visits[slot], work.touched[slot], work.since[slot]
    base, base_cost = work.base[slot], work.base_cost[slot]
    base[:] = 0
    base_cost[:] = l0_cost
    # Scratch for every teammate's tree walk, left as it was found.
    walk_since = work.walk_since[slot]
    walk_seen, walk_cur = work.walk_seen[slot], work.walk_cur[slot]
    skipped = 0
    for j in order:
        if row[j] < 0:
            positions[j] = x[j]
            skipped += 1
            continue
        nodes, parent = build_rrt(
            x[j], rows[row[j]], n_nodes, edge, free_rc, grid_index, rrt.edge_masks, rrt.offset_k,
            rrt.reach,
        )  # fmt: skip
        if which[j] >= 0:
            nodes, parent = with_chain(nodes, parent, chains[which[j], : lengths[which[j]]])
        paths, length = rrt_tree_paths(nodes, parent, tq, free_rc, grid_index)
        gains = tree_gains_in(
            nodes, parent, paths, length, sight, base.reshape(1, n_free),
            base_cost.reshape(1, n_free), h, walk_since, walk_seen, walk_cur,
        )  # fmt: skip
        best = paths[np.argmax(gains)]  # the first of equals: staying put (0) wins ties
        positions[j] = best
        add_path(
            best, free_rc, vis_ptr, vis_idx, step_ptr, step_idx, base, base_cost, prefix, tq,
            rate, l_max, sat, visits, touched, since,
        )  # fmt: skip
        if j != me:
            or_path(
                best, tq, free_rc, vis_ptr, vis_idx, step_ptr, step_idx, team, visits,
                touched, since,
            )  # fmt: skip
    return skipped


@njit(cache=True, nogil=True, parallel=True)
def _simulate_all(
    xs, rows, row, orders, me, n_nodes, edge, rollout, sight, rrt, h, l0, work
):  # fmt: skip
    """Every simulation, in parallel, one slot of `work` each at a time: they are independent,
    each writes only its own rows and leaves its slot as it found it, so results depend neither
    on the thread count nor on the slots. Returns (positions (S, N, tq), team (S, n_free),
    teammates skipped (S,))."""
    sims, n = xs.shape
    slots = work.visits.shape[0]
    positions = np.empty((sims, n, h.tq), dtype=np.int64)
    team = np.zeros((sims, sight.free_rc.shape[0]), dtype=np.uint64)
    skipped = np.zeros(sims, dtype=np.int64)
    l0_cost = h.prefix[h.tq]  # every cell's cost when no robot sees it
    # Each distinct start's rollout once, before the simulations that hang it from their RRTs.
    if rollout:
        cells, which = _rollout_starts(xs, row)
    else:
        cells, which = np.empty(0, dtype=np.int64), np.full((sims, n), -1, dtype=np.int64)
    chains = np.empty((cells.shape[0], h.tq), dtype=np.int64)
    lengths = np.zeros(cells.shape[0], dtype=np.int64)
    for slot in prange(slots):
        for u in range(slot, cells.shape[0], slots):
            chain = greedy_chain_in(
                cells[u], h.tq, l0, h.rate, h.l_max, sight.free_rc, rrt.grid_index,
                sight.vis_ptr, sight.vis_idx, work.seen_at[slot],
            )  # fmt: skip
            chains[u, : chain.shape[0]] = chain
            lengths[u] = chain.shape[0]
    for slot in prange(slots):
        for s in range(slot, sims, slots):
            skipped[s] = _simulate_one(
                xs[s], rows, row[s], orders[s], me, n_nodes, edge, chains, lengths, which[s],
                sight, rrt, h, l0_cost, positions[s], team[s], work, slot,
            )  # fmt: skip
    return positions, team, skipped


def simulate(
    pm: PlannerMap,
    xs: np.ndarray,
    me: int,
    horizon: Horizon,
    params: PlannerParams,
    rng: np.random.Generator,
    l0: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The paper's simulate, for each row of sampled positions xs (I, N): RRTs from the sampled
    positions, then in a random robot order each robot greedily gets the path that lowers the
    objective most given the paths already given. Returns every robot's path (I, N, tq) and the
    teammates' visit masks (I, n_free) for robot `me`.

    With `params.prune` (beyond the paper), a teammate sampled beyond the interaction reach of
    `me` (`reach_limits`) is not simulated (it stays put and sees nothing): its path could change
    none of `me`'s gains directly. The random draws are the same either way, so when nobody is that far the result is
    bit-identical to simulating everyone. `simulate_pruned` also says how many were skipped."""
    positions, team, _ = simulate_pruned(pm, xs, me, horizon, params, rng, l0)
    return positions, team


def simulate_pruned(
    pm: PlannerMap,
    xs: np.ndarray,
    me: int,
    horizon: Horizon,
    params: PlannerParams,
    rng: np.random.Generator,
    l0: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`simulate`, plus the number of teammates skipped in each simulation (I,)."""
    sims, n = xs.shape
    rows, row = simulation_samples(pm, xs, me, params, rng)
    orders = np.stack([rng.permutation(n) for _ in range(sims)])
    slots = max(1, min(sims, numba.get_num_threads()))
    try:
        return _simulate_all(
            xs,
            rows,
            row,
            orders,
            me,
            params.rrt_nodes,
            params.rrt_edge,
            params.rollout and l0 is not None,
            pm.lists,
            pm.rrt,
            horizon,
            np.zeros(pm.n_free) if l0 is None else l0,
            _work(pm.n_free, slots),
        )
    except BaseException:
        # Stopped partway (a Ctrl-C or a timeout, in plain Python): the scratch may not be as
        # `Work` says, so the next round makes its own.
        _kept.work = None
        raise


@njit(cache=True, nogil=True, parallel=True)
def _latency_after_all(bases, l0, ticks, rate, l_max) -> np.ndarray:
    """Each cell's mean over the simulations; cells in parallel, each summed in simulation order
    (so the same sums for any number of threads)."""
    out = np.zeros(l0.shape[0])
    for c in prange(l0.shape[0]):
        for s in range(bases.shape[0]):
            out[c] += latency_after(bases[s, c], l0[c], ticks, rate, l_max)
    return out / bases.shape[0]


def update_latency(bases: np.ndarray, l0: np.ndarray, params: PlannerParams) -> np.ndarray:
    """Expected latency after tp ticks given the teammates' simulated paths, averaged over the
    simulations (the robot's own future observations are added as they really happen)."""
    return _latency_after_all(bases, l0, params.tp, params.rate, params.l_max)


def update_position(
    positions: np.ndarray, n_particles: int, tp: int, rng: np.random.Generator
) -> np.ndarray:
    """New particles (N, P): drawn from the robots' simulated positions (I, N, tq) at tick tp."""
    at_tp = positions[:, :, tp - 1].T  # (N, I)
    pick = rng.integers(0, at_tp.shape[1], size=(at_tp.shape[0], n_particles))
    return np.take_along_axis(at_tp, pick, axis=1)


def own_tree_costs(pm: PlannerMap, root: int, bases: np.ndarray, horizon: Horizon) -> np.ndarray:
    """Each cell's cost given `bases` (S, n_free), as `objective.base_costs_all` gives it, for
    every cell a tree grown at `root` can see within the horizon: its paths are 4-connected
    walks of at most tq steps, and a cell is seen from at most the vision range away. The others
    are not computed, and their entries hold whatever was in memory."""
    row, col = pm.free_rc[root]
    reach = horizon.tq + int(math.floor(pm.table.radius))
    out = np.empty(bases.shape)
    return base_costs_near(bases, horizon, pm.free_index_grid, int(row), int(col), reach, out)


def find_best_path(
    pm: PlannerMap,
    root: int,
    bases: np.ndarray,
    horizon: Horizon,
    params: PlannerParams,
    rng: np.random.Generator,
    l0: np.ndarray | None = None,
) -> tuple[np.ndarray, float]:
    """The robot's own RRT from its true position; the path of length tq that lowers the
    objective most on average over the simulations. Returns (positions (tq,), mean gain)."""
    nodes, parent, paths, length = grow_tree(pm, root, params, rng, l0)
    costs = own_tree_costs(pm, root, bases, horizon)
    gains = tree_gains(nodes, parent, paths, length, pm.lists, bases, costs, horizon)
    best = int(np.argmax(gains))  # the first of equals: staying put (0) wins ties
    return paths[best], float(gains[best])


@dataclass(frozen=True, eq=False)
class RoundResult:
    path: np.ndarray  # (tq,) table rows, ticks 1..tq
    gain: float
    particles: np.ndarray | None  # (N, P) new position belief, None without one
    expected_latency: np.ndarray | None  # latency after tp from teammates' simulated visits
    skipped: int = 0  # teammates not simulated (beyond the interaction reach), over all sims


def plan_round(
    pm: PlannerMap,
    me: int,
    position_belief: np.ndarray,
    l0: np.ndarray,
    params: PlannerParams,
    rng: np.random.Generator,
    n_particles: int = 10,
    alone: bool = False,
) -> RoundResult:
    """One planning round of Algorithm 1 for robot `me`, whose own row of `position_belief`
    (N, P) holds its true position. `alone` (VPM-O): no belief about the teammates, so no
    simulations: the robot plans as if it were the only one."""
    horizon = Horizon.build(l0, params.tq, params.rate, params.l_max)
    root = int(position_belief[me, 0])
    if alone:
        empty = np.zeros((1, pm.n_free), dtype=np.uint64)
        path, gain = find_best_path(pm, root, empty, horizon, params, rng, l0)
        return RoundResult(path, gain, None, None)
    xs = np.stack([sample(position_belief, rng) for _ in range(params.simulations)])
    positions, bases, skipped = simulate_pruned(pm, xs, me, horizon, params, rng, l0)
    expected = update_latency(bases, l0, params)
    particles = update_position(positions, n_particles, params.tp, rng)
    path, gain = find_best_path(pm, root, bases, horizon, params, rng, l0)
    return RoundResult(path, gain, particles, expected, int(skipped.sum()))
