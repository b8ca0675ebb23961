"""Visibility agrees cell for cell with docs/design.md, Visibility: hand-worked cases and
properties."""

from __future__ import annotations

from pathlib import Path

import numba
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from world.maps import load_map, random_map
from world.visibility import (
    VisibilityTable,
    _build_masks,
    _build_masks_by_rays,
    _rays,
    disk_offsets,
    line_of_sight,
    reference_visible_mask,
    visible_mask,
)

RADII = [0, 1, 2.5, 5, 7.3, 15]
DEN312D = Path(__file__).resolve().parents[2] / "deploy" / "scenarios" / "maps" / "den312d.map"


def grid(text: str) -> np.ndarray:
    """'#' blocked, '.' free, one row per line."""
    return np.array([[ch == "#" for ch in line] for line in text.split()], dtype=bool)


def both(occ, origin, radius):
    """The fast single-origin path and the table must agree with each other; return one."""
    fast = visible_mask(occ, origin, radius)
    table = VisibilityTable.build(occ, radius).mask(origin)
    np.testing.assert_array_equal(fast, table)
    np.testing.assert_array_equal(fast, reference_visible_mask(occ, origin, radius))
    return fast


def test_no_squeezing_between_two_diagonal_blocks():
    occ = grid(
        """
        .#.
        #..
        ...
        """
    )
    vis = both(occ, (0, 0), 5)
    assert not vis[1, 1]  # the segment passes through the shared corner (1, 1)
    assert not vis[2, 2]


def test_grazing_one_corner_blocks():
    occ = grid(
        """
        .#...
        .....
        .....
        """
    )
    vis = both(occ, (0, 0), 5)
    # From centre (0.5, 0.5) to (2.5, 2.5) the diagonal touches corner (1, 1) of the blocked square.
    assert not vis[1, 1] and not vis[2, 2]
    # A ray that passes just below the corner is clear: to (2, 1), x = 0.5 + t, y = 0.5 + 2t.
    assert vis[2, 1]


def test_along_a_wall_is_clear_and_behind_it_is_not():
    occ = grid(
        """
        ......
        ####..
        ......
        """
    )
    vis = both(occ, (0, 0), 6)
    assert vis[0, :].all()  # y = 0.5 never touches the wall's squares at y in [1, 2]
    assert not vis[2, 0] and not vis[2, 3]
    vis = both(occ, (0, 4), 6)
    assert vis[2, 4]  # x = 4.5 runs beside the wall's end at x = 4
    assert not vis[2, 3]  # passes (3.75, 2), on the wall's last square


def test_own_cell_visible_and_blocked_never():
    occ = grid(
        """
        ##..
        #...
        ....
        """
    )
    for radius in (0, 1, 5):
        vis = both(occ, (1, 1), radius)
        assert vis[1, 1]
        assert not vis[occ].any()
    assert both(occ, (1, 1), 0).sum() == 1


def test_range_exactly_on_a_cell_centre():
    occ = np.zeros((12, 12), dtype=bool)
    vis = both(occ, (0, 0), 5)
    assert vis[3, 4] and vis[4, 3] and vis[5, 0] and vis[0, 5]  # distance exactly 5
    assert not vis[4, 4] and not vis[5, 1]
    vis = both(occ, (0, 0), 2.5)
    assert vis[2, 1] and not vis[2, 2]
    assert len(disk_offsets(5)) == 81 and len(disk_offsets(15)) == 709


def test_blocked_or_outside_origin_is_an_error():
    occ = grid(". #")
    with pytest.raises(ValueError, match="blocked"):
        visible_mask(occ.reshape(1, 2), (0, 1), 3)
    with pytest.raises(ValueError, match="outside"):
        visible_mask(occ.reshape(1, 2), (3, 0), 3)


@st.composite
def maps_and_origins(draw):
    rows = draw(st.integers(3, 24))
    cols = draw(st.integers(3, 24))
    density = draw(st.sampled_from([0.0, 0.1, 0.3, 0.5, 0.7]))
    seed = draw(st.integers(0, 2**32 - 1))
    occ = np.random.default_rng(seed).random((rows, cols)) < density
    free = np.argwhere(~occ)
    if len(free) == 0:
        occ[0, 0] = False
        free = np.argwhere(~occ)
    origin = tuple(free[draw(st.integers(0, len(free) - 1))])
    radius = draw(st.sampled_from(RADII))
    return occ, origin, radius


@settings(max_examples=150, deadline=None)
@given(maps_and_origins())
def test_fast_path_matches_reference(case):
    occ, origin, radius = case
    np.testing.assert_array_equal(
        visible_mask(occ, origin, radius), reference_visible_mask(occ, origin, radius)
    )


@settings(max_examples=60, deadline=None)
@given(maps_and_origins())
def test_line_of_sight_is_the_reference_visibility_at_any_range(case):
    occ, origin, _ = case
    far = reference_visible_mask(occ, origin, float(np.hypot(*occ.shape)))  # the whole map
    for cell in np.ndindex(occ.shape):
        assert line_of_sight(occ, origin, cell) == bool(far[cell]) or occ[cell], (origin, cell)


def test_line_of_sight_checks_its_cells():
    occ = grid(". . #".replace(" ", "") + " " + "...")
    with pytest.raises(ValueError):
        line_of_sight(occ, (0, 2), (1, 1))  # a blocked origin
    with pytest.raises(ValueError):
        line_of_sight(occ, (0, 0), (5, 0))  # outside the map


@settings(max_examples=25, deadline=None)
@given(maps_and_origins())
def test_table_matches_fast_path_everywhere(case):
    occ, _, radius = case
    table = VisibilityTable.build(occ, radius)
    for origin in np.argwhere(~occ):
        np.testing.assert_array_equal(table.mask(origin), visible_mask(occ, origin, radius))


@settings(max_examples=25, deadline=None)
@given(maps_and_origins())
def test_symmetry(case):
    occ, _, radius = case
    table = VisibilityTable.build(occ, radius)
    free = np.argwhere(~occ)
    sees = np.array([table.mask(o)[~occ] for o in free])  # sees[i, j]: free cell i sees free cell j
    np.testing.assert_array_equal(sees, sees.T)


@pytest.mark.parametrize("radius", [1, 2.5, 5, 7.3, 15])
def test_random_paper_maps_match_reference(radius):
    occ = random_map(50, 50, 10, (4, 11), np.random.default_rng(7))
    free = np.argwhere(~occ)
    picks = free[np.random.default_rng(1).choice(len(free), 12, replace=False)]
    table = VisibilityTable.build(occ, radius)
    for origin in picks:
        expected = reference_visible_mask(occ, origin, radius)
        np.testing.assert_array_equal(visible_mask(occ, origin, radius), expected)
        np.testing.assert_array_equal(table.mask(origin), expected)


AS_PYTHON = pytest.mark.skipif(numba.config.DISABLE_JIT, reason="a minute as plain Python")


@pytest.mark.parametrize("radius", [0, 1, 2.5, 7.3, pytest.param(15, marks=AS_PYTHON)])
@pytest.mark.parametrize("density", [0.0, 0.15, 0.6])
def test_table_by_shadows_is_the_table_by_rays(radius, density):
    # Sparse rectangles, a dense scatter, and maps narrower than the disk (every cell near an edge).
    rng = np.random.default_rng(int(radius * 10 + density * 100))
    for occ in (random_map(60, 45, 12, (4, 11), rng), rng.random((40, 50)) < density,
                rng.random((7, 40)) < density):  # fmt: skip
        free_lin = np.flatnonzero(~occ.ravel()).astype(np.int64)
        offsets, ptr, cells = _rays(float(radius))
        np.testing.assert_array_equal(
            _build_masks(occ, free_lin, offsets, ptr, cells),
            _build_masks_by_rays(occ, free_lin, offsets, ptr, cells),
        )


@pytest.mark.parametrize("radius", [2.5, 5, 15])
def test_den312d_matches_reference(radius):
    occ = load_map(DEN312D)
    free = np.argwhere(~occ)
    picks = free[np.random.default_rng(2).choice(len(free), 15, replace=False)]
    table = VisibilityTable.build(occ, radius)
    for origin in picks:
        np.testing.assert_array_equal(
            table.mask(origin), reference_visible_mask(occ, origin, radius)
        )


def test_union_is_or_of_masks():
    occ = random_map(30, 30, 5, (3, 6), np.random.default_rng(3))
    table = VisibilityTable.build(occ, 5)
    free = np.argwhere(~occ)
    pos = free[[0, 10, 200, 200]]
    expected = np.zeros_like(occ)
    for p in pos:
        expected |= visible_mask(occ, p, 5)
    np.testing.assert_array_equal(table.union(pos), expected)
    with pytest.raises(ValueError, match="blocked"):
        table.union(np.argwhere(occ)[:1])
