"""The planner's objective: cell costs, path visits and gains against tick-by-tick oracles."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.ugv.objective import (
    Horizon,
    Sight,
    base_costs,
    base_costs_all,
    cell_cost,
    horizon_tables,
    path_gain,
    path_visits,
    reference_cost,
    reference_visits,
    saturation,
)
from world.maps import random_map
from world.visibility import VisibilityTable

RATES = [0.0, 0.02, 0.1, 0.3, 1.0]


@settings(max_examples=300, deadline=None)
@given(
    mask=st.integers(0, 2**30 - 1),
    l0=st.floats(0, 1),
    tq=st.integers(1, 30),
    rate=st.sampled_from(RATES),
)
def test_cell_cost_matches_tick_by_tick(mask, l0, tq, rate):
    mask &= (1 << tq) - 1
    seen = {k + 1 for k in range(tq) if mask >> k & 1}
    prefix = horizon_tables(np.array([l0]), tq, rate, 1.0)
    got = cell_cost(np.uint64(mask), 0, prefix, tq, rate, 1.0, saturation(rate, 1.0))
    assert got == pytest.approx(reference_cost(seen, l0, tq, rate, 1.0), abs=1e-9)


@pytest.fixture(scope="module")
def sight():
    occ = random_map(30, 30, 6, (3, 7), np.random.default_rng(4))
    return Sight(VisibilityTable.build(occ, 4))


def _walk(sight: Sight, start: int, steps: list[int], tq: int) -> np.ndarray:
    """A path of table rows: unit moves (0 stays, 5 jumps anywhere) that skip blocked cells."""
    path, here = [], start
    deltas = [(0, 0), (-1, 0), (1, 0), (0, 1), (0, -1)]
    for k in range(tq):
        move = steps[k % len(steps)]
        if move == 5:
            here = (here * 7 + 13) % sight.n_free
        else:
            r, c = sight.free_rc[here] + deltas[move]
            rows, cols = sight.grid_index.shape
            if 0 <= r < rows and 0 <= c < cols and sight.grid_index[r, c] >= 0:
                here = int(sight.grid_index[r, c])
        path.append(here)
    return np.array(path, dtype=np.int64)


@settings(max_examples=60, deadline=None)
@given(
    start=st.integers(0, 10_000),
    steps=st.lists(st.integers(0, 5), min_size=1, max_size=40),
    tq=st.integers(1, 40),
)
def test_path_visits_match_visible_lists(sight, start, steps, tq):
    path = _walk(sight, start % sight.n_free, steps, tq)
    visits, touched, since = sight.scratch()
    n = path_visits(path, tq, *sight.arrays, visits, touched, since)
    got = {int(c): {k + 1 for k in range(tq) if int(visits[c]) >> k & 1} for c in touched[:n]}
    assert got == reference_visits(path, sight)
    assert len(set(touched[:n].tolist())) == n
    assert (since == -1).all()


def _objective(sight, paths, l0, tq, rate):
    """Brute force: simulate every free cell tick by tick under all paths; sum latency."""
    seen = [set() for _ in range(sight.n_free)]
    for path in paths:
        for c, ticks in reference_visits(path, sight).items():
            seen[c] |= ticks
    return sum(reference_cost(seen[c], l0[c], tq, rate, 1.0) for c in range(sight.n_free))


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31), tq=st.integers(1, 20), rate=st.sampled_from([0.02, 0.1]))
def test_gain_is_the_objective_drop(sight, seed, tq, rate):
    rng = np.random.default_rng(seed)
    l0 = rng.random(sight.n_free)
    other = _walk(sight, int(rng.integers(sight.n_free)), list(rng.integers(0, 5, 30)), tq)
    mine = _walk(sight, int(rng.integers(sight.n_free)), list(rng.integers(0, 5, 30)), tq)
    h = Horizon.build(l0, tq, rate, 1.0)
    base = np.zeros(sight.n_free, dtype=np.uint64)
    visits, touched, since = sight.scratch()
    n = path_visits(other, tq, *sight.arrays, visits, touched, since)
    base[touched[:n]] = visits[touched[:n]]
    visits[:] = 0
    costs = base_costs(base, h)
    gain = path_gain(mine, *sight.arrays, base, costs, *h, visits, touched, since)
    expected = _objective(sight, [other], l0, tq, rate) - _objective(
        sight, [other, mine], l0, tq, rate
    )
    assert gain == pytest.approx(expected, abs=1e-7)
    assert gain >= -1e-12


def test_parallel_tables_are_the_same_for_any_thread_count():
    """The horizon tables, a round's base costs and its expected latency are computed with
    threads: each item alone, so one thread and two give the same bits."""
    import numba

    from agents.ugv.planner import _latency_after_all

    rng = np.random.default_rng(4)
    l0 = rng.random(3000)
    bases = rng.integers(0, 2**20, size=(5, 3000)).astype(np.uint64)
    got = []
    for threads in (1, min(2, numba.config.NUMBA_NUM_THREADS)):
        numba.set_num_threads(threads)
        try:
            h = Horizon.build(l0, 20, 0.02, 1.0)
            got.append(
                (h.prefix, base_costs_all(bases, h), _latency_after_all(bases, l0, 7, 0.02, 1.0))
            )
        finally:
            numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    for a, b in zip(*got, strict=True):
        assert a.tobytes() == b.tobytes()
    h = Horizon.build(l0, 20, 0.02, 1.0)
    assert (
        base_costs_all(bases, h).tobytes() == np.stack([base_costs(b, h) for b in bases]).tobytes()
    )
