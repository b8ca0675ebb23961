"""The World applies moves, counts refused ones, updates latency and reports UAV detections."""

from __future__ import annotations

import numpy as np
import pytest

from world.grid import EAST, NORTH, SOUTH, STAY, WEST
from world.sim import World, WorldParams
from world.visibility import VisibilityTable


def make_world(occ, starts, uav=None, **kw):
    params = WorldParams(**kw)
    return World(VisibilityTable.build(occ, params.vis_range), params, np.array(starts), uav)


def test_moves_walls_and_edges():
    occ = np.zeros((4, 4), dtype=bool)
    occ[1, 1] = True
    w = make_world(occ, [[0, 0], [3, 3]], vis_range=1)
    r = w.step([NORTH, SOUTH])  # both push against the map edge
    assert r.blocked_moves == 2 and w.ugv_positions.tolist() == [[0, 0], [3, 3]]
    w.step([SOUTH, WEST])
    assert w.ugv_positions.tolist() == [[1, 0], [3, 2]]
    r = w.step([EAST, STAY])  # into the blocked cell
    assert r.blocked_moves == 1 and w.ugv_positions.tolist() == [[1, 0], [3, 2]]
    assert w.blocked_moves == 3 and w.tick == 3


def test_speed_allows_several_unit_moves():
    occ = np.zeros((6, 6), dtype=bool)
    w = make_world(occ, [[0, 0]], vis_range=1, ugv_speed=3)
    w.step([[SOUTH, SOUTH, EAST]])
    assert w.ugv_positions.tolist() == [[2, 1]]
    with pytest.raises(ValueError, match="exceed speed"):
        w.step([[SOUTH] * 4])
    with pytest.raises(ValueError, match="a move is an int"):
        w.step([[7]])


def test_latency_follows_positions():
    occ = np.zeros((1, 10), dtype=bool)
    w = make_world(occ, [[0, 0]], vis_range=1)
    assert w.latency.values[0, :2].tolist() == [0, 0] and w.latency.values[0, 2] == 1.0
    r = w.step([EAST])
    assert w.latency.values[0, :3].tolist() == [0, 0, 0]
    assert r.avg_latency == pytest.approx(7 / 10)


def test_detections_are_the_ugvs_in_the_half_open_fov_square():
    # UAV at (10, 10), side 10: the square starts 5 cells before it, rows and cols 5..14.
    occ = np.zeros((40, 40), dtype=bool)
    ugvs = [[5, 5], [14, 14], [15, 10], [4, 10], [10, 15], [10, 4], [0, 0]]
    w = make_world(occ, ugvs, uav=(10, 10), uav_fov=10)
    assert w.detections() == {0: (5, 5), 1: (14, 14)}
    assert make_world(occ, ugvs).detections() == {}  # no UAV, no sightings


def test_uav_flies_and_detects():
    occ = np.zeros((40, 40), dtype=bool)
    w = make_world(occ, [[0, 0], [39, 39]], uav=(10, 10), uav_fov=10, uav_speed=6)
    assert w.detections() == {}  # (0, 0) lies 5 rows above the FOV's first row
    r = w.step([STAY, STAY], SOUTH)
    assert w.uav_position == (16, 10) and r.detections == {}
    for _ in range(5):
        r = w.step([STAY, STAY], EAST)
    assert w.uav_position == (16, 39)
    for _ in range(4):
        r = w.step([STAY, STAY], SOUTH)
    assert w.uav_position == (39, 39) and r.detections == {1: (39, 39)}


def test_bad_starts():
    occ = np.zeros((3, 3), dtype=bool)
    occ[1, 1] = True
    with pytest.raises(ValueError, match="blocked"):
        make_world(occ, [[1, 1]])
    with pytest.raises(ValueError, match="outside"):
        make_world(occ, [[5, 0]])
