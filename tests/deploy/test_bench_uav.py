"""`vpm bench uav` run small: its figures are there, and it says whether each target is met."""

from __future__ import annotations

import pytest


@pytest.mark.timeout(300)  # a fresh install compiles the env's kernels first
def test_bench_uav_smoke():
    from deploy.bench.uav import TARGETS, bench_uav

    figures = bench_uav(single_steps=200, num_envs=2, vector_steps=20, train_updates=1)
    for key in ("env_steps_per_s_single", "env_steps_per_s_vectorised", "ppo_train_samples_per_s"):
        assert figures[key] > 0, key
    assert figures["targets"] == TARGETS
    for name, target in TARGETS.items():  # both are lower bounds
        assert figures["met"][name] is (figures[name] >= target), name
