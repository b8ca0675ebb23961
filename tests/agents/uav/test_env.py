"""The UAV search env: Gymnasium's checker, exact reproduction, the vector form, the reward."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from agents.uav.env import ENV_ID, UAVSearchConfig, UAVSearchEnv, UAVSearchVecEnv
from agents.uav.observation import egocentric_observation
from world.fov import in_fov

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
    env = UAVSearchEnv(**SMALL, episode_ticks=25)
    env.reset(seed=3)
    for t in range(25):
        _, reward, terminated, truncated, info = env.step(t % 4)
        assert reward == -env.weights.sum()
        assert not terminated
        assert truncated == (t == 24)
        assert info["tick"] == t + 1


def test_detection_resets_weight_and_collapses_particles():
    env = UAVSearchEnv(**{**SMALL, "fov": 61})  # the FOV covers the whole map: every UGV is seen
    env.reset(seed=0)
    env.step(0)
    assert np.all(env.weights == 0)
    true = env._worlds.ugv[0]
    assert np.all(env.particles == true[:, None, :])


def test_uav_state_never_holds_true_positions_and_particles_leave_fov():
    env = UAVSearchEnv(**SMALL)
    env.reset(seed=5)
    for t in range(30):
        env.step(t % 4)
        state = env.uav_state()
        assert set(vars(state)) == {"position", "particles", "weights", "occupancy"}
        for r in np.flatnonzero(~env._worlds.detected[0]):
            assert not in_fov(state.particles[r], state.position, env.config.fov).any()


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
