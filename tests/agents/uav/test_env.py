"""The UAV search env: Gymnasium's checker, exact reproduction, the vector form, the reward."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from agents.uav.env import ENV_ID, UAVSearchConfig, UAVSearchEnv, UAVSearchVecEnv
from agents.uav.observation import egocentric_observation
from agents.uav.policies import make_policy
from world.fov import in_fov
from world.grid import free_cells

SMALL = {"rows": 30, "cols": 30, "obstacles": 3, "fov": 10, "speed": 3, "heatmap_cell": 5}


def rollout(env, seed, steps=60):
    obs, _ = env.reset(seed=seed)
    trace = [obs]
    rewards = []
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        obs, reward, _, _, _ = env.step(int(rng.integers(4)))
        trace.append(obs)
        rewards.append(reward)
    return np.array(trace), np.array(rewards)


def test_env_checker_passes():
    env = gym.make(ENV_ID, **SMALL, episode_ticks=50)
    check_env(env.unwrapped, skip_render_check=True)
    check_env(UAVSearchEnv(), skip_render_check=True)


def test_reset_with_seed_reproduces_exactly():
    a, b = UAVSearchEnv(**SMALL), UAVSearchEnv(**SMALL)
    oa, ra = rollout(a, 11)
    ob, rb = rollout(b, 11)
    np.testing.assert_array_equal(oa, ob)
    np.testing.assert_array_equal(ra, rb)
    oc, _ = rollout(a, 11)  # the same env, reset again
    np.testing.assert_array_equal(oa, oc)
    od, _ = rollout(a, 12)
    assert not np.array_equal(oa, od)


def test_reward_is_minus_sum_of_weights_and_episode_truncates():
    # The weights kept here by Algorithm 2's rule (W <- 0 if seen, else W + D), from the UGVs that
    # truly lie in the FOV square, not read back from the env's own arrays.
    env = UAVSearchEnv(**SMALL, weight_gain=2.5, episode_ticks=25)
    env.reset(seed=3)
    weights = np.zeros(env.config.n_ugvs)
    seen_some = unseen_some = False
    for t in range(25):
        _, reward, terminated, truncated, info = env.step(t % 4)
        seen = in_fov(env._worlds.ugv[0], env.uav_position, env.config.fov)
        np.testing.assert_array_equal(info["detected"], seen)
        weights = np.where(seen, 0.0, weights + 2.5)
        assert reward == -weights.sum()
        seen_some, unseen_some = seen_some or seen.any(), unseen_some or not seen.all()
        assert not terminated
        assert truncated == (t == 24)
        assert info["tick"] == t + 1
    assert seen_some and unseen_some  # both branches of the rule were exercised


def test_detection_resets_weight_and_collapses_particles():
    env = UAVSearchEnv(**{**SMALL, "fov": 61})  # the FOV covers the whole map: every UGV is seen
    env.reset(seed=0)
    env.step(0)
    assert np.all(env.weights == 0)
    true = env._worlds.ugv[0]
    assert np.all(env.particles == true[:, None, :])


def test_uav_state_never_holds_true_positions_and_particles_leave_fov():
    # Two worlds alike in everything but where the unseen UGVs truly are: until one is seen, what
    # the UAV has (its state, its observation, its policy's move) must be the same in both.
    small_fov = {**SMALL, "fov": 6}
    a, b = UAVSearchEnv(**small_fov), UAVSearchEnv(**small_fov)
    a.reset(seed=5)
    b.reset(seed=5)
    assert not a._worlds.detected[0].any()
    free = free_cells(b.occupancy)
    away = free[np.abs(free - b.uav_position).max(axis=1) >= 12]  # far out of view
    moved = away[np.linspace(0, len(away) - 1, b.config.n_ugvs).astype(int)]
    assert not (moved == a._worlds.ugv[0]).all(axis=1).any()
    b._worlds.ugv[0] = moved
    policy = make_policy("greedy", a.occupancy.shape, np.random.default_rng(0), fov=6, speed=3,
                         heatmap_cell=5, checkpoint=None)  # fmt: skip
    ticks = 0
    for t in range(30):
        oa, *_, ia = a.step(t % 2)  # north and south in turn: a small beat, few sightings
        ob, *_, ib = b.step(t % 2)
        if ia["detected"].any() or ib["detected"].any():
            break
        ticks += 1
        sa, sb = a.uav_state(), b.uav_state()
        assert sa.position == sb.position
        np.testing.assert_array_equal(sa.particles, sb.particles)
        np.testing.assert_array_equal(sa.weights, sb.weights)
        np.testing.assert_array_equal(oa, ob)
        assert policy.act(sa) == policy.act(sb)
        for r in range(a.config.n_ugvs):  # negative information: no particle stays in view
            assert not in_fov(sa.particles[r], sa.position, a.config.fov).any()
    assert ticks >= 5
    assert not np.array_equal(a._worlds.ugv[0], b._worlds.ugv[0])  # the truths did differ


def test_observation_encodes_heatmap_and_map_extent():
    cfg = UAVSearchConfig(**SMALL)
    particles = np.array([[[12, 12]] * 10, [[29, 0]] * 10])
    obs = egocentric_observation(particles, np.array([4.0, 0.0]), (12, 12), (30, 30), cfg)
    side = cfg.ego_side()
    assert obs.shape == (2, side, side)
    c = side // 2
    assert obs[0, c, c] == pytest.approx(np.log1p(4.0 * 10 / 10))
    assert obs[0].sum() == pytest.approx(obs[0, c, c])  # the zero-weight UGV adds nothing
    assert obs[1, c, c] == 1.0 and obs[1, 0, 0] == 0.0


def test_vector_env_matches_its_spaces_and_autoresets():
    venv = UAVSearchVecEnv(4, UAVSearchConfig(**SMALL, episode_ticks=10), seed=0)
    obs, _ = venv.reset()
    assert venv.observation_space.contains(obs)
    total = np.zeros(4)
    for _ in range(10):
        obs, reward, terminated, truncated, infos = venv.step(np.arange(4) % 4)
        total += reward
        assert obs.shape == (4, *venv.single_observation_space.shape)
    assert truncated.all() and not terminated.any()
    np.testing.assert_allclose(infos["episode"]["r"], total)
    assert np.all(venv._worlds.ticks == 0)  # already reset for the next episode


def test_vector_env_is_seeded():
    runs = []
    for _ in range(2):
        venv = UAVSearchVecEnv(3, UAVSearchConfig(**SMALL), seed=42)
        venv.reset()
        runs.append([venv.step(np.array([0, 1, 2]))[1] for _ in range(20)])
    np.testing.assert_array_equal(*runs)


def test_make_vec_and_unknown_options():
    venv = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="vector_entry_point", **SMALL)
    assert venv.num_envs == 2
    with pytest.raises(TypeError, match="unknown"):
        UAVSearchEnv(colour="red")
    with pytest.raises(ValueError, match="actions"):
        UAVSearchEnv(**SMALL).step(4)
