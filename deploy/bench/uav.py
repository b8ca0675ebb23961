"""`vpm bench uav`: UAV env steps per second (single and vectorised) and PPO training samples/s."""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from deploy.bench import met

# Both are lower bounds: steps and samples a second.
TARGETS = {"env_steps_per_s_vectorised": 20_000, "ppo_train_samples_per_s": 2_000}


def _single_env_steps_per_s(steps: int, seed: int) -> float:
    from agents.uav.env import UAVSearchEnv

    env = UAVSearchEnv()
    env.reset(seed=seed)
    env.step(0)  # compile outside the clock
    actions = np.random.default_rng(seed).integers(0, 4, size=steps)
    t0 = time.perf_counter()
    for a in actions:
        if env.step(int(a))[3]:
            env.reset()
    return steps / (time.perf_counter() - t0)


def _vector_env_steps_per_s(num_envs: int, steps: int, seed: int) -> float:
    from agents.uav.env import UAVSearchVecEnv

    venv = UAVSearchVecEnv(num_envs, seed=seed)
    venv.reset()
    actions = np.random.default_rng(seed).integers(0, 4, size=(steps, num_envs))
    venv.step(actions[0])
    t0 = time.perf_counter()
    for a in actions:
        venv.step(a)
    return steps * num_envs / (time.perf_counter() - t0)


def _train_samples_per_s(updates: int, seed: int) -> tuple[float, dict]:
    from agents.uav.ppo import PPOConfig, train

    config = PPOConfig(seed=seed)
    with tempfile.TemporaryDirectory() as tmp:
        warm = PPOConfig(seed=seed, total_timesteps=config.batch_size)
        train(warm, Path(tmp) / "warm", progress=False)  # compiles the kernels
        config = PPOConfig(seed=seed, total_timesteps=config.batch_size * updates)
        t0 = time.perf_counter()
        train(config, Path(tmp) / "run", progress=False)
        elapsed = time.perf_counter() - t0
    settings = {
        "num_envs": config.num_envs,
        "num_steps": config.num_steps,
        "update_epochs": config.update_epochs,
        "hidden": config.hidden,
    }
    return config.batch_size * updates / elapsed, settings


def bench_uav(
    single_steps: int = 20_000,
    num_envs: int = 64,
    vector_steps: int = 1_000,
    train_updates: int = 10,
    seed: int = 0,
    threads: int = 1,
) -> dict:
    """Figures for the paper's UAV setup on this machine (one thread unless told otherwise)."""
    import torch

    torch.set_num_threads(threads)
    samples, settings = _train_samples_per_s(train_updates, seed)
    out = {
        "env_steps_per_s_single": round(_single_env_steps_per_s(single_steps, seed)),
        "env_steps_per_s_vectorised": round(_vector_env_steps_per_s(num_envs, vector_steps, seed)),
        "vectorised_num_envs": num_envs,
        "ppo_train_samples_per_s": round(samples),
        "ppo_settings": settings,
        "torch_threads": threads,
        "targets": TARGETS,
    }
    out["met"] = met(out, TARGETS, floors=tuple(TARGETS))
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--single-steps", type=int, default=20_000)
    parser.add_argument("--num-envs", type=int, default=64)
    parser.add_argument("--vector-steps", type=int, default=1_000)
    parser.add_argument("--train-updates", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)


def main(args: argparse.Namespace) -> int:
    print(
        json.dumps(
            bench_uav(
                args.single_steps,
                args.num_envs,
                args.vector_steps,
                args.train_updates,
                args.seed,
                args.threads,
            ),
            indent=2,
        )
    )
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    add_arguments(parser)
    raise SystemExit(main(parser.parse_args()))
