"""From a scenario to the pieces of a run: map, visibility table, world, lockstep, agents.

Both runners (in-process and distributed) and every agent process build what they need here, so
they agree on every seed: the map from [seed, 0], the starts from [seed, 1], UGV i from
[seed, 2, i], the UAV's filter from [seed, 3] and its policy from [seed, 4].
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np

from agents.base import UAV_NAME, Agent, UGVContext, ugv_index, ugv_name
from comms.radio import LogDistance, RadioParams
from deploy.scenario.config import (
    LOG_DISTANCE_MODELS,
    Scenario,
    ScenarioError,
    resolve_path,
)
from deploy.scenario.ground import build_map, start_positions
from deploy.scenario.plugins import is_plugin, load_factory, source_prefix
from world.latency import LatencyParams
from world.lockstep import Lockstep
from world.sight import Sight
from world.sim import World, WorldParams
from world.visibility import VisibilityTable


@dataclass(frozen=True, eq=False)
class Team:
    scenario: Scenario
    occupancy: np.ndarray
    table: VisibilityTable
    ugv_starts: np.ndarray
    uav_start: tuple[int, int] | None
    # Read-only map knowledge that agents in one process may share (every robot knows the map).
    shared: dict = field(default_factory=dict)

    @property
    def ugv_names(self) -> list[str]:
        return [ugv_name(i) for i in range(len(self.ugv_starts))]

    @property
    def names(self) -> list[str]:
        return self.ugv_names + ([UAV_NAME] if self.uav_start is not None else [])


def build_team(sc: Scenario) -> Team:
    occupancy = build_map(sc)
    ugv_starts, uav_start = start_positions(sc, occupancy)
    table = VisibilityTable.build(occupancy, sc.ugv.vis_range)
    return Team(sc, occupancy, table, ugv_starts, uav_start)


def latency_params(sc: Scenario) -> LatencyParams:
    return LatencyParams(sc.latency.l_max, sc.latency.initial_latency, sc.latency.rate)


def world_params(sc: Scenario) -> WorldParams:
    return WorldParams(
        vis_range=sc.ugv.vis_range,
        ugv_speed=sc.ugv.speed,
        uav_speed=sc.uav.speed,
        uav_fov=sc.uav.fov,
        latency=latency_params(sc),
    )


def radio_params(sc: Scenario) -> RadioParams:
    radio = sc.radio
    log_distance = None
    if radio.model in LOG_DISTANCE_MODELS:
        log_distance = LogDistance(
            tx_power_dbm=radio.tx_power_dbm,
            l0_db=radio.l0_db,
            d0_m=radio.d0_m,
            exponent=radio.exponent,
            sigma_db=radio.sigma_db,
            sensitivity_dbm=radio.sensitivity_dbm,
            cell_m=radio_cell_m(sc),
            blocked_exponent=radio.exponent_blocked if radio.model == "log_distance_los" else None,
        )
    return RadioParams(
        line_of_sight=radio.model == "los",
        loss=radio.loss,
        seed=sc.seed,
        max_message_bytes=radio.max_message_bytes,
        log_distance=log_distance,
    )


def radio_cell_m(sc: Scenario) -> float:
    """Metres per cell for the radio's distances: the metric map's, else radio.cell_m (1 m)."""
    if sc.map.cell_m is not None:
        return sc.map.cell_m
    return sc.radio.cell_m if sc.radio.cell_m is not None else 1.0


def team_sight(team: Team) -> Sight:
    """The map's visibility lists (world.sight.Sight), built once per team: the world's latency
    field and every VPM planner walk the same ones, and building them took 0.5-0.7 s at 250x250
    with range 10 (0.13-0.2 s since), once for the world and once for the planners, in every
    process that made both (the zygote, the in-process runner)."""
    if "sight" not in team.shared:
        team.shared["sight"] = Sight(team.table)
    return team.shared["sight"]


def make_lockstep(team: Team) -> Lockstep:
    sc = team.scenario
    world = World(team.table, world_params(sc), team.ugv_starts, team.uav_start, team_sight(team))
    return Lockstep(
        world,
        team.ugv_names,
        sc.ugv.comm_range,
        UAV_NAME if team.uav_start is not None else None,
        sc.uav.comm_range,
        radio_params(sc),
        oracle_positions=sc.ugv.planner == "vpm-t",
    )


def is_plugin_agent(sc: Scenario, name: str) -> bool:
    """Whether `make_agent` builds `name` from a plug-in planner (a user's code)."""
    return ugv_index(name) is not None and is_plugin(sc.ugv.planner)


def make_agent(team: Team, name: str) -> Agent:
    """The agent called `name`, exactly as every runner builds it."""
    sc = team.scenario
    index = ugv_index(name)
    if name == UAV_NAME and team.uav_start is not None:
        return _make_uav(team)
    if index is None or not 0 <= index < len(team.ugv_starts):
        raise ValueError(f"no agent {name!r} in this scenario (agents: {', '.join(team.names)})")
    rng = np.random.default_rng([sc.seed, 2, index])
    planner = sc.ugv.planner
    if is_plugin(planner):
        return _make_plugin(team, name, index, rng)
    if planner == "stay":
        from agents.ugv.simple import StayUGV

        return StayUGV(name)
    if planner == "random":
        from agents.ugv.simple import RandomWalkUGV

        return RandomWalkUGV(name, team.occupancy, sc.ugv.speed, rng)
    from agents.ugv.agent import VPMAgent, ugv_params
    from agents.ugv.planner import PlannerMap

    if "planner_map" not in team.shared:
        team.shared["planner_map"] = PlannerMap(team.table, sc.ugv.rrt_edge, team_sight(team))
    return VPMAgent(
        name,
        index,
        team.table,
        team.ugv_starts,
        ugv_params(sc.ugv, latency_params(sc)),
        rng,
        initial_latency=sc.latency.initial_latency,
        planner_map=team.shared["planner_map"],
    )


def _make_plugin(team: Team, name: str, index: int, rng: np.random.Generator) -> Agent:
    """A plug-in planner's agent, checked for the interface every runner relies on."""
    sc = team.scenario
    where = f"{source_prefix(sc)}ugv.planner: {sc.ugv.planner!r}"
    # Copies: a plug-in that writes into what it is given must not change the world's truth
    # (in-process the world shares the team's arrays; in its own process it would not).
    occupancy = team.occupancy.copy()
    occupancy.flags.writeable = False
    ctx = UGVContext(name, index, occupancy, copy.deepcopy(team.table), team.ugv_starts.copy(), sc)
    factory = load_factory(sc)
    try:
        agent = factory(ctx, rng)
    except Exception as e:  # user code: say whose and what, in one line
        raise ScenarioError(
            f"{where}: building {name} failed: {type(e).__name__}: {e} "
            "(a factory is called as factory(ctx, rng))"
        ) from e
    missing = [a for a in ("step", "telemetry") if not callable(getattr(agent, a, None))]
    if missing or getattr(agent, "name", None) != name:
        what = (
            f"no {' or '.join(missing)}()" if missing else f"name {getattr(agent, 'name', None)!r}"
        )
        raise ScenarioError(
            f"{where} made an agent with {what}; "
            f"it needs name == {name!r}, step(observation) and telemetry()"
        )
    return agent


def _make_uav(team: Team) -> Agent:
    from agents.uav.agent import UAVAgent
    from agents.uav.lpf import LPFConfig
    from agents.uav.policies import make_policy

    sc = team.scenario
    config = LPFConfig(
        particles=sc.uav.particles,
        weight_gain=sc.uav.weight_gain,
        ugv_speed=sc.ugv.speed,
        fov=sc.uav.fov,
        heatmap_cell=sc.uav.heatmap_cell,
    )
    checkpoint = resolve_path(sc, sc.uav.checkpoint) if sc.uav.checkpoint else None
    policy = make_policy(
        sc.uav.policy,
        shape=team.occupancy.shape,
        fov=sc.uav.fov,
        speed=sc.uav.speed,
        heatmap_cell=sc.uav.heatmap_cell,
        rng=np.random.default_rng([sc.seed, 4]),
        checkpoint=checkpoint,
    )
    return UAVAgent(
        UAV_NAME,
        team.occupancy,
        team.ugv_starts,
        policy,
        config,
        np.random.default_rng([sc.seed, 3]),
    )
