"""UAV search policies: random, lawnmower, greedy (the paper's exploreHeatmap) and a trained PPO.

Every policy maps what a real UAV has, a `UAVState` (its position, its L-PF's particles and weights,
the map), to a move in 1..4 (north, south, east, west); none ever sees the true UGV positions.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np

from agents.params import POLICIES
from agents.uav.heatmap import UAV_CELL_VALUE, heatmap_shape
from agents.uav.lpf import heatmap_kernel
from agents.uav.observation import UAVState, egocentric_observation
from world.errors import ParamError
from world.grid import EAST, NORTH, SOUTH, WEST

DEFAULT_CHECKPOINT = Path(__file__).parent / "policies" / "ppo_uav.pt"


class Policy(Protocol):
    def reset(self) -> None: ...

    def act(self, state: UAVState) -> int: ...


def heatmap(state: UAVState, cell: int) -> np.ndarray:
    """The L-PF heatmap of a state (Algorithm 2's generateHeatmap, UAV cell at -100)."""
    out = np.zeros(heatmap_shape(state.occupancy.shape, cell))
    particles = np.ascontiguousarray(state.particles, dtype=np.int64)
    heatmap_kernel(particles, np.ascontiguousarray(state.weights, dtype=np.float64), cell, out)
    out[state.position[0] // cell, state.position[1] // cell] = UAV_CELL_VALUE
    return out


class RandomPolicy:
    """A uniformly random direction each tick."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng

    def reset(self) -> None:
        pass

    def act(self, state: UAVState) -> int:
        return int(self.rng.integers(NORTH, WEST + 1))


def _toward(position: tuple[int, int], target: tuple[int, int], tolerance: int) -> int | None:
    """The move that closes the larger gap to `target`, or None when both are within `tolerance`."""
    dr, dc = target[0] - position[0], target[1] - position[1]
    if max(abs(dr), abs(dc)) <= tolerance:
        return None
    if abs(dr) >= abs(dc):
        return SOUTH if dr > 0 else NORTH
    return EAST if dc > 0 else WEST


class LawnmowerPolicy:
    """A boustrophedon sweep: north-south passes one FOV apart, then back, forever.

    The waypoints are the ends of each pass, placed so the FOV touches the map's edges; the sweep
    runs west to east and back east to west (a ping-pong), starting at the nearest waypoint.
    """

    def __init__(self, shape: tuple[int, int], fov: int, speed: int) -> None:
        rows, cols = shape
        half = fov // 2
        top, bottom = min(half, rows - 1), min(max(rows - fov + half, half), rows - 1)
        last = min(max(cols - fov + half, half), cols - 1)
        lanes = [*range(min(half, cols - 1), last, fov), last]
        ends = []
        for k, col in enumerate(lanes):
            pair = [(top, col), (bottom, col)]
            ends += pair if k % 2 == 0 else pair[::-1]
        self.waypoints = ends + ends[-2:0:-1] if len(ends) > 2 else ends
        self.tolerance = speed // 2
        self._index: int | None = None

    def reset(self) -> None:
        self._index = None

    def act(self, state: UAVState) -> int:
        pos = state.position
        if self._index is None:
            dist = [abs(pos[0] - r) + abs(pos[1] - c) for r, c in self.waypoints]
            self._index = int(np.argmin(dist))
        for _ in range(len(self.waypoints)):
            move = _toward(pos, self.waypoints[self._index], self.tolerance)
            if move is not None:
                return move
            self._index = (self._index + 1) % len(self.waypoints)
        return NORTH  # a one-cell map: every waypoint is here


class GreedyPolicy:
    """The paper's information-greedy planner: argmax over directions of exploreHeatmap.

    exploreHeatmap(dir) sums the heatmap over the coarse cells the FOV would sweep flying straight
    that way to the map's edge: cells whose centre lies in the FOV's band and ahead of the UAV.
    A plain argmax dithers (the FOV's negative information pushes the mass it flies toward to the
    other side), so the heading is kept until another direction holds `switch_margin` more mass or
    the heading holds none (decision, docs/uav.md). Ties are broken at random.
    """

    def __init__(
        self, fov: int, heatmap_cell: int, rng: np.random.Generator, switch_margin: float = 1.0
    ) -> None:
        self.fov, self.cell, self.rng = fov, heatmap_cell, rng
        self.switch_margin = switch_margin
        self._heading: int | None = None

    def reset(self) -> None:
        self._heading = None

    def explore(self, state: UAVState) -> np.ndarray:
        """exploreHeatmap for (north, south, east, west)."""
        # The UAV's own cell (-100) marks where it is; it is no mass to fly toward or away from.
        heat = np.maximum(heatmap(state, self.cell), 0.0)
        r, c = state.position
        centre_r = (np.arange(heat.shape[0]) + 0.5) * self.cell
        centre_c = (np.arange(heat.shape[1]) + 0.5) * self.cell
        band_r = np.abs(centre_r - (r + 0.5)) < self.fov / 2
        band_c = np.abs(centre_c - (c + 0.5)) < self.fov / 2
        return np.array(
            [
                heat[centre_r < r][:, band_c].sum(),
                heat[centre_r > r + 1][:, band_c].sum(),
                heat[band_r][:, centre_c > c + 1].sum(),
                heat[band_r][:, centre_c < c].sum(),
            ]
        )

    def act(self, state: UAVState) -> int:
        gains = self.explore(state)
        h = self._heading
        if (
            h is not None
            and gains[h - NORTH] > 0
            and gains.max() <= (1 + self.switch_margin) * gains[h - NORTH]
        ):
            return h
        best = np.flatnonzero(gains == gains.max())
        self._heading = int(NORTH + (best[0] if len(best) == 1 else self.rng.choice(best)))
        return self._heading


class PPOPolicy:
    """A trained actor (see agents.uav.ppo) on the env's egocentric observation of the L-PF."""

    def __init__(
        self,
        checkpoint: str | Path | None = None,
        rng: np.random.Generator | None = None,
        deterministic: bool = True,
    ) -> None:
        from agents.uav.ppo import NumpyActor, load_policy

        self.agent, self.env_config = load_policy(checkpoint or DEFAULT_CHECKPOINT)
        self._actor = NumpyActor(self.agent)
        self._configs: dict = {}
        self.rng = rng or np.random.default_rng(0)
        self.deterministic = deterministic

    def reset(self) -> None:
        pass

    def observation(self, state: UAVState) -> np.ndarray:
        """The egocentric observation the actor was trained on, cropped or padded to its size."""
        from dataclasses import replace

        rows, cols = state.occupancy.shape
        here = self._configs.get((rows, cols))
        if here is None:
            here = self._configs[(rows, cols)] = replace(self.env_config, rows=rows, cols=cols)
        obs = egocentric_observation(
            state.particles, state.weights, state.position, (rows, cols), here
        )
        return _fit(obs, self.env_config.ego_side())

    def act(self, state: UAVState) -> int:
        logits = self._actor(self.observation(state)[None])[0]
        if self.deterministic:
            action = int(np.argmax(logits))
        else:
            p = np.exp(logits - logits.max())
            action = int(self.rng.choice(4, p=p / p.sum()))
        return NORTH + action


def _fit(obs: np.ndarray, side: int) -> np.ndarray:
    """Centre-crop or zero-pad (C, E, E) to (C, side, side)."""
    e = obs.shape[1]
    if e == side:
        return obs
    out = np.zeros((obs.shape[0], side, side), dtype=obs.dtype)
    k = min(e, side)
    a, b = (e - k) // 2, (side - k) // 2
    out[:, b : b + k, b : b + k] = obs[:, a : a + k, a : a + k]
    return out


def make_policy(
    name: str,
    shape: tuple[int, int],
    rng: np.random.Generator,
    fov: int = 30,
    speed: int = 6,
    heatmap_cell: int = 10,
    checkpoint: str | Path | None = None,
) -> Policy:
    """The policy called `name` (one of POLICIES) for a `shape` map and the given UAV."""
    if name == "random":
        return RandomPolicy(rng)
    if name == "lawnmower":
        return LawnmowerPolicy(shape, fov, speed)
    if name == "greedy":
        return GreedyPolicy(fov, heatmap_cell, rng)
    if name == "ppo":
        return PPOPolicy(checkpoint, rng)
    raise ParamError(f"unknown UAV policy {name!r}; expected one of {POLICIES}")
