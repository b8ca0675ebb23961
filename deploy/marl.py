"""The UGV team as a PettingZoo env: each UGV a mover that observes what its process would receive.

`parallel_env(**kwargs)` is the ParallelEnv, `env(**kwargs)` the same as an AEC env (PettingZoo's
`parallel_to_aec`). A run is built exactly as the runners build it (`deploy.scenario.team`:
`build_team`, `make_lockstep`, and `make_agent` for the UAV), and every tick goes through the
world's `Lockstep.advance`, so the radio (`comms.radio.deliver`), the moves and the latency are
the real system's. Agent `ugv-i` acts with one unit move a tick (Discrete(5), the codes of
`world.grid.DELTAS`, 0 = stay) and its command also carries its beacon, as a process's would.

Observation of `ugv-i` at tick t (a Dict; N UGVs on a rows x cols map):

- `position` (2,) int64: its cell;
- `heard` (N,) int8 and `teammates` (N, 2) int64: whose beacon its inbox holds (sent at t - 1,
  so in radio range then) and the cell it reported, -1 where none (its own entry is always empty);
- `latency` (rows, cols) float32: its own latency belief (`agents.ugv.agent.LatencyBelief`),
  grown by `rate` each tick and zeroed where it sees, as VPMAgent keeps it, but without the
  teammates' latency shares; blocked cells 0;
- `occupancy` (rows, cols) int8: the map (1 = blocked), known to every robot;
- with a UAV in the scenario, `uav_heard` (1,) int8 and `uav` (2,) int64: the UAV's beacon, and
  `uav_seen` (N,) int8 and `uav_sightings` (N, 2) int64: the UGVs its relayed `Detections` place.

Reward: minus the world's average latency of the tick, the same for every agent. Truncation after
the scenario's `ticks`; nothing terminates. Seeds: `reset(seed=s)` runs the scenario at seed s
(its map, starts and radio draws, as `vpm run --set seed=s` would) and restarts the env's one
generator from s; a later `reset()` runs the seed that generator draws next. Before any seed the
generator starts from the scenario's own seed. More: docs/marl.md.

It lives in deploy/ because it builds a run from a scenario (deploy.scenario) and reads the
world's truth for the reward, as the runners do; agents/ imports neither.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec

from agents.base import UAV_NAME, Agent, ugv_index
from agents.ugv.agent import LatencyBelief
from comms.messages import Beacon, Command, Detections, Envelope, Observation
from deploy.scenario.config import (
    Scenario,
    ScenarioError,
    load_scenario,
    scenario_label,
    with_changes,
)
from deploy.scenario.team import Team, build_team, make_agent, make_lockstep
from world.grid import DELTAS
from world.lockstep import Lockstep

ENV_NAME = "vpm_ugv_team_v0"
DEFAULT_SCENARIO = "paper-ugv"
# The default is the paper's UGV experiment itself: no UAV (paper-ugv adds one beyond the paper).
DEFAULT_OVERRIDES = ("uav.enabled=false",)
_SEED_BOUND = 2**31  # episode seeds drawn by the generator lie in [0, 2**31)
# observations, rewards, terminations, truncations, infos: each by agent.
StepResult = tuple[
    dict[str, dict], dict[str, float], dict[str, bool], dict[str, bool], dict[str, dict]
]


def team_scenario(
    scenario: str | Path | Scenario | None = None,
    overrides: Sequence[str] | Mapping[str, Any] = (),
) -> Scenario:
    """The env's scenario: a name, a file or a Scenario, with `--set`-style overrides.

    `overrides` are "KEY=VALUE" strings as `load_scenario` takes them (for a name or a file), or a
    mapping of dotted keys to values as `with_changes` takes them (for any). None is `paper-ugv`
    without the UAV, the overrides applied after that.
    """
    if isinstance(overrides, str):
        raise TypeError(f"overrides must be a sequence of KEY=VALUE strings, got {overrides!r}")
    changes: Mapping[str, Any] = {}
    if isinstance(overrides, Mapping):
        changes, overrides = overrides, ()
    if scenario is None:
        sc = load_scenario(DEFAULT_SCENARIO, [*DEFAULT_OVERRIDES, *overrides])
    elif isinstance(scenario, Scenario):
        if overrides:
            raise TypeError(
                "a Scenario takes its overrides as a mapping of dotted keys (as with_changes "
                "does), not as KEY=VALUE strings"
            )
        sc = scenario
    else:
        sc = load_scenario(scenario, overrides)
    sc = with_changes(sc, changes) if changes else sc
    if sc.ugv.count < 1:
        raise ScenarioError(f"{scenario_label(sc)}: ugv.count: the team env needs a UGV, got 0")
    if sc.ugv.speed != 1:
        raise ScenarioError(
            f"{scenario_label(sc)}: ugv.speed: expected 1 (an action is one unit move a tick), "
            f"got {sc.ugv.speed}"
        )
    return sc


class UGVTeamEnv(ParallelEnv):
    """The UGV team of a scenario, each UGV an agent of a PettingZoo ParallelEnv."""

    metadata = {"name": ENV_NAME, "render_modes": ["rgb_array"], "is_parallelizable": True}

    def __init__(
        self,
        *,
        scenario: str | Path | Scenario | None = None,
        overrides: Sequence[str] | Mapping[str, Any] = (),
        render_mode: str | None = None,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.scenario = team_scenario(scenario, overrides)
        self.render_mode = render_mode
        self._team = build_team(self.scenario)  # checks the map and the starts now
        self.possible_agents = self._team.ugv_names
        self.agents: list[str] = []
        self._has_uav = self._team.uav_start is not None
        self._action_space = spaces.Discrete(len(DELTAS))
        space = self._observation_space(self._team.occupancy.shape)
        self._observation_spaces = dict.fromkeys(self.possible_agents, space)
        self._rng = np.random.default_rng(self.scenario.seed)
        self._next_seed = self.scenario.seed
        self._lockstep: Lockstep | None = None
        self._uav: Agent | None = None
        self._beliefs: list[LatencyBelief] = []
        self._occupancy = np.zeros((0, 0), np.int8)

    def _observation_space(self, shape: tuple[int, int]) -> spaces.Dict:
        n, (rows, cols) = len(self.possible_agents), shape
        cell = np.array([rows - 1, cols - 1], dtype=np.int64)

        def cells(count: int | None) -> spaces.Box:
            """Cells reported by others: (row, col), or -1 for none."""
            out = (2,) if count is None else (count, 2)
            return spaces.Box(-1, np.broadcast_to(cell, out), out, np.int64)

        parts = {
            "position": spaces.Box(0, cell, (2,), np.int64),
            "heard": spaces.MultiBinary(n),
            "teammates": cells(n),
            "latency": spaces.Box(0.0, self.scenario.latency.l_max, shape, np.float32),
            "occupancy": spaces.MultiBinary(shape),
        }
        if self._has_uav:
            parts |= {
                "uav_heard": spaces.MultiBinary(1),
                "uav": cells(None),
                "uav_seen": spaces.MultiBinary(n),
                "uav_sightings": cells(n),
            }
        return spaces.Dict(parts)

    def observation_space(self, agent: str) -> spaces.Dict:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Discrete:
        if agent not in self._observation_spaces:
            raise KeyError(agent)
        return self._action_space

    @property
    def episode_seed(self) -> int:
        """The scenario seed of this episode (`vpm run --set seed=...` runs the same world)."""
        return self._team.scenario.seed

    @property
    def lockstep(self) -> Lockstep:
        """The episode's lockstep (its `world` is the truth); for tests and tools, not policies."""
        if self._lockstep is None:
            raise RuntimeError("no episode yet: call reset()")
        return self._lockstep

    # --- the episode ---------------------------------------------------------------------------

    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, dict], dict[str, dict]]:
        """A new episode: the scenario at `seed`, or at the generator's next seed (module
        docstring). `options` are taken for the API's sake and unused."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
            self._next_seed = seed
        episode = self.scenario
        if self._next_seed != episode.seed:
            episode = with_changes(episode, {"seed": self._next_seed})
        self._next_seed = int(self._rng.integers(_SEED_BOUND))
        if episode.seed != self._team.scenario.seed:
            self._team = build_team(episode)
        self._start(self._team)
        self.agents = self.possible_agents[:]
        observations = {name: self._sense(name) for name in self.agents}
        return observations, {name: {} for name in self.agents}

    def _start(self, team: Team) -> None:
        self._lockstep = make_lockstep(team)
        self._uav = make_agent(team, UAV_NAME) if self._has_uav else None
        n_free = len(team.table.free_lin)
        lat = team.scenario.latency
        self._beliefs = [
            LatencyBelief(n_free, lat.initial_latency, lat.l_max, lat.rate)
            for _ in self.possible_agents
        ]
        self._occupancy = team.occupancy.astype(np.int8)
        self._occupancy.flags.writeable = False

    def step(self, actions: Mapping[str, Any]) -> StepResult:
        if not self.agents:
            raise RuntimeError("the episode is over (or never began): call reset()")
        if set(actions) != set(self.agents):
            raise ValueError(
                f"expected one action for each of {self.agents}, got {sorted(actions)}"
            )
        lockstep = self._lockstep
        t = lockstep.tick
        commands: dict[str, Command] = {}
        for name in self.agents:
            beacon = Envelope(name, t, Beacon(lockstep.position(name)))
            commands[name] = Command(name, t, (self._move(name, actions[name]),), (beacon,))
        if self._uav is not None:
            commands[UAV_NAME] = self._uav.step(lockstep.observation(UAV_NAME))
        report = lockstep.advance(commands)
        observations = {name: self._sense(name) for name in self.agents}
        reward = -float(report.avg_latency)
        over = report.tick >= self.scenario.ticks
        agents, self.agents = self.agents, ([] if over else self.agents)
        return (
            observations,
            dict.fromkeys(agents, reward),
            dict.fromkeys(agents, False),
            dict.fromkeys(agents, over),
            {name: {} for name in agents},
        )

    def _move(self, agent: str, action: Any) -> int:
        if not self._action_space.contains(action):
            raise ValueError(
                f"{agent}: expected a move in 0..{len(DELTAS) - 1} (world.grid.DELTAS), "
                f"got {action!r}"
            )
        return int(action)

    # --- what an agent observes ------------------------------------------------------------------

    def _sense(self, name: str) -> dict[str, np.ndarray]:
        """`name`'s observation of this tick, after updating its latency belief with what it sees
        (so call it once per agent and tick, from reset and step only)."""
        obs = self._lockstep.observation(name)
        belief = self._beliefs[ugv_index(name)]
        if obs.tick > 0:
            belief.grow()
        table, sight = self._team.table, self._lockstep.world.latency.sight
        (r, c), cols = obs.position, table.shape[1]
        me = table.free_index[r * cols + c]  # the world's position: a free cell
        belief.observe(sight.vis_idx[sight.vis_ptr[me] : sight.vis_ptr[me + 1]], obs.tick)
        latency = np.zeros(table.occupancy.size, np.float32)
        latency[table.free_lin] = belief.values
        return {
            "position": np.array(obs.position, dtype=np.int64),
            **self._inbox(obs),
            "latency": latency.reshape(table.shape),
            "occupancy": self._occupancy,
        }

    def _inbox(self, obs: Observation) -> dict[str, np.ndarray]:
        """The inbox as fixed-shape arrays: beacons heard, and the UAV's relayed sightings."""
        n = len(self.possible_agents)
        heard, teammates = np.zeros(n, np.int8), np.full((n, 2), -1, np.int64)
        uav_heard, uav = np.zeros(1, np.int8), np.full(2, -1, np.int64)
        seen, sightings = np.zeros(n, np.int8), np.full((n, 2), -1, np.int64)
        for envelope in obs.inbox:
            body, sender = envelope.body, ugv_index(envelope.sender)
            if isinstance(body, Beacon) and sender is not None and 0 <= sender < n:
                heard[sender], teammates[sender] = 1, body.position
            elif isinstance(body, Beacon) and envelope.sender == UAV_NAME:
                uav_heard[0], uav[:] = 1, body.position
            elif isinstance(body, Detections):
                for who, r, c in body.ugvs:
                    if 0 <= who < n:
                        seen[who], sightings[who] = 1, (r, c)
        arrays = {"heard": heard, "teammates": teammates}
        if self._has_uav:
            arrays |= {"uav_heard": uav_heard, "uav": uav, "uav_seen": seen}
            arrays["uav_sightings"] = sightings
        return arrays

    # --- rendering -------------------------------------------------------------------------------

    def render(self) -> np.ndarray | None:
        """rgb_array: one pixel a cell, the true latency green (0) to black (l_max), obstacles
        red, UGVs blue (the recording's colours); None without a render mode."""
        if self.render_mode is None:
            return None
        from deploy.output.recorder import UGV_COLOUR, latency_image

        world = self.lockstep.world
        q = np.round(world.latency.values / world.params.latency.l_max * 255).astype(np.uint8)
        img = latency_image(q, world.occupancy)
        img[world.ugv_positions[:, 0], world.ugv_positions[:, 1]] = UGV_COLOUR
        return img

    def close(self) -> None:
        """Nothing to release: the env holds no processes, files or sessions."""


def parallel_env(**kwargs: Any) -> UGVTeamEnv:
    """The team env (`UGVTeamEnv`): `scenario`, `overrides`, `render_mode`; nothing else."""
    return UGVTeamEnv(**kwargs)


def env(**kwargs: Any) -> AECEnv:
    """The team env as an AEC env: the agents act in turn, the world ticks once all have."""
    return parallel_to_aec(parallel_env(**kwargs))
