"""The UAV's geometry: square downward field of view and its flight over the map."""

from __future__ import annotations

import numpy as np

from world.grid import DELTAS


def fov_bounds(
    center: tuple[int, int], fov: int, shape: tuple[int, int]
) -> tuple[int, int, int, int]:
    """Half-open (row0, row1, col0, col1) of the FOV square, clipped to the map.

    The square has side `fov` cells and starts `fov // 2` cells before the UAV's cell, so for an
    odd side it is centred on the UAV and for an even side the UAV is just below and right of centre.
    """
    half = fov // 2
    r0, c0 = center[0] - half, center[1] - half
    return max(r0, 0), min(r0 + fov, shape[0]), max(c0, 0), min(c0 + fov, shape[1])


def in_fov(points: np.ndarray, center: tuple[int, int], fov: int) -> np.ndarray:
    """Boolean mask over (N, 2) points: which lie inside the FOV square of a UAV at `center`."""
    points = np.asarray(points, dtype=np.int64).reshape(-1, 2)
    half = fov // 2
    rel = points - np.asarray(center, dtype=np.int64) + half
    return np.all((rel >= 0) & (rel < fov), axis=1)


def uav_step(
    position: tuple[int, int], move: int, speed: int, shape: tuple[int, int]
) -> tuple[int, int]:
    """The UAV flies `speed` cells in a direction over obstacles, stopping at the map edge."""
    dr, dc = DELTAS[move]
    row = min(max(position[0] + int(dr) * speed, 0), shape[0] - 1)
    col = min(max(position[1] + int(dc) * speed, 0), shape[1] - 1)
    return row, col
