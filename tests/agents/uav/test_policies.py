"""UAV policies: moves in 1..4 from the UAV's own state, the lawnmower's sweep, greedy's choice."""

from __future__ import annotations

import numpy as np
import pytest

from agents.uav.env import UAVSearchEnv
from agents.uav.observation import UAVState
from agents.uav.policies import (
    DEFAULT_CHECKPOINT,
    GreedyPolicy,
    LawnmowerPolicy,
    heatmap,
    make_policy,
)
from world.errors import ParamError
from world.fov import uav_step
from world.grid import EAST, NORTH, SOUTH, WEST

SMALL = {"rows": 30, "cols": 30, "obstacles": 3, "fov": 10, "speed": 3, "heatmap_cell": 5}


def state_with_mass(cells, weight, position=(50, 50), shape=(100, 100)):
    particles = np.array([[c] * 10 for c in cells], dtype=np.int64)
    return UAVState(position, particles, np.full(len(cells), weight), np.zeros(shape, bool))


def episode_reward(name, seed, ticks=300, **cfg):
    env = UAVSearchEnv(**{**SMALL, **cfg})
    env.reset(seed=seed)
    c = env.config
    policy = make_policy(
        name, env.occupancy.shape, np.random.default_rng(seed), c.fov, c.speed, c.heatmap_cell
    )
    total = 0.0
    for _ in range(ticks):
        move = policy.act(env.uav_state())
        assert move in (NORTH, SOUTH, EAST, WEST)
        total += env.step(move - 1)[1]
    return total


@pytest.mark.parametrize("name", ["random", "lawnmower", "greedy"])
def test_policies_return_moves_and_are_seeded(name):
    assert episode_reward(name, 3, ticks=50) == episode_reward(name, 3, ticks=50)


def test_lawnmower_covers_the_map_with_passes_one_fov_apart():
    shape, fov, speed = (100, 100), 30, 6
    policy = LawnmowerPolicy(shape, fov, speed)
    cols = sorted({c for _, c in policy.waypoints})
    assert cols[0] == 15 and cols[-1] == 85
    assert all(b - a <= fov for a, b in zip(cols, cols[1:], strict=False))
    seen = np.zeros(shape, bool)
    pos = (3, 97)
    for _ in range(300):
        pos = uav_step(
            pos, policy.act(UAVState(pos, np.zeros((0, 1, 2)), np.zeros(0), seen)), speed, shape
        )
        r0, c0 = max(pos[0] - 15, 0), max(pos[1] - 15, 0)
        seen[r0 : pos[0] + 15, c0 : pos[1] + 15] = True
    assert seen.all()


def test_greedy_heads_for_the_heaviest_direction():
    greedy = GreedyPolicy(30, 10, np.random.default_rng(0))
    assert greedy.act(state_with_mass([(5, 50)], 3.0)) == NORTH
    greedy.reset()
    assert greedy.act(state_with_mass([(95, 52)], 3.0)) == SOUTH
    greedy.reset()
    assert greedy.act(state_with_mass([(48, 90)], 1.0)) == EAST
    greedy.reset()
    gains = greedy.explore(state_with_mass([(48, 90), (50, 5)], 1.0))
    assert gains[2] == gains[3] == 10.0 and gains[0] == gains[1] == 0.0


def test_greedy_keeps_heading_unless_another_direction_is_much_heavier():
    greedy = GreedyPolicy(30, 10, np.random.default_rng(0), switch_margin=0.5)
    assert greedy.act(state_with_mass([(5, 50)], 2.0)) == NORTH
    assert greedy.act(state_with_mass([(5, 50), (95, 50)], 2.0)) == NORTH  # a tie: keep going
    s = UAVState(
        (50, 50),
        np.array([[[5, 50]] * 10, [[95, 50]] * 10]),
        np.array([1.0, 2.0]),
        np.zeros((100, 100), bool),
    )
    assert greedy.act(s) == SOUTH  # twice the mass behind: turn


def test_heatmap_marks_uav_cell():
    s = state_with_mass([(5, 5)], 2.0, position=(99, 0))
    h = heatmap(s, 10)
    assert h[9, 0] == -100 and h[0, 0] == 20.0


def test_informed_policies_beat_random():
    seeds = range(3)
    rewards = {n: np.mean([episode_reward(n, s) for s in seeds]) for n in ("random", "greedy")}
    assert rewards["greedy"] > rewards["random"]


@pytest.mark.skipif(not DEFAULT_CHECKPOINT.is_file(), reason="no shipped PPO policy")
def test_shipped_ppo_policy_acts_on_other_map_sizes():
    policy = make_policy("ppo", (100, 100), np.random.default_rng(0))
    for shape in ((100, 100), (40, 60)):
        s = state_with_mass([(5, 5)], 4.0, position=(20, 20), shape=shape)
        assert policy.act(s) in (NORTH, SOUTH, EAST, WEST)


def test_unknown_policy():
    with pytest.raises(ParamError, match="unknown UAV policy"):
        make_policy("teleport", (10, 10), np.random.default_rng(0))
