"""What a UAV policy sees: the UAV's own state and the egocentric observation the learner acts on.

`UAVState` is what a real UAV has at a tick (its cell, its L-PF, the map; never the true UGV
positions). The egocentric observation is two channels of side E = 2m+1 coarse cells centred on the
UAV (decision, see docs/uav.md): the L-PF heatmap binned around the UAV, as log1p(sum of W / (P D)),
and the fraction of each coarse cell that lies on the map (which encodes where the UAV is).

This module sits below the env, the policies and PPO and imports none of them, so that all three
can use it without an import circle.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numba import njit

N_CHANNELS = 2


@dataclass(frozen=True, eq=False)
class UAVState:
    """What the UAV knows at a tick: its cell, its L-PF (particles (R, P, 2), weights (R,)), the map."""

    position: tuple[int, int]
    particles: np.ndarray
    weights: np.ndarray
    occupancy: np.ndarray


class ObservationConfig(Protocol):
    """The settings the observation depends on; `agents.uav.env.UAVSearchConfig` is one.

    A protocol rather than the env's config class, so that this module need not import the env.
    """

    @property
    def particles(self) -> int: ...

    @property
    def weight_gain(self) -> float: ...

    @property
    def heatmap_cell(self) -> int: ...

    def ego_side(self) -> int: ...


def heat_norm(config: ObservationConfig) -> float:
    """P D: the heatmap divisor, so one UGV's full weight after one tick reads as log1p(1)."""
    # The floor keeps D = 0 (weights never grow) from dividing by zero.
    return float(config.particles * max(config.weight_gain, 1e-9))


@njit(cache=True)
def egocentric_kernel(particles, weights, uav, rows, cols, cell, norm, out):
    """(N, 2, E, E) egocentric observation of N worlds, in place: log1p(heatmap / norm), on-map."""
    side = out.shape[2]
    c = side // 2
    half = cell // 2
    for i in range(out.shape[0]):
        heat = out[i, 0]
        heat[:] = 0.0
        for r in range(particles.shape[1]):
            w = weights[i, r]
            for p in range(particles.shape[2]):
                a = (particles[i, r, p, 0] - uav[i, 0] + half) // cell + c
                b = (particles[i, r, p, 1] - uav[i, 1] + half) // cell + c
                heat[a, b] += w
        for a in range(side):
            lo = uav[i, 0] + (a - c) * cell - half
            fr = (min(lo + cell, rows) - max(lo, 0)) / cell
            for b in range(side):
                heat[a, b] = np.log1p(heat[a, b] / norm)
                lo2 = uav[i, 1] + (b - c) * cell - half
                fc = (min(lo2 + cell, cols) - max(lo2, 0)) / cell
                out[i, 1, a, b] = max(fr, 0.0) * max(fc, 0.0)


def egocentric_observation(
    particles: np.ndarray,
    weights: np.ndarray,
    uav_position: tuple[int, int] | np.ndarray,
    shape: tuple[int, int],
    config: ObservationConfig,
) -> np.ndarray:
    """The learner's observation of one L-PF state: (2, E, E) float32 (see the module docstring)."""
    out = np.zeros((1, N_CHANNELS, config.ego_side(), config.ego_side()), dtype=np.float32)
    egocentric_kernel(
        np.ascontiguousarray(particles, dtype=np.int64)[None],
        np.ascontiguousarray(weights, dtype=np.float64)[None],
        np.asarray(uav_position, dtype=np.int64).reshape(1, 2),
        shape[0],
        shape[1],
        config.heatmap_cell,
        heat_norm(config),
        out,
    )
    return out[0]
