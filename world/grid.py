"""Grid conventions shared by every part: cells are (row, col), moves are small integers."""

from __future__ import annotations

import numpy as np

STAY, NORTH, SOUTH, EAST, WEST = 0, 1, 2, 3, 4
MOVE_NAMES = ("stay", "north", "south", "east", "west")
# Row/col displacement of each move; north is towards row 0.
DELTAS = np.array([[0, 0], [-1, 0], [1, 0], [0, 1], [0, -1]], dtype=np.int64)


def free_cells(occupancy: np.ndarray) -> np.ndarray:
    """(N, 2) int64 array of the free cells' (row, col), in row-major order."""
    return np.argwhere(~occupancy).astype(np.int64)


def in_bounds(shape: tuple[int, int], row: int, col: int) -> bool:
    return 0 <= row < shape[0] and 0 <= col < shape[1]


def apply_move(occupancy: np.ndarray, position: tuple[int, int], move: int) -> tuple[int, int]:
    """Where one unit move takes a ground robot: blocked cells and the map edge stop it."""
    dr, dc = DELTAS[move]
    row, col = position[0] + int(dr), position[1] + int(dc)
    if in_bounds(occupancy.shape, row, col) and not occupancy[row, col]:
        return row, col
    return position


def random_walk_moves(rng: np.random.Generator, size) -> np.ndarray:
    """The UGV random walk, drawn: int8 unit moves, each uniform over stay, N, S, E, W. Applied as
    by `apply_move`, a blocked move is a stay. The one model of a UGV that moves at random (the
    `random` baseline, the UAV env's UGVs) and of where an unseen UGV may have gone (the L-PF's
    particles, a VPM UGV's aged particles of a teammate)."""
    return rng.integers(0, len(DELTAS), size=size, dtype=np.int8)
