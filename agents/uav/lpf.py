"""The UAV's latency-weighted particle filter (L-PF, the paper's Algorithm 2) and its heatmap.

Per UGV `r` the filter keeps `P` particles (its position belief) and one latency weight `W_r`, the
time since the UAV last saw it. Each tick: `motion` moves every particle by the UGV motion model,
`measurement` is the UAV's square FOV plus the UGVs it detected there, `resample` collapses a
detected UGV's particles onto it and pushes an undetected UGV's particles out of the FOV (negative
information), `updateLatency` sets `W_r <- 0` if `r` was seen and `W_r + D` otherwise, and
`generateHeatmap` sums the particles' weights over coarse cells, with the UAV's own cell at -100.

The kernels are small `@njit` functions on arrays; every random number is drawn beforehand from one
`np.random.Generator`, so the plain numpy reference (`backend="numpy"`) gives identical results and
serves as the test oracle. The numba kernels (`*_kernel`) are public because the UAV env's batched
step and the policies' heatmap call them too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from agents.uav.heatmap import UAV_CELL_VALUE, heatmap_shape, sum_weights
from world.errors import ParamError
from world.fov import fov_bounds
from world.grid import DELTAS, free_cells, random_walk_moves

N_MOVES = len(DELTAS)  # STAY, NORTH, SOUTH, EAST, WEST: world.grid.random_walk_moves's choices


@dataclass(frozen=True)
class LPFConfig:
    """Parameters of the L-PF; defaults are the paper's UAV setup."""

    particles: int = 10
    """Particles per UGV (the paper's 10)."""
    weight_gain: float = 1.0
    """D: how much an unseen UGV's latency weight grows per tick."""
    ugv_speed: int = 3
    """Unit moves a UGV makes per tick in the motion model (random walk over stay/N/S/E/W)."""
    fov: int = 30
    """Side of the UAV's square field of view, in cells."""
    heatmap_cell: int = 10
    """Side of a coarse heatmap cell, in map cells."""
    exit_tries: int = 4
    """Random free cells tried per particle when it is scattered outside the FOV."""
    scatter: float = 0.0
    """Probability that a particle pushed out of the FOV lands on a uniform random free cell outside
    it rather than on a copy of another particle of its UGV (keeps 10 particles from locking in)."""

    def __post_init__(self) -> None:
        for name in ("particles", "ugv_speed", "fov", "heatmap_cell", "exit_tries"):
            if getattr(self, name) < 1:
                raise ParamError(f"LPFConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.scatter <= 1.0:
            raise ParamError(f"LPFConfig.scatter must be in [0, 1], got {self.scatter}")
        if self.weight_gain < 0:
            raise ParamError(f"LPFConfig.weight_gain must be >= 0, got {self.weight_gain}")


# --- numba kernels -----------------------------------------------------------------------------


@njit(cache=True)
def motion_kernel(occupancy, points, moves, deltas):
    """Random-walk each (M, 2) point through its row of (M, S) unit moves; walls stop a move."""
    rows, cols = occupancy.shape
    for i in range(points.shape[0]):
        r, c = points[i, 0], points[i, 1]
        for s in range(moves.shape[1]):
            nr = r + deltas[moves[i, s], 0]
            nc = c + deltas[moves[i, s], 1]
            if 0 <= nr < rows and 0 <= nc < cols and not occupancy[nr, nc]:
                r, c = nr, nc
        points[i, 0], points[i, 1] = r, c


@njit(cache=True)
def _inside(r, c, box):
    return box[0] <= r < box[1] and box[2] <= c < box[3]


@njit(cache=True)
def resample_kernel(particles, detected, detections, box, pick, exits, free, scatter):
    """Algorithm 2's resample on (R, P, 2) particles, in place.

    A detected UGV's particles collapse onto its detection. An undetected UGV's particle inside the
    FOV `box` becomes, with probability `scatter` or when none is outside, a random free cell outside
    the FOV (tried `K` times, then the next such cell in scan order); otherwise a copy of one of the
    UGV's particles outside it. `pick` decides both: below `scatter` it scatters.
    """
    n_ugvs, n_particles = particles.shape[0], particles.shape[1]
    n_free = free.shape[0]
    survivors = np.empty(n_particles, np.int64)
    for r in range(n_ugvs):
        if detected[r]:
            for p in range(n_particles):
                particles[r, p, 0], particles[r, p, 1] = detections[r, 0], detections[r, 1]
            continue
        n_out = 0
        for p in range(n_particles):
            if not _inside(particles[r, p, 0], particles[r, p, 1], box):
                survivors[n_out] = p
                n_out += 1
        if n_out == n_particles:
            continue
        for p in range(n_particles):
            if not _inside(particles[r, p, 0], particles[r, p, 1], box):
                continue
            if n_out > 0 and pick[r, p] >= scatter:
                k = survivors[min(int((pick[r, p] - scatter) / (1.0 - scatter) * n_out), n_out - 1)]
                particles[r, p, 0], particles[r, p, 1] = particles[r, k, 0], particles[r, k, 1]
                continue
            placed = False
            for t in range(exits.shape[2]):
                f = int(exits[r, p, t] * n_free)
                if not _inside(free[f, 0], free[f, 1], box):
                    particles[r, p, 0], particles[r, p, 1] = free[f, 0], free[f, 1]
                    placed = True
                    break
            if not placed:
                start = int(pick[r, p] * n_free)
                for j in range(n_free):
                    f = (start + j) % n_free
                    if not _inside(free[f, 0], free[f, 1], box):
                        particles[r, p, 0], particles[r, p, 1] = free[f, 0], free[f, 1]
                        break


@njit(cache=True)
def update_latency_kernel(weights, detected, gain):
    for r in range(weights.shape[0]):
        weights[r] = 0.0 if detected[r] else weights[r] + gain


@njit(cache=True)
def heatmap_kernel(particles, weights, cell, out):
    """Add each particle's latency weight to its coarse cell of `out` (zeroed first)."""
    out[:] = 0.0
    for r in range(particles.shape[0]):
        for p in range(particles.shape[1]):
            out[particles[r, p, 0] // cell, particles[r, p, 1] // cell] += weights[r]


# --- numpy reference (the test oracle) ---------------------------------------------------------


def _motion_numpy(occupancy, points, moves, deltas):
    for s in range(moves.shape[1]):
        cand = points + deltas[moves[:, s]]
        ok = np.all((cand >= 0) & (cand < occupancy.shape), axis=1)
        ok[ok] = ~occupancy[cand[ok, 0], cand[ok, 1]]
        points[ok] = cand[ok]


def _resample_numpy(particles, detected, detections, box, pick, exits, free, scatter):
    def inside(pts):
        return (
            (pts[..., 0] >= box[0])
            & (pts[..., 0] < box[1])
            & (pts[..., 1] >= box[2])
            & (pts[..., 1] < box[3])
        )

    for r in range(particles.shape[0]):
        if detected[r]:
            particles[r] = detections[r]
            continue
        ins = inside(particles[r])
        if not ins.any():
            continue
        survivors = np.flatnonzero(~ins)
        for p in np.flatnonzero(ins):
            if len(survivors) and pick[r, p] >= scatter:
                u = (pick[r, p] - scatter) / (1.0 - scatter)
                particles[r, p] = particles[
                    r, survivors[min(int(u * len(survivors)), len(survivors) - 1)]
                ]
                continue
            tries = free[(exits[r, p] * len(free)).astype(np.int64)]
            outside = ~inside(tries)
            if outside.any():
                particles[r, p] = tries[np.argmax(outside)]
                continue
            order = free[np.roll(np.arange(len(free)), -int(pick[r, p] * len(free)))]
            outside = ~inside(order)
            if outside.any():
                particles[r, p] = order[np.argmax(outside)]


def _update_latency_numpy(weights, detected, gain):
    weights[:] = np.where(detected, 0.0, weights + gain)


_BACKENDS = {
    "numba": (motion_kernel, resample_kernel, update_latency_kernel, heatmap_kernel),
    "numpy": (_motion_numpy, _resample_numpy, _update_latency_numpy, sum_weights),
}


# --- public filter -----------------------------------------------------------------------------


class LatencyParticleFilter:
    """Algorithm 2 for `n_ugvs` UGVs on a known map; all randomness from the given generator.

    `particles` is (R, P, 2) int64 (row, col), `weights` is W (R,) float64; both are live arrays for
    telemetry (do not write to them). Use `start` at tick 0 (the env's reset), then `step` once per
    tick (or `predict` then `observe`).
    """

    def __init__(
        self,
        occupancy: np.ndarray,
        n_ugvs: int,
        rng: np.random.Generator,
        config: LPFConfig | None = None,
        initial_positions: np.ndarray | None = None,
        backend: str = "numba",
    ) -> None:
        occupancy = np.asarray(occupancy)
        if occupancy.ndim != 2 or occupancy.dtype != bool:
            raise ValueError(
                f"occupancy must be a 2D bool array, got {occupancy.dtype} {occupancy.shape}"
            )
        if n_ugvs < 0:
            raise ParamError(f"n_ugvs must be >= 0, got {n_ugvs}")
        if backend not in _BACKENDS:
            raise ParamError(f"backend must be one of {sorted(_BACKENDS)}, got {backend!r}")
        self.config = config or LPFConfig()
        self.occupancy = np.ascontiguousarray(occupancy)
        self.free = free_cells(self.occupancy)
        if len(self.free) == 0:
            raise ValueError("the map has no free cell")
        self.n_ugvs = n_ugvs
        self.rng = rng
        self._kernels = _BACKENDS[backend]
        P = self.config.particles
        if initial_positions is None:
            # Nothing known yet: the belief is uniform over the free cells.
            idx = rng.integers(0, len(self.free), size=(n_ugvs, P))
            self.particles = self.free[idx].copy()
        else:
            start = self._check_positions(np.asarray(initial_positions, dtype=np.int64), n_ugvs)
            self.particles = np.repeat(start[:, None, :], P, axis=1).copy()
        self.weights = np.zeros(n_ugvs, dtype=np.float64)
        self._heat = np.zeros(heatmap_shape(occupancy.shape, self.config.heatmap_cell))

    def _check_positions(self, positions: np.ndarray, count: int) -> np.ndarray:
        positions = positions.reshape(-1, 2)
        if len(positions) != count:
            raise ValueError(f"expected {count} positions, got {len(positions)}")
        inb = np.all((positions >= 0) & (positions < self.occupancy.shape), axis=1)
        if not inb.all() or self.occupancy[positions[:, 0], positions[:, 1]].any():
            raise ValueError(f"positions must be free cells of the map, got {positions.tolist()}")
        return positions

    def _check_uav(self, position) -> tuple[int, int]:
        row, col = (int(x) for x in position)
        if not (0 <= row < self.occupancy.shape[0] and 0 <= col < self.occupancy.shape[1]):
            raise ValueError(f"UAV position {position} is off the {self.occupancy.shape} map")
        return row, col

    def predict(self) -> None:
        """motion: move every particle by the UGV motion model (world.grid.random_walk_moves)."""
        shape = (self.n_ugvs * self.config.particles, self.config.ugv_speed)
        moves = random_walk_moves(self.rng, shape)
        self._kernels[0](self.occupancy, self.particles.reshape(-1, 2), moves, DELTAS)

    def observe(
        self, uav_position: tuple[int, int], detections: dict[int, tuple[int, int]]
    ) -> None:
        """measurement + resample + updateLatency for a UAV at `uav_position` that saw `detections`.

        `detections` maps a UGV index to the cell where the UAV saw it (normally inside its FOV).
        """
        detected = self._measure(uav_position, detections)
        self._kernels[2](self.weights, detected, float(self.config.weight_gain))

    def start(
        self, uav_position: tuple[int, int], detections: dict[int, tuple[int, int]]
    ) -> np.ndarray:
        """Tick 0, as the env's reset: measurement + resample only (no motion, W unchanged);
        returns the heatmap. Every later tick is `step`."""
        self._measure(uav_position, detections)
        return self.heatmap(uav_position)

    def _measure(
        self, uav_position: tuple[int, int], detections: dict[int, tuple[int, int]]
    ) -> np.ndarray:
        """measurement + resample; returns which UGVs were detected."""
        shape = (self.n_ugvs, self.config.particles)
        pick = self.rng.random(shape)
        exits = self.rng.random((*shape, self.config.exit_tries))
        detected = np.zeros(self.n_ugvs, dtype=np.bool_)
        where = np.zeros((self.n_ugvs, 2), dtype=np.int64)
        for r, cell in detections.items():
            if not 0 <= int(r) < self.n_ugvs:
                raise ValueError(f"detection of unknown UGV {r} (have {self.n_ugvs})")
            detected[int(r)] = True
            where[int(r)] = self._check_positions(np.asarray(cell, dtype=np.int64), 1)[0]
        uav_position = self._check_uav(uav_position)
        box = np.array(fov_bounds(uav_position, self.config.fov, self.occupancy.shape))
        resample = self._kernels[1]
        resample(self.particles, detected, where, box, pick, exits, self.free, self.config.scatter)
        return detected

    def step(
        self, uav_position: tuple[int, int], detections: dict[int, tuple[int, int]]
    ) -> np.ndarray:
        """One tick of Algorithm 2; returns the heatmap."""
        self.predict()
        self.observe(uav_position, detections)
        return self.heatmap(uav_position)

    def heatmap(self, uav_position: tuple[int, int]) -> np.ndarray:
        """generateHeatmap: (ceil(H/cell), ceil(W/cell)) sums of particle weights; UAV cell -100."""
        uav_position = self._check_uav(uav_position)
        cell = self.config.heatmap_cell
        self._kernels[3](self.particles, self.weights, cell, self._heat)
        out = self._heat.copy()
        out[uav_position[0] // cell, uav_position[1] // cell] = UAV_CELL_VALUE
        return out

    @property
    def reward(self) -> float:
        """The paper's per-tick reward, -sum_r W_r."""
        return -float(self.weights.sum())
