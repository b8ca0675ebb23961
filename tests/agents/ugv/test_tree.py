"""The tree walk gives every RRT candidate exactly the gain of scoring its path on its own."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.ugv.objective import (
    Horizon,
    base_costs,
    base_costs_all,
    base_costs_near,
    path_gain,
    path_visits,
)
from agents.ugv.planner import PlannerMap, PlannerParams, grow_tree, own_tree_costs
from agents.ugv.tree import tree_gains, tree_gains_in, walk_state
from world.maps import random_map
from world.visibility import VisibilityTable


@pytest.fixture(scope="module")
def pm():
    occ = random_map(40, 40, 8, (3, 9), np.random.default_rng(5))
    return PlannerMap(VisibilityTable.build(occ, 5), 4.0)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31),
    tq=st.integers(1, 63),
    sims=st.integers(1, 3),
    rate=st.sampled_from([0.02, 0.1]),
)
def test_tree_gains_equal_path_gains(pm, seed, tq, sims, rate):
    rng = np.random.default_rng(seed)
    sight = pm.sight
    l0 = rng.random(pm.n_free)
    h = Horizon.build(l0, tq, rate, 1.0)
    bases = np.zeros((sims, pm.n_free), dtype=np.uint64)
    visits, touched, since = sight.scratch()
    for s in range(sims):
        for _ in range(2):
            other = grow_tree(pm, int(rng.integers(pm.n_free)), PlannerParams(tp=1, tq=tq), rng)
            n = path_visits(other[2][-1], tq, *sight.arrays, visits, touched, since)
            bases[s, touched[:n]] |= visits[touched[:n]]
            visits[:] = 0
    costs = np.stack([base_costs(b, h) for b in bases])
    params = PlannerParams(tp=1, tq=tq, rollout=True)  # the greedy rollout hangs from the root
    nodes, parent, paths, length = grow_tree(pm, int(rng.integers(pm.n_free)), params, rng, l0)
    got = tree_gains(nodes, parent, paths, length, pm.lists, bases, costs, h)
    # In a reused state the gains are the same, and the state is left as it was found.
    state = walk_state(pm.n_free, sims)
    again = tree_gains_in(nodes, parent, paths, length, pm.lists, bases, costs, h, *state)
    assert (again == got).all()
    fresh = walk_state(pm.n_free, sims)
    assert all((a == b).all() for a, b in zip(state, fresh, strict=True))
    for q, path in enumerate(paths):
        expected = np.mean(
            [
                path_gain(path, *sight.arrays, bases[s], costs[s], *h, visits, touched, since)
                for s in range(sims)
            ]
        )
        assert got[q] == pytest.approx(expected, abs=1e-8)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), tq=st.integers(1, 45), sims=st.integers(1, 3))
def test_a_tree_walk_reads_only_the_costs_near_its_root(pm, seed, tq, sims):
    # find_best_path computes the costs of the cells its tree can see (own_tree_costs): with
    # every other cost NaN, a walk that read one would give NaN gains.
    rng = np.random.default_rng(seed)
    l0 = rng.random(pm.n_free)
    h = Horizon.build(l0, tq, 0.05, 1.0)
    bases = rng.integers(0, 1 << tq, size=(sims, pm.n_free), dtype=np.uint64)
    bases[rng.random(bases.shape) < 0.7] = 0  # most cells unseen by the teammates
    root = int(rng.integers(pm.n_free))
    tree = grow_tree(pm, root, PlannerParams(tp=1, tq=tq, rollout=True), rng, l0)
    full = base_costs_all(bases, h)
    row, col = pm.free_rc[root]
    reach = tq + int(np.floor(pm.table.radius))
    near = base_costs_near(
        bases, h, pm.free_index_grid, int(row), int(col), reach, np.full(bases.shape, np.nan)
    )
    want = tree_gains(*tree, pm.lists, bases, full, h)
    assert tree_gains(*tree, pm.lists, bases, near, h).tobytes() == want.tobytes()
    known = ~np.isnan(near)
    assert near[known].tobytes() == full[known].tobytes()
    assert own_tree_costs(pm, root, bases, h)[known].tobytes() == full[known].tobytes()
