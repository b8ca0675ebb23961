"""The agents' parameters and names that a scenario is checked against, without their kernels.

The scenario schema (deploy/scenario/config.py) takes its [ugv] and [uav] defaults and choices
from here. Nothing here imports numba, so neither does a process that only reads scenarios: the
supervisor of a distributed run, whose processes are started 0.2 s sooner for it (the import of
numba is a fifth of a second of CPU, on a machine whose other core is starting them). The
planner and agent modules export these names too.
"""

from __future__ import annotations

from dataclasses import dataclass

from world.errors import ParamError

MAX_TQ = 63  # the planner's horizon: a cell's ticks seen are a bit mask of a uint64
PLANNERS = ("vpm", "vpm-t", "vpm-o")  # the VPM planners (agents/ugv/agent.py)
BASELINES = (
    "random",
    "stay",
)  # the planner names of RandomWalkUGV and StayUGV (agents/ugv/simple.py)
POLICIES = ("random", "lawnmower", "greedy", "ppo")  # the UAV's (agents/uav/policies.py)


@dataclass(frozen=True)
class PlannerParams:
    """Algorithm 1's parameters. These defaults are the scenario's too ([ugv] in
    deploy/scenario/config.py takes them from here): one source."""

    tp: int = 10
    tq: int = 30
    simulations: int = 10
    rrt_nodes: int = 50
    rrt_edge: float = 4.0
    rate: float = 0.02
    l_max: float = 1.0
    # Beyond the paper: add a greedy rollout to every RRT's candidates (False: the paper's set).
    rollout: bool = True
    prune: bool = (
        True  # skip simulated teammates too far to matter (agents.ugv.planner.reach_limits)
    )

    def __post_init__(self) -> None:
        if not 1 <= self.tp <= self.tq <= MAX_TQ:
            raise ParamError(f"need 1 <= tp <= tq <= {MAX_TQ}, got tp={self.tp}, tq={self.tq}")
        if self.simulations < 1 or self.rrt_nodes < 1 or not self.rrt_edge >= 1:
            raise ParamError("simulations and rrt_nodes must be >= 1 and rrt_edge >= 1")


@dataclass(frozen=True)
class UGVParams:
    planner: str = "vpm"
    particles: int = 10
    speed: int = 1
    gossip: bool = True  # beyond the paper: share plans and relayed positions (docs)
    planner_params: PlannerParams = PlannerParams()

    def __post_init__(self) -> None:
        if self.planner not in PLANNERS:
            raise ParamError(f"planner must be one of {PLANNERS}, got {self.planner!r}")
        if self.speed != 1:
            raise ParamError("the VPM planners move one cell a tick (ugv.speed = 1)")
