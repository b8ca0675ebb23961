"""Sight's lists say what VisibilityTable says: who sees whom, and what a unit step changes."""

from __future__ import annotations

import numba
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from world.sight import (
    GRID_REACH_MAX,
    Sight,
    _step_lists,
    reference_step_lists,
    step_direction,
)
from world.visibility import VisibilityTable

N, S, E, W = range(4)  # Sight's own direction order (not world.grid's move numbers)
STEPS = ((-1, 0), (1, 0), (0, 1), (0, -1))


def seen(sight: Sight, i: int) -> list[int]:
    return sight.vis_idx[sight.vis_ptr[i] : sight.vis_ptr[i + 1]].tolist()


def entering(sight: Sight, i: int, d: int) -> list[int]:
    s = (i * 4 + d) * 2
    return sight.step_idx[sight.step_ptr[s] : sight.step_ptr[s + 1]].tolist()


def leaving(sight: Sight, i: int, d: int) -> list[int]:
    s = (i * 4 + d) * 2 + 1
    return sight.step_idx[sight.step_ptr[s] : sight.step_ptr[s + 1]].tolist()


def test_a_corridor_of_three_cells_by_hand():
    sight = Sight(VisibilityTable.build(np.zeros((1, 3), dtype=bool), 1.0))
    assert sight.n_free == 3
    assert sight.free_rc.tolist() == [[0, 0], [0, 1], [0, 2]]
    assert sight.grid_index.tolist() == [[0, 1, 2]]
    # Each cell sees itself and its neighbours, in the order of the disk's offsets (row-major).
    assert sight.vis_ptr.tolist() == [0, 2, 5, 7]
    assert sight.vis_idx.tolist() == [0, 1, 0, 1, 2, 1, 2]
    assert (entering(sight, 0, E), leaving(sight, 0, E)) == ([2], [])
    assert (entering(sight, 1, E), leaving(sight, 1, E)) == ([], [0])
    assert (entering(sight, 1, W), leaving(sight, 1, W)) == ([], [2])
    assert (entering(sight, 2, W), leaving(sight, 2, W)) == ([0], [])
    # Off the map (north, south, west of cell 0, east of cell 2): empty lists.
    for i, d in [(0, N), (0, S), (0, W), (1, N), (1, S), (2, N), (2, S), (2, E)]:
        assert entering(sight, i, d) == [] and leaving(sight, i, d) == []
    assert len(sight.step_ptr) == 3 * 8 + 1 and sight.step_ptr[-1] == 4
    assert sight.max_step == 1


def test_a_block_hides_through_its_corners_and_takes_no_step():
    occ = np.array([[False, True, False], [False, False, False]])
    sight = Sight(VisibilityTable.build(occ, 2.0))
    # Free cells, row-major: (0,0)=0, (0,2)=1, (1,0)=2, (1,1)=3, (1,2)=4.
    assert sight.grid_index.tolist() == [[0, -1, 1], [2, 3, 4]]
    # (1,1) is seen from (0,0) only through the block's corner, which blocks; (1,2) is too far.
    assert seen(sight, 0) == [0, 2]
    assert seen(sight, 1) == [1, 4]
    assert seen(sight, 2) == [0, 2, 3, 4]
    assert seen(sight, 3) == [2, 3, 4]
    assert entering(sight, 0, E) == [] and leaving(sight, 0, E) == []  # east of (0,0) is blocked
    assert (entering(sight, 0, S), leaving(sight, 0, S)) == ([3, 4], [])
    assert (entering(sight, 2, E), leaving(sight, 2, E)) == ([], [0])
    assert (entering(sight, 3, W), leaving(sight, 3, W)) == ([0], [])
    assert sight.max_step == 2


def test_step_direction_names_the_four_unit_steps():
    free_rc = np.array([[2, 2], [1, 2], [3, 2], [2, 3], [2, 1], [3, 3], [2, 4]], dtype=np.int64)
    assert [step_direction(free_rc, 0, b) for b in range(1, 5)] == [N, S, E, W]
    assert step_direction(free_rc, 0, 5) == -1  # diagonal
    assert step_direction(free_rc, 0, 6) == -1  # two cells
    assert step_direction(free_rc, 0, 0) == -1  # staying is no step


def test_sizes_and_scratch():
    sight = Sight(VisibilityTable.build(np.zeros((4, 5), dtype=bool), 1.5))
    assert sight.nbytes == sum(a.nbytes for a in sight.arrays)
    seen_words, stamps, marks = sight.scratch()
    assert seen_words.shape == stamps.shape == marks.shape == (20,)
    assert (seen_words == 0).all() and (stamps == 0).all() and (marks == -1).all()
    assert marks.dtype == np.int64 and seen_words.dtype == np.uint64


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**31),
    shape=st.tuples(st.integers(3, 14), st.integers(3, 14)),
    density=st.sampled_from([0.0, 0.2, 0.4]),
    radius=st.sampled_from([0.0, 1.0, 2.5, 4.0]),
    picks=st.lists(st.integers(0, 10**6), min_size=1, max_size=6),
)
def test_lists_agree_with_the_table(seed, shape, density, radius, picks):
    # Scattered blocks rather than random_map's rectangles: more corners to squeeze past.
    occ = np.random.default_rng(seed).random(shape) < density
    table = VisibilityTable.build(occ, radius)
    sight = Sight(table)
    assert sight.n_free == int((~occ).sum())
    if sight.n_free == 0:
        return
    rows, cols = shape

    def view(i: int) -> set[int]:
        r, c = sight.free_rc[i]
        return set(table.free_index[np.flatnonzero(table.mask((r, c)).ravel())].tolist())

    for pick in picks:
        a = pick % sight.n_free
        r, c = (int(v) for v in sight.free_rc[a])
        assert not occ[r, c] and sight.grid_index[r, c] == a
        got = seen(sight, a)
        assert len(got) == len(set(got)) and set(got) == view(a)
        for d, (dr, dc) in enumerate(STEPS):
            inside = 0 <= r + dr < rows and 0 <= c + dc < cols
            if not inside or occ[r + dr, c + dc]:
                assert entering(sight, a, d) == [] and leaving(sight, a, d) == []
                continue
            b = int(sight.grid_index[r + dr, c + dc])
            assert step_direction(sight.free_rc, a, b) == d
            assert sorted(entering(sight, a, d)) == sorted(view(b) - view(a))
            assert sorted(leaving(sight, a, d)) == sorted(view(a) - view(b))


def oracle_lists(sight: Sight) -> tuple[list[int], list[int]]:
    ptr, idx = reference_step_lists(sight.free_rc, sight.grid_index, sight.vis_ptr, sight.vis_idx)
    assert idx.dtype == sight.step_idx.dtype
    return ptr.tolist(), idx.tolist()


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31),
    shape=st.tuples(st.integers(1, 16), st.integers(1, 16)),
    density=st.sampled_from([0.0, 0.1, 0.3, 0.6]),
    radius=st.sampled_from([0.0, 1.0, 1.5, 3.0, 5.0, 7.9]),
)
def test_step_lists_are_the_oracle_s_in_its_order(seed, shape, density, radius):
    # The planner adds along these lists in floating point, so their order is part of the result.
    occ = np.random.default_rng(seed).random(shape) < density
    sight = Sight(VisibilityTable.build(occ, radius))
    assert (sight.step_ptr.tolist(), sight.step_idx.tolist()) == oracle_lists(sight)


@pytest.mark.skipif(
    numba.config.DISABLE_JIT, reason="the rays of a 31-cell disk take 8 s as plain Python"
)
def test_step_lists_at_the_widest_view_squares_and_past_them():
    # A reach of 31 fills a word but its bit 0 with a view's row; the kernel is called directly
    # there and at 30, on a map taller and wider than the disk and on one narrower, so rows and
    # columns run off the square. Past 31, Sight takes the oracle's way.
    rng = np.random.default_rng(7)
    for grid in (rng.random((64, 66)) < 0.2, rng.random((70, 5)) < 0.2):
        for reach in (GRID_REACH_MAX - 1, GRID_REACH_MAX):
            table = VisibilityTable.build(grid, float(reach))
            sight = Sight(table)
            ptr, idx = _step_lists(table.masks, table.offsets, table.free_lin, table.free_index,
                                   sight.free_rc, sight.grid_index, reach)  # fmt: skip
            assert (ptr.tolist(), idx.tolist()) == oracle_lists(sight)
            assert (sight.step_ptr.tolist(), sight.step_idx.tolist()) == oracle_lists(sight)
            assert sight.max_step > 0
        sight = Sight(VisibilityTable.build(grid, GRID_REACH_MAX + 1.0))
        assert (sight.step_ptr.tolist(), sight.step_idx.tolist()) == oracle_lists(sight)
