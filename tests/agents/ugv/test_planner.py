"""Algorithm 1's simulate: the parallel driver adds nothing to one simulation, and the
teammates' visits it returns are those of the paths it gave them."""

from __future__ import annotations

import numpy as np
import pytest

from agents.ugv.objective import Horizon, reference_visits
from agents.ugv.planner import PlannerMap, PlannerParams, _simulate_one, sample, simulate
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
    samples = rng.integers(0, pm.n_free, size=(sims, n, 20 * params.rrt_nodes))
    orders = np.stack([rng.permutation(n) for _ in range(sims)])
    l0_cost = h.prefix[:, h.tq].copy()
    for s in range(sims):
        one_positions = np.empty((n, params.tq), dtype=np.int64)
        one_team = np.zeros(pm.n_free, dtype=np.uint64)
        _simulate_one(
            xs[s], samples[s], orders[s], me, params.rrt_nodes, params.rrt_edge, rollout,
            pm.lists, pm.rrt, h, l0, l0_cost, one_positions, one_team,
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
