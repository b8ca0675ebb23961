"""Algorithm 1's steps: simulate (the parallel driver adds nothing to one simulation, and the
teammates' visits it returns are those of the paths it gave them), updatePosition, updateLatency,
a round alone (VPM-O), and a whole round against the plain reference implementation."""

from __future__ import annotations

import numba
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.ugv import reference
from agents.ugv.objective import Horizon, reference_visits
from agents.ugv.planner import (
    PlannerMap,
    PlannerParams,
    Work,
    _rollout_starts,
    _simulate_one,
    _work,
    beyond_reach,
    new_work,
    plan_round,
    sample,
    simulate,
    simulate_pruned,
    simulation_samples,
    update_latency,
    update_position,
)
from agents.ugv.reference import masks_by_cell, reference_round
from agents.ugv.rrt import greedy_chain
from world.maps import random_map
from world.visibility import VisibilityTable


@pytest.fixture(scope="module")
def pm():
    occ = random_map(30, 30, 5, (3, 7), np.random.default_rng(2))
    return PlannerMap(VisibilityTable.build(occ, 4), 4.0)


@pytest.mark.parametrize("rollout", [False, True])
@pytest.mark.parametrize("seed", [0, 1])
def test_simulate_is_its_simulations_one_by_one(pm, seed, rollout):
    rng = np.random.default_rng(seed)
    n, sims, me = 4, 6, 1
    params = PlannerParams(tp=5, tq=20, simulations=sims, rrt_nodes=20, rollout=rollout)
    belief = rng.integers(0, pm.n_free, size=(n, 3))
    l0 = rng.random(pm.n_free)
    h = Horizon.build(l0, params.tq, params.rate, params.l_max)
    xs = np.stack([sample(belief, rng) for _ in range(sims)])
    state = rng.bit_generator.state
    positions, team = simulate(pm, xs, me, h, params, rng, l0)

    rng.bit_generator.state = state  # the same draws as simulate's
    rows, row = simulation_samples(pm, xs, me, params, rng)
    orders = np.stack([rng.permutation(n) for _ in range(sims)])
    l0_cost = h.prefix[h.tq]
    work = new_work(pm.n_free, 1)  # one slot, for every simulation in turn
    for s in range(sims):
        one_positions = np.empty((n, params.tq), dtype=np.int64)
        one_team = np.zeros(pm.n_free, dtype=np.uint64)
        # Each robot's rollout made for it alone (simulate makes one per distinct start).
        chains = np.zeros((n, params.tq), dtype=np.int64)
        lengths = np.zeros(n, dtype=np.int64)
        which = np.where(row[s] >= 0, np.arange(n), -1) if rollout else np.full(n, -1)
        for j in range(n):
            chain = greedy_chain(
                xs[s, j], params.tq, l0, params.rate, params.l_max, pm.free_rc,
                pm.free_index_grid, pm.lists.vis_ptr, pm.lists.vis_idx,
            )  # fmt: skip
            chains[j, : len(chain)], lengths[j] = chain, len(chain)
        _simulate_one(
            xs[s], rows, row[s], orders[s], me, params.rrt_nodes, params.rrt_edge, chains,
            lengths, which, pm.lists, pm.rrt, h, l0_cost, one_positions, one_team, work, 0,
        )  # fmt: skip
        np.testing.assert_array_equal(positions[s], one_positions)
        np.testing.assert_array_equal(team[s], one_team)

        # Oracle: the team mask is every teammate's visits, straight from the visible lists.
        want = np.zeros(pm.n_free, dtype=np.uint64)
        for j in range(n):
            if j == me:
                continue
            for c, ticks in reference_visits(positions[s, j], pm.sight).items():
                want[c] |= np.uint64(sum(1 << (t - 1) for t in ticks))
        np.testing.assert_array_equal(team[s], want)


def test_rollout_starts_are_each_simulated_robot_s_start_once():
    xs = np.array([[5, 9, 5, 2], [9, 9, 7, 2], [5, 3, 5, 2]])
    row = np.array([[0, 1, -1, 2], [3, 4, 5, -1], [6, -1, 7, 8]])
    cells, which = _rollout_starts(xs, row)
    np.testing.assert_array_equal(cells, [2, 5, 7, 9])  # 3 starts only a robot not simulated
    np.testing.assert_array_equal(which >= 0, row >= 0)
    np.testing.assert_array_equal(cells[which[row >= 0]], xs[row >= 0])


def test_simulations_leave_their_kept_scratch_as_they_found_it(pm):
    # The scratch is kept from round to round, so a round must give the same whatever ran
    # before it in that scratch, and leave it as `Work` says for the next.
    params = PlannerParams(tp=5, tq=20, simulations=5, rrt_nodes=20)
    rng = np.random.default_rng(3)
    belief = rng.integers(0, pm.n_free, size=(4, 3))
    l0 = rng.random(pm.n_free)
    h = Horizon.build(l0, params.tq, params.rate, params.l_max)
    xs = np.stack([sample(belief, rng) for _ in range(params.simulations)])
    state = rng.bit_generator.state
    first = simulate_pruned(pm, xs, 1, h, params, rng, l0)
    work = _work(pm.n_free, max(1, min(params.simulations, numba.get_num_threads())))
    fresh = new_work(pm.n_free, work.visits.shape[0])
    for field in Work._fields:
        if field not in ("base", "base_cost", "touched"):
            np.testing.assert_array_equal(getattr(work, field), getattr(fresh, field), field)
    rng.bit_generator.state = state
    again = simulate_pruned(pm, xs, 1, h, params, rng, l0)
    assert _work(pm.n_free, work.visits.shape[0]) is work  # the same scratch, reused
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a, b)


def test_a_round_stopped_partway_does_not_leave_its_scratch_for_the_next(pm, monkeypatch):
    import agents.ugv.planner as planner

    params = PlannerParams(tp=5, tq=20, simulations=3, rrt_nodes=20)
    rng = np.random.default_rng(4)
    l0 = rng.random(pm.n_free)
    h = Horizon.build(l0, params.tq, params.rate, params.l_max)
    xs = rng.integers(0, pm.n_free, size=(params.simulations, 3))
    simulate_pruned(pm, xs, 0, h, params, rng, l0)  # a scratch is kept
    slots = max(1, min(params.simulations, numba.get_num_threads()))
    kept = _work(pm.n_free, slots)

    def stopped(*args):
        args[-1].since[0, :3] = 7  # as if stopped inside a simulation
        raise KeyboardInterrupt

    monkeypatch.setattr(planner, "_simulate_all", stopped)
    with pytest.raises(KeyboardInterrupt):
        simulate_pruned(pm, xs, 0, h, params, rng, l0)
    assert _work(pm.n_free, slots) is not kept  # the next round makes its own


# --- updatePosition and updateLatency, on cases small enough to work out by hand ---


def test_update_position_draws_from_the_simulated_cells_at_tick_tp():
    # positions[i, n, k] = 100 i + 10 n + k: simulation i puts robot n on that cell at tick k + 1.
    positions = np.array([[[100 * i + 10 * n + k for k in range(4)] for n in range(2)]
                          for i in range(3)])  # fmt: skip
    got = update_position(positions, 300, 2, np.random.default_rng(0))
    assert got.shape == (2, 300)
    assert set(got[0]) == {1, 101, 201} and set(got[1]) == {11, 111, 211}  # tick 2, every sim
    one = update_position(positions[:1], 5, 4, np.random.default_rng(0))
    np.testing.assert_array_equal(one, [[3] * 5, [13] * 5])


@settings(max_examples=50, deadline=None)
@given(
    sims=st.integers(1, 6), n=st.integers(1, 4), tq=st.integers(1, 8), data=st.data(),
    seed=st.integers(0, 2**16),
)  # fmt: skip
def test_update_position_takes_only_cells_each_robot_stood_on_at_tp(sims, n, tq, data, seed):
    tp = data.draw(st.integers(1, tq))
    particles = data.draw(st.integers(1, 12))
    rng = np.random.default_rng(seed)
    positions = rng.integers(0, 50, size=(sims, n, tq))
    got = update_position(positions, particles, tp, rng)
    assert got.shape == (n, particles)
    for j in range(n):
        assert set(got[j]) <= set(positions[:, j, tp - 1])


def test_update_latency_averages_the_latency_at_tp_over_the_simulations():
    params = PlannerParams(tp=3, tq=5, rate=0.1, l_max=1.0)
    l0 = np.array([0.5, 0.95, 0.2])
    # Bit k of a mask: seen on tick k + 1. Ticks after tp (bits 3, 4) must not count.
    bases = np.array([[0b10, 0, 0b10001], [0, 0b100, 0b1000]], dtype=np.uint64)
    # cell 0: seen at 2 -> 0.1 after tick 3; unseen -> 0.5 + 0.3.      mean 0.45
    # cell 1: unseen -> capped at 1.0; seen at 3 -> 0.                 mean 0.5
    # cell 2: seen at 1 -> 0.2; seen only at 4 -> 0.2 + 0.3.           mean 0.35
    np.testing.assert_allclose(update_latency(bases, l0, params), [0.45, 0.5, 0.35], atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(
    seed=st.integers(0, 2**16), sims=st.integers(1, 5), tp=st.integers(1, 12),
    rate=st.sampled_from([0.0, 0.02, 0.1, 0.35]),
)  # fmt: skip
def test_update_latency_matches_tick_by_tick(seed, sims, tp, rate):
    rng = np.random.default_rng(seed)
    params = PlannerParams(tp=tp, tq=tp + 3, rate=rate, l_max=1.0)
    l0 = rng.random(6)
    bases = (rng.random((sims, 6, tp + 3)) < 0.2) @ (1 << np.arange(tp + 3, dtype=np.uint64))
    want = np.zeros(6)
    for s in range(sims):
        lat = l0.copy()
        for k in range(tp):  # tick k + 1: grow, then zero what is seen
            seen = (bases[s] >> np.uint64(k)) & np.uint64(1) == 1
            lat = np.where(seen, 0.0, np.minimum(lat + rate, 1.0))
        want += lat / sims
    np.testing.assert_allclose(update_latency(bases.astype(np.uint64), l0, params), want, atol=1e-9)


# --- VPM-O and the reference round ---


def test_alone_the_round_ignores_the_teammates_beliefs(pm):
    params = PlannerParams(tp=5, tq=15, simulations=4, rrt_nodes=25, rollout=True)
    l0 = np.random.default_rng(9).random(pm.n_free)
    beliefs = [np.random.default_rng(s).integers(0, pm.n_free, size=(4, 6)) for s in (1, 2)]
    for b in beliefs:
        b[2] = 77  # robot 2's own row: its true position
    a, b = (plan_round(pm, 2, bel, l0, params, np.random.default_rng(5), alone=True)
            for bel in beliefs)  # fmt: skip
    np.testing.assert_array_equal(a.path, b.path)
    assert a.gain == b.gain and a.particles is None and a.expected_latency is None
    # A team of one, with the same draws, plans the same.
    solo = plan_round(pm, 0, beliefs[0][2:3], l0, params, np.random.default_rng(5), alone=True)
    np.testing.assert_array_equal(solo.path, a.path)
    # Not alone, the teammates' beliefs do change the plan (so the above could have failed).
    c, d = (plan_round(pm, 2, bel, l0, params, np.random.default_rng(5)) for bel in beliefs)
    assert not np.array_equal(c.path, d.path) or c.gain != d.gain


# --- Pruning teammates beyond the interaction reach (beyond the paper) ---------------------------


@pytest.fixture(scope="module")
def wide():
    """A 60x60 map: wide enough, at range 3 and tq 6 (reach 18 along an axis), for teammates to be
    out of reach."""
    occ = random_map(60, 60, 8, (3, 6), np.random.default_rng(4))
    return PlannerMap(VisibilityTable.build(occ, 3), 4.0)


def _round(pm, belief, l0, prune, me=0, **kw):
    params = PlannerParams(tp=3, tq=6, simulations=5, rrt_nodes=20, rollout=True, prune=prune, **kw)
    return plan_round(pm, me, belief, l0, params, np.random.default_rng(8), n_particles=4)


def _distance(pm, a, b):
    return float(np.hypot(*(pm.free_rc[a] - pm.free_rc[b])))


def _far(pm, a, b, tq):
    return beyond_reach(*(pm.free_rc[b] - pm.free_rc[a]), pm.table.radius, tq)


def _diamond(tq):
    return [(i, j) for i in range(-tq, tq + 1) for j in range(-tq, tq + 1) if abs(i) + abs(j) <= tq]


def _could_see(pm, c, a, tq):
    """Cell c is within vision of some cell at most tq unit moves from a (obstacles ignored)."""
    dr, dc = pm.free_rc[c] - pm.free_rc[a]
    r2 = pm.table.radius**2
    return any((dr - i) ** 2 + (dc - j) ** 2 <= r2 for i, j in _diamond(tq))


def _common_cell(dr, dc, r, tq):
    """Robots starting (dr, dc) apart, each walking at most tq unit moves on an open plane, could
    both see one cell (the brute-force oracle of `beyond_reach`)."""
    disk = [(i, j) for i, j in _diamond(2 * int(r)) if i * i + j * j <= r * r]
    seen = {(i + a, j + b) for i, j in _diamond(tq) for a, b in disk}
    return any((dr + i + a, dc + j + b) in seen for i, j in _diamond(tq) for a, b in disk)


@settings(max_examples=200, deadline=None)
@given(
    dr=st.integers(-20, 20),
    dc=st.integers(-20, 20),
    r=st.sampled_from([0.0, 1.0, 1.5, 2.0, 2.5, 3.0]),
    tq=st.integers(0, 5),
)
def test_robots_beyond_the_reach_cannot_see_a_common_cell(dr, dc, r, tq):
    if beyond_reach(dr, dc, r, tq):
        assert not _common_cell(dr, dc, r, tq)
    # It skips at least what a disk of radius 2 (r + tq) around the robot did before.
    if dr * dr + dc * dc > (2 * (r + tq)) ** 2:
        assert beyond_reach(dr, dc, r, tq)


@pytest.mark.parametrize("r,tq", [(1.0, 2), (3.0, 4), (10.0, 30)])
def test_the_reach_is_tight_along_an_axis(r, tq):
    """Walking straight at each other, the two robots see the middle cell at 2 (r + tq) apart."""
    edge = int(2 * (r + tq))
    for dr, dc in [(edge, 0), (0, -edge)]:
        assert not beyond_reach(dr, dc, r, tq)
        assert beyond_reach(dr + (dr > 0), dc - (dc < 0), r, tq)


def test_pruning_changes_nothing_when_every_teammate_is_within_reach(wide):
    rng = np.random.default_rng(3)
    l0 = rng.random(wide.n_free)
    me = int(wide.row((30, 30)))
    near = [r for r in range(wide.n_free) if _distance(wide, r, me) <= 10]
    belief = rng.choice(near, size=(4, 4))
    belief[0] = me
    pruned, full = _round(wide, belief, l0, True), _round(wide, belief, l0, False)
    assert pruned.skipped == 0
    np.testing.assert_array_equal(pruned.path, full.path)
    np.testing.assert_array_equal(pruned.particles, full.particles)
    np.testing.assert_array_equal(pruned.expected_latency, full.expected_latency)
    assert pruned.gain == full.gain


def test_a_teammate_out_of_reach_changes_none_of_the_robots_choices(wide):
    """With no third robot to pass its influence on, a teammate beyond the reach leaves the
    robot's plan exactly as simulating it would; only the belief about that teammate differs."""
    rng = np.random.default_rng(5)
    l0 = rng.random(wide.n_free)
    me = int(wide.row((8, 8)))
    far = [r for r in range(wide.n_free) if _far(wide, me, r, 6)]
    for seed in range(3):
        belief = np.random.default_rng(seed).choice(far, size=(2, 4))
        belief[0] = me
        pruned, full = _round(wide, belief, l0, True), _round(wide, belief, l0, False)
        assert pruned.skipped == 5  # the teammate, in every simulation
        np.testing.assert_array_equal(pruned.path, full.path)
        assert pruned.gain == full.gain
        # Not simulated, the teammate stays on the cells it was sampled on.
        assert set(pruned.particles[1].tolist()) <= set(belief[1].tolist())
        # Its simulated sightings fall beyond anything the robot could see: only there does the
        # expected latency differ.
        differs = np.flatnonzero(pruned.expected_latency != full.expected_latency)
        assert differs.size and not any(_could_see(wide, c, me, 6) for c in differs)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(2, 6))
def test_skipped_teammates_are_those_sampled_beyond_the_reach_and_see_nothing_near(wide, seed, n):
    rng = np.random.default_rng(seed)
    params = PlannerParams(tp=3, tq=6, simulations=4, rrt_nodes=15, rollout=True)
    l0 = rng.random(wide.n_free)
    xs = rng.integers(0, wide.n_free, size=(params.simulations, n))
    h = Horizon.build(l0, params.tq, params.rate, params.l_max)
    state = rng.bit_generator.state
    _, _, skipped = simulate_pruned(wide, xs, 0, h, params, rng, l0)
    rng.bit_generator.state = state
    unpruned = PlannerParams(**{**params.__dict__, "prune": False})
    positions, _ = simulate(wide, xs, 0, h, unpruned, rng, l0)
    for s in range(params.simulations):
        far = [j for j in range(1, n) if _far(wide, xs[s, 0], xs[s, j], params.tq)]
        assert skipped[s] == len(far)
        # The bound holds for the paths really simulated: what a far teammate sees lies beyond
        # every cell the robot could see in the horizon.
        for j in far:
            for c in reference_visits(positions[s, j], wide.sight):
                assert not _could_see(wide, c, xs[s, 0], params.tq)


class _ScriptedRng:
    """Serves the reference round the very draws plan_round made, in the reference's order:
    per simulation the sampled particles and the robot order, then each RRT's samples one by one
    (the reference draws them singly and stops when the tree is full)."""

    def __init__(self, xs_idx, samples, orders, final):
        self.xs_idx, self.orders = list(xs_idx), list(orders)
        self.trees = [samples[s, j] for s in range(len(orders)) for j in orders[s]] + [final]
        self.sim, self.queue = -1, iter(())

    def integers(self, low, high=None, size=None):
        if size is None and high is None:  # one RRT sample
            return int(next(self.queue))
        self.sim += 1
        return self.xs_idx[self.sim]

    def permutation(self, n):
        return self.orders[self.sim]

    def next_tree(self):
        self.queue = iter(self.trees.pop(0))


class _RecordingRng:
    def __init__(self, rng):
        self.rng, self.draws = rng, []

    def integers(self, *args, **kw):
        self.draws.append(self.rng.integers(*args, **kw))
        return self.draws[-1]

    def permutation(self, n):
        self.draws.append(self.rng.permutation(n))
        return self.draws[-1]


@pytest.fixture(scope="module")
def tiny():
    occ = random_map(14, 14, 3, (2, 4), np.random.default_rng(7))
    pm = PlannerMap(VisibilityTable.build(occ, 3), 3.0)
    return pm, masks_by_cell(pm)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**16), n=st.integers(1, 3), me=st.integers(0, 2))
def test_reference_round_chooses_the_path_plan_round_chooses(tiny, seed, n, me):
    pm, masks = tiny
    me %= n
    params = PlannerParams(
        tp=3, tq=8, simulations=3, rrt_nodes=8, rrt_edge=3.0, rate=0.1, rollout=False
    )  # the reference has the paper's candidate set
    rng = np.random.default_rng(seed)
    belief = rng.integers(0, pm.n_free, size=(n, 4))
    belief[me] = belief[me, 0]
    l0 = rng.random(pm.n_free)
    rec = _RecordingRng(np.random.default_rng(seed))
    got = plan_round(pm, me, belief, l0, params, rec)
    sims = params.simulations
    xs_idx, seed, orders = rec.draws[:sims], rec.draws[sims], rec.draws[sims + 1 : 2 * sims + 1]
    final = rec.draws[-1]  # (update_position's draw comes between)
    assert got.skipped == 0  # so every robot's RRT samples were drawn, in (simulation, robot) order
    size = (sims * n, 20 * params.rrt_nodes)
    samples = (
        np.random.default_rng(int(seed)).integers(0, pm.n_free, size=size).reshape(sims, n, -1)
    )
    script = _ScriptedRng(xs_idx, samples, orders, final)
    tree = reference._rrt

    def scripted_tree(pm, root, params, rng):
        rng.next_tree()
        return tree(pm, root, params, rng)

    with pytest.MonkeyPatch.context() as m:
        m.setattr(reference, "_rrt", scripted_tree)
        want = reference_round(pm, me, belief, l0, params, script, masks)
    np.testing.assert_array_equal(got.path, want)
