"""The paper's UAV search task as a Gymnasium env (`vpm/UAVSearch-v0`), single and vectorised.

UGVs random-walk on a random obstructed map; the UAV flies over it, keeps an L-PF of the UGVs and
is rewarded `-sum_r W_r` each tick. Both env classes step the same numba kernels over a batch of
worlds (the single env is a batch of one), and draw every random number from one generator.

Observation: two egocentric channels of side E = 2m+1 coarse cells centred on the UAV (decision,
see docs/uav.md): the L-PF heatmap binned around the UAV, as log1p(sum of W / (P D)), and the
fraction of each coarse cell that lies on the map (which encodes where the UAV is). Obstacles are
left out: the UAV flies over them and the particles already respect them (agents.uav.observation
builds it). Actions: Discrete(4), action `a` is the move `a + 1` (north, south, east, west).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from numba import njit

from agents.uav.lpf import N_MOVES, LPFConfig, motion_kernel, resample_kernel, update_latency_kernel
from agents.uav.observation import N_CHANNELS, UAVState, egocentric_kernel, heat_norm
from world.errors import ParamError
from world.fov import fov_box, uav_step_kernel
from world.grid import DELTAS, free_cells
from world.maps import random_free_cells, random_map

ENV_ID = "vpm/UAVSearch-v0"


@dataclass(frozen=True)
class UAVSearchConfig:
    """The task; defaults are the paper's UAV setup (Figs. 8-9 vary `obstacles` and `n_ugvs`)."""

    rows: int = 100
    """Map height in cells."""
    cols: int = 100
    """Map width in cells."""
    n_ugvs: int = 4
    """Number of random-walking UGVs."""
    obstacles: int = 40
    """Random rectangular obstacles per map (a new map each episode)."""
    obstacle_side: tuple[int, int] = (4, 11)
    """Closed range of obstacle side lengths."""
    ugv_speed: int = 3
    """Unit moves (uniform over stay/N/S/E/W) each UGV makes per tick."""
    fov: int = 30
    """Side of the UAV's square field of view."""
    speed: int = 6
    """Cells the UAV flies per tick."""
    particles: int = 10
    """L-PF particles per UGV."""
    weight_gain: float = 1.0
    """The paper's D."""
    heatmap_cell: int = 10
    """Side of a coarse heatmap cell."""
    scatter: float = 0.0
    """L-PF: probability that a particle pushed out of the FOV is scattered uniformly outside it."""
    episode_ticks: int = 1000
    """Ticks per episode (then truncated)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "obstacle_side", tuple(self.obstacle_side))
        for name in ("rows", "cols", "ugv_speed", "fov", "speed", "particles", "heatmap_cell"):
            if getattr(self, name) < 1:
                raise ParamError(f"UAVSearchConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.scatter <= 1.0:
            raise ParamError(f"UAVSearchConfig.scatter must be in [0, 1], got {self.scatter}")
        if self.n_ugvs < 1 or self.obstacles < 0 or self.episode_ticks < 1:
            raise ParamError(f"bad UAVSearchConfig counts: {self}")

    def lpf(self) -> LPFConfig:
        return LPFConfig(
            particles=self.particles,
            weight_gain=self.weight_gain,
            ugv_speed=self.ugv_speed,
            fov=self.fov,
            heatmap_cell=self.heatmap_cell,
            scatter=self.scatter,
        )

    def ego_side(self) -> int:
        """E: coarse cells per side of the egocentric observation, enough to see the whole map."""
        half, cell = self.heatmap_cell // 2, self.heatmap_cell
        m = max(
            max(-((half - (n - 1)) // cell), (n - 1 + half) // cell) for n in (self.rows, self.cols)
        )
        return 2 * m + 1


def make_config(config: UAVSearchConfig | None = None, **overrides) -> UAVSearchConfig:
    """A config from defaults or `config`, with keyword overrides; unknown keys are errors."""
    base = config or UAVSearchConfig()
    unknown = set(overrides) - set(asdict(base))
    if unknown:
        raise TypeError(f"unknown UAVSearch option(s): {sorted(unknown)}")
    return replace(base, **overrides)


# --- kernels -----------------------------------------------------------------------------------


@njit(cache=True)
def _measure(uav, ugv, particles, free, fov, rows, cols, pick, exits, scatter, detected, box):
    """measurement + resample for one world: which UGVs the FOV holds; negative information."""
    fov_box(uav[0], uav[1], fov, rows, cols, box)
    for r in range(ugv.shape[0]):
        detected[r] = box[0] <= ugv[r, 0] < box[1] and box[2] <= ugv[r, 1] < box[3]
    resample_kernel(particles, detected, ugv, box, pick, exits, free, scatter)


@njit(cache=True)
def _step_batch(
    occ,
    free,
    n_free,
    uav,
    ugv,
    particles,
    weights,
    actions,
    ugv_moves,
    moves,
    pick,
    exits,
    fov,
    speed,
    gain,
    scatter,
    deltas,
    detected,
    rewards,
):
    """One tick of every world: UAV flies, UGVs and particles move, L-PF update, reward."""
    rows, cols = occ.shape[1], occ.shape[2]
    box = np.empty(4, np.int64)
    n_points = particles.shape[1] * particles.shape[2]
    for i in range(occ.shape[0]):
        m = actions[i] + 1
        uav_step_kernel(uav[i], m, speed, deltas, rows, cols)
        motion_kernel(occ[i], ugv[i], ugv_moves[i], deltas)
        motion_kernel(
            occ[i], particles[i].reshape(n_points, 2), moves[i].reshape(n_points, -1), deltas
        )
        _measure(
            uav[i],
            ugv[i],
            particles[i],
            free[i, : n_free[i]],
            fov,
            rows,
            cols,
            pick[i],
            exits[i],
            scatter,
            detected[i],
            box,
        )
        update_latency_kernel(weights[i], detected[i], gain)
        rewards[i] = -weights[i].sum()


# --- batch of worlds ---------------------------------------------------------------------------


class _Worlds:
    """The state of N worlds as arrays, stepped and reset together or one by one."""

    def __init__(self, config: UAVSearchConfig, n: int) -> None:
        c = config
        self.config = c
        self.n = n
        self.occ = np.zeros((n, c.rows, c.cols), dtype=np.bool_)
        self.free = np.zeros((n, c.rows * c.cols, 2), dtype=np.int64)
        self.n_free = np.zeros(n, dtype=np.int64)
        self.uav = np.zeros((n, 2), dtype=np.int64)
        self.ugv = np.zeros((n, c.n_ugvs, 2), dtype=np.int64)
        self.particles = np.zeros((n, c.n_ugvs, c.particles, 2), dtype=np.int64)
        self.weights = np.zeros((n, c.n_ugvs), dtype=np.float64)
        self.detected = np.zeros((n, c.n_ugvs), dtype=np.bool_)
        self.rewards = np.zeros(n, dtype=np.float64)
        self.ticks = np.zeros(n, dtype=np.int64)
        self.returns = np.zeros(n, dtype=np.float64)
        side = c.ego_side()
        self.obs = np.zeros((n, N_CHANNELS, side, side), dtype=np.float32)

    def _draw(self, rng: np.random.Generator, n: int):
        c = self.config
        shape = (n, c.n_ugvs, c.particles)
        return (
            rng.integers(0, N_MOVES, size=(n, c.n_ugvs, c.ugv_speed), dtype=np.int8),
            rng.integers(0, N_MOVES, size=(*shape, c.ugv_speed), dtype=np.int8),
            rng.random(shape),
            rng.random((*shape, c.lpf().exit_tries)),
        )

    def reset_one(self, i: int, rng: np.random.Generator) -> None:
        c = self.config
        occ = random_map(c.rows, c.cols, c.obstacles, c.obstacle_side, rng)
        free = free_cells(occ)
        self.occ[i] = occ
        self.free[i, : len(free)] = free
        self.n_free[i] = len(free)
        self.uav[i] = rng.integers(0, (c.rows, c.cols))
        self.ugv[i] = random_free_cells(occ, c.n_ugvs, rng)
        # The UAV knows nothing at first: each belief is uniform over the free cells, W = 0.
        self.particles[i] = free[rng.integers(0, len(free), size=(c.n_ugvs, c.particles))]
        self.weights[i] = 0.0
        self.ticks[i] = 0
        self.returns[i] = 0.0
        _, _, pick, exits = self._draw(rng, 1)
        box = np.empty(4, dtype=np.int64)
        _measure(
            self.uav[i],
            self.ugv[i],
            self.particles[i],
            free,
            c.fov,
            c.rows,
            c.cols,
            pick[0],
            exits[0],
            float(c.scatter),
            self.detected[i],
            box,
        )

    def step(self, actions: np.ndarray, rng: np.random.Generator) -> None:
        c = self.config
        ugv_moves, moves, pick, exits = self._draw(rng, self.n)
        _step_batch(
            self.occ,
            self.free,
            self.n_free,
            self.uav,
            self.ugv,
            self.particles,
            self.weights,
            actions,
            ugv_moves,
            moves,
            pick,
            exits,
            c.fov,
            c.speed,
            float(c.weight_gain),
            float(c.scatter),
            DELTAS,
            self.detected,
            self.rewards,
        )
        self.ticks += 1
        self.returns += self.rewards

    def observe(self) -> np.ndarray:
        c = self.config
        egocentric_kernel(
            self.particles,
            self.weights,
            self.uav,
            c.rows,
            c.cols,
            c.heatmap_cell,
            heat_norm(c),
            self.obs,
        )
        return self.obs


def _spaces(config: UAVSearchConfig) -> tuple[spaces.Box, spaces.Discrete]:
    side = config.ego_side()
    # No coarse cell holds more than every UGV's particles at the largest weight an episode allows.
    top = max(
        np.log1p(
            config.n_ugvs
            * config.episode_ticks
            * config.weight_gain
            * config.particles
            / heat_norm(config)
        ),
        1.0,
    )
    obs = spaces.Box(
        low=0.0, high=np.float32(top), shape=(N_CHANNELS, side, side), dtype=np.float32
    )
    return obs, spaces.Discrete(4)


def _check_actions(actions: np.ndarray, n: int) -> np.ndarray:
    actions = np.asarray(actions, dtype=np.int64).reshape(-1)
    if actions.shape != (n,) or ((actions < 0) | (actions > 3)).any():
        raise ValueError(f"expected {n} actions in 0..3, got {actions.tolist()}")
    return actions


class UAVSearchEnv(gym.Env):
    """One world of the paper's UAV search task. See the module docstring."""

    metadata = {"render_modes": []}

    def __init__(self, config: UAVSearchConfig | None = None, **overrides) -> None:
        self.config = make_config(config, **overrides)
        self.observation_space, self.action_space = _spaces(self.config)
        self._worlds = _Worlds(self.config, 1)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._worlds.reset_one(0, self.np_random)
        return self._worlds.observe()[0].copy(), self._info()

    def step(self, action):
        w = self._worlds
        w.step(_check_actions(action, 1), self.np_random)
        truncated = bool(w.ticks[0] >= self.config.episode_ticks)
        return w.observe()[0].copy(), float(w.rewards[0]), False, truncated, self._info()

    def _info(self) -> dict:
        w = self._worlds
        return {"tick": int(w.ticks[0]), "detected": w.detected[0].copy()}

    # What a real UAV has: its position, its L-PF and the map (never the true UGV positions).
    @property
    def uav_position(self) -> tuple[int, int]:
        return int(self._worlds.uav[0, 0]), int(self._worlds.uav[0, 1])

    @property
    def particles(self) -> np.ndarray:
        return self._worlds.particles[0]

    @property
    def weights(self) -> np.ndarray:
        return self._worlds.weights[0]

    @property
    def occupancy(self) -> np.ndarray:
        return self._worlds.occ[0]

    def uav_state(self) -> UAVState:
        """The state a policy acts on (views of the live arrays)."""
        return UAVState(self.uav_position, self.particles, self.weights, self.occupancy)


class UAVSearchVecEnv(VectorEnv):
    """`num_envs` worlds stepped by one kernel call; same-step autoreset at `episode_ticks`.

    On the step that ends an episode the returned observation is already the next episode's first,
    and `infos["episode"]` holds `r` (episodic reward) and `l` (length), masked by `infos["_episode"]`.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(
        self, num_envs: int, config: UAVSearchConfig | None = None, seed: int | None = None, **kw
    ) -> None:
        if num_envs < 1:
            raise ParamError(f"num_envs must be >= 1, got {num_envs}")
        self.config = make_config(config, **kw)
        self.num_envs = num_envs
        self.single_observation_space, self.single_action_space = _spaces(self.config)
        self.observation_space = gym.vector.utils.batch_space(
            self.single_observation_space, num_envs
        )
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self._worlds = _Worlds(self.config, num_envs)
        self._np_random = np.random.default_rng(seed)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._np_random = np.random.default_rng(seed)
        for i in range(self.num_envs):
            self._worlds.reset_one(i, self._np_random)
        return self._worlds.observe().copy(), {}

    def step(self, actions):
        w = self._worlds
        w.step(_check_actions(actions, self.num_envs), self._np_random)
        rewards = w.rewards.copy()
        truncated = w.ticks >= self.config.episode_ticks
        infos: dict = {}
        if truncated.any():
            done = np.flatnonzero(truncated)
            infos["episode"] = {"r": np.where(truncated, w.returns, 0.0), "l": w.ticks.copy()}
            infos["_episode"] = truncated.copy()
            for i in done:
                w.reset_one(int(i), self._np_random)
        terminated = np.zeros(self.num_envs, dtype=np.bool_)
        return w.observe().copy(), rewards, terminated, truncated, infos


if ENV_ID not in gym.registry:
    gym.register(
        id=ENV_ID,
        entry_point="agents.uav.env:UAVSearchEnv",
        vector_entry_point="agents.uav.env:UAVSearchVecEnv",
        disable_env_checker=False,
    )
