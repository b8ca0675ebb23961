"""PPO: GAE against a hand computation, checkpoints and resume, and a tiny run that learns."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from agents.uav.env import UAVSearchEnv
from agents.uav.policies import PPOPolicy, RandomPolicy
from agents.uav.ppo import NumpyActor, PPOConfig, compute_gae, load_policy, train

TOY = {
    "rows": 20,
    "cols": 20,
    "obstacles": 2,
    "obstacle_side": (2, 4),
    "fov": 6,
    "speed": 2,
    "n_ugvs": 2,
    "particles": 5,
    "heatmap_cell": 4,
    "episode_ticks": 100,
}


def naive_gae(rewards, values, dones, next_value, next_done, gamma, lam):
    """Straight from the definition: A_t = sum_k (gamma lam)^k delta_{t+k}, cut at episode ends."""
    T = len(rewards)
    vals = np.append(values, next_value)
    starts = np.append(dones, next_done)  # starts[t] = obs t began a new episode
    out = np.zeros(T)
    for t in range(T):
        total, factor = 0.0, 1.0
        for k in range(t, T):
            alive = 1.0 - starts[k + 1]
            delta = rewards[k] + gamma * vals[k + 1] * alive - vals[k]
            total += factor * delta
            if not alive:
                break
            factor *= gamma * lam
        out[t] = total
    return out


@pytest.mark.parametrize("gamma,lam", [(0.99, 0.95), (0.9, 1.0), (0.5, 0.0)])
def test_gae_matches_definition(gamma, lam):
    rng = np.random.default_rng(0)
    T, N = 9, 3
    rewards, values = rng.normal(size=(T, N)), rng.normal(size=(T, N))
    dones = (rng.random((T, N)) < 0.25).astype(float)
    next_value, next_done = rng.normal(size=N), np.array([0.0, 1.0, 0.0])
    adv, ret = compute_gae(rewards, values, dones, next_value, next_done, gamma, lam)
    for n in range(N):
        want = naive_gae(
            rewards[:, n], values[:, n], dones[:, n], next_value[n], next_done[n], gamma, lam
        )
        np.testing.assert_allclose(adv[:, n], want)
    np.testing.assert_allclose(ret, adv + values)


def test_gae_with_lambda_one_is_discounted_return_minus_value():
    rewards = np.array([[1.0], [2.0], [3.0]])
    values = np.array([[0.5], [0.25], [0.0]])
    adv, _ = compute_gae(rewards, values, np.zeros((3, 1)), np.array([10.0]), np.zeros(1), 0.5, 1.0)
    returns = [1 + 0.5 * 2 + 0.25 * 3 + 0.125 * 10, 2 + 0.5 * 3 + 0.25 * 10, 3 + 0.5 * 10]
    np.testing.assert_allclose(adv[:, 0], np.array(returns) - values[:, 0])


def small_config(**kw):
    base = dict(num_envs=4, num_steps=32, total_timesteps=4 * 32 * 3, checkpoint_every=1, env=TOY)
    return PPOConfig(**{**base, **kw})


def test_checkpoint_resume_and_policy_file(tmp_path):
    train(small_config(total_timesteps=4 * 32 * 2), tmp_path, progress=False)
    train(small_config(), tmp_path, resume=True, progress=False)
    with (tmp_path / "progress.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["update"]) for r in rows] == [1, 2, 3]
    assert int(rows[-1]["global_step"]) == 4 * 32 * 3
    agent, env_config = load_policy(tmp_path / "policy.pt")
    assert env_config.rows == 20
    obs = UAVSearchEnv(env_config).reset(seed=0)[0]
    assert agent.logits(torch.from_numpy(obs[None])).shape == (1, 4)
    batch = np.random.default_rng(0).random((5, *obs.shape), dtype=np.float32)
    np.testing.assert_allclose(
        NumpyActor(agent)(batch), agent.logits(torch.from_numpy(batch)).numpy(), atol=1e-5
    )
    assert (tmp_path / "policy.pt").stat().st_size < 1_000_000


def test_seeded_training_is_reproducible(tmp_path):
    a = train(small_config(total_timesteps=128), tmp_path / "a", progress=False)
    b = train(small_config(total_timesteps=128), tmp_path / "b", progress=False)
    assert a["global_step"] == b["global_step"]
    wa = torch.load(tmp_path / "a" / "policy.pt", weights_only=True)["model"]
    wb = torch.load(tmp_path / "b" / "policy.pt", weights_only=True)["model"]
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def evaluate(policy, env, seeds):
    totals = []
    for seed in seeds:
        env.reset(seed=seed)
        policy.reset()
        total, truncated = 0.0, False
        while not truncated:
            _, reward, _, truncated, _ = env.step(policy.act(env.uav_state()) - 1)
            total += reward
        totals.append(total)
    return float(np.mean(totals))


def test_tiny_ppo_run_beats_random_on_a_toy_map(tmp_path):
    config = small_config(
        num_envs=16,
        num_steps=64,
        total_timesteps=16 * 64 * 80,  # ~82k samples, about 10 s
        learning_rate=2e-3,
        gamma=0.95,
        ent_coef=0.0,
        checkpoint_every=100,
    )
    train(config, tmp_path, progress=False)
    env = UAVSearchEnv(**TOY)
    seeds = range(100, 110)
    learned = evaluate(PPOPolicy(tmp_path / "policy.pt"), env, seeds)
    rand = evaluate(RandomPolicy(np.random.default_rng(0)), env, seeds)
    # Seeds 1, 4, 5, 8 of this recipe gave -3273, -4068, -4757, -4707 against random's -5415.
    assert learned > 0.95 * rand
