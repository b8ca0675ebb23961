"""A scenario's ground: its occupancy grid and where the robots start.

Kept apart from deploy/scenario/team.py, which builds the team's tables and the world and so
imports numba, so that the processes that only check a scenario's map or record it (the CLI and
a distributed run's supervisor, the coordinator, a host's spec) do not (agents/params.py).
"""

from __future__ import annotations

import math

import numpy as np

from deploy.scenario.config import Scenario, ScenarioError, resolve_path, scenario_label
from world.grid import in_bounds
from world.maps import (
    MapError,
    coarsen,
    coarsen_factor,
    known_box,
    random_free_cells,
    random_map,
    read_map,
)


def build_map(sc: Scenario) -> np.ndarray:
    """The scenario's occupancy grid (True = blocked): its map file, or a random map of its seed."""
    if sc.map.file is not None:
        return _file_map(sc)
    m = sc.map
    rng = np.random.default_rng([sc.seed, 0])
    try:
        return random_map(m.rows, m.cols, m.obstacles, m.obstacle_side, rng)
    except MapError as e:
        raise MapError(f"{scenario_label(sc)}: map: {e}") from None


def _file_map(sc: Scenario) -> np.ndarray:
    """The map file's grid, cropped to its known area (map.crop) and coarsened to planning cells
    of map.cell_m metres when the file has a resolution (a ROS map). A map without a scale is
    taken as it is: there map.cell_m is the size of its cells."""
    m = sc.map
    read = read_map(resolve_path(sc, m.file))
    grid = read.occupancy
    factor = 1
    if read.resolution is not None and m.cell_m is not None:
        try:
            factor = coarsen_factor(read.resolution, m.cell_m)
        except MapError as e:
            raise ScenarioError(f"{scenario_label(sc)}: map.cell_m: {e}") from None
    if m.crop == "known":
        margin = 0  # a map without a scale knows every cell: the box is the whole map
        if read.resolution is not None:
            margin_m = m.crop_margin_m if m.crop_margin_m is not None else factor * read.resolution
            margin = math.ceil(round(margin_m / read.resolution, 9))
        rows, cols = known_box(read.known, margin)
        grid = grid[rows, cols]
    grid = coarsen(grid, factor) if factor > 1 else grid
    if grid.all():
        raise MapError(
            f"{resolve_path(sc, m.file)}: no free cell is left at map.cell_m {m.cell_m:g}"
        )
    return np.ascontiguousarray(grid)


def map_is_metric(sc: Scenario) -> bool:
    """Whether the scenario's cells have a size in metres (map.cell_m: every ROS map has one)."""
    return sc.map.cell_m is not None


def start_positions(
    sc: Scenario, occupancy: np.ndarray
) -> tuple[np.ndarray, tuple[int, int] | None]:
    """UGV starts as a (count, 2) int64 array, and the UAV's start (None when it is disabled).

    Random starts come from one generator seeded [seed, 1]: distinct free cells for the UGVs, then
    any cell for the UAV (it flies above obstacles), or a free cell on a metric map, whose blocked
    cells are mostly unknown space that a UAV has no reason to start over. Given starts are
    checked against the map.
    """
    rng = np.random.default_rng([sc.seed, 1])
    ugvs = _ugv_starts(sc, occupancy, rng)
    uav = _uav_start_cell(sc, occupancy, rng) if sc.uav.enabled else None
    return ugvs, uav


def _ugv_starts(sc: Scenario, occupancy: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    rows, cols = occupancy.shape
    if sc.ugv.start != "random":
        for i, (r, c) in enumerate(sc.ugv.start):
            inside = in_bounds(occupancy.shape, r, c)
            if not inside or occupancy[r, c]:
                why = "blocked" if inside else "outside the map"
                raise ScenarioError(
                    f"{scenario_label(sc)}: ugv.start[{i}]: expected a free cell of the {rows}x{cols} map, "
                    f"got [{r}, {c}] ({why})"
                )
        return np.array(sc.ugv.start, dtype=np.int64).reshape(-1, 2)
    free = int(np.count_nonzero(~occupancy))
    if sc.ugv.count > free:
        raise ScenarioError(
            f"{scenario_label(sc)}: ugv.count: expected at most the map's {free} free cells, got {sc.ugv.count}"
        )
    if sc.ugv.count == 0:
        return np.zeros((0, 2), dtype=np.int64)
    return random_free_cells(occupancy, sc.ugv.count, rng).astype(np.int64)


def _uav_start_cell(
    sc: Scenario, occupancy: np.ndarray, rng: np.random.Generator
) -> tuple[int, int]:
    shape = occupancy.shape
    if sc.uav.start == "random" and map_is_metric(sc):
        r, c = random_free_cells(occupancy, 1, rng)[0]
        return int(r), int(c)
    if sc.uav.start == "random":
        return int(rng.integers(shape[0])), int(rng.integers(shape[1]))
    r, c = sc.uav.start
    if not in_bounds(shape, r, c):
        raise ScenarioError(
            f"{scenario_label(sc)}: uav.start: expected a cell of the {shape[0]}x{shape[1]} map, got [{r}, {c}]"
        )
    return r, c
