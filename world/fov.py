"""The UAV's geometry: square downward field of view and its flight over the map."""

from __future__ import annotations

import numpy as np
from numba import njit

from world.grid import DELTAS


def fov_bounds(
    center: tuple[int, int], fov: int, shape: tuple[int, int]
) -> tuple[int, int, int, int]:
    """Half-open (row0, row1, col0, col1) of the FOV square, clipped to the map.

    The square has side `fov` cells and starts `fov // 2` cells before the UAV's cell, so for an
    odd side it is centred on the UAV and for an even side the UAV is just below and right of centre.
    """
    box = np.empty(4, dtype=np.int64)
    fov_box(center[0], center[1], fov, shape[0], shape[1], box)
    return int(box[0]), int(box[1]), int(box[2]), int(box[3])


@njit(cache=True)
def fov_box(row, col, fov, rows, cols, box):
    """`fov_bounds` for kernels: writes (row0, row1, col0, col1) into `box`."""
    half = fov // 2
    box[0], box[1] = max(row - half, 0), min(row - half + fov, rows)
    box[2], box[3] = max(col - half, 0), min(col - half + fov, cols)


@njit(cache=True)
def uav_step_kernel(position, move, speed, deltas, rows, cols):
    """`uav_step` for kernels, in place on a (2,) position array."""
    position[0] = min(max(position[0] + deltas[move, 0] * speed, 0), rows - 1)
    position[1] = min(max(position[1] + deltas[move, 1] * speed, 0), cols - 1)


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
    at = np.array(position, dtype=np.int64)
    uav_step_kernel(at, move, speed, DELTAS, shape[0], shape[1])
    return int(at[0]), int(at[1])
