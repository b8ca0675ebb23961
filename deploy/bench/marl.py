"""`vpm bench marl`: the UGV team env (deploy/marl.py) on paper-ugv, random moves: steps/s
of the parallel env and of its AEC form, and the time of a reset (a new seed: map, table, world)."""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from deploy.bench import add_set_argument
from deploy.marl import env as aec_env
from deploy.marl import parallel_env
from world.grid import DELTAS


def _parallel_steps_per_s(e, steps: int, rng: np.random.Generator) -> float:
    """Ticks per second, each a step of the whole team; an episode's end resets (counted in)."""
    moves = rng.integers(0, len(DELTAS), size=(steps, len(e.possible_agents)))
    e.reset()
    t0 = time.perf_counter()
    for row in moves:
        if not e.agents:
            e.reset()
        e.step(dict(zip(e.agents, row.tolist(), strict=True)))
    return steps / (time.perf_counter() - t0)


def _aec_steps_per_s(e, steps: int, rng: np.random.Generator) -> float:
    """Ticks per second through the AEC form: one agent's step each call, a tick per team."""
    e.reset(seed=int(rng.integers(2**31)))
    calls = steps * e.num_agents
    moves = rng.integers(0, len(DELTAS), size=calls).tolist()
    t0 = time.perf_counter()
    for move in moves:
        if not e.agents:
            e.reset()
        _, _, terminated, truncated, _ = e.last(observe=False)
        e.step(None if terminated or truncated else move)
    return steps / (time.perf_counter() - t0)


def _reset_ms(e, resets: int, rng: np.random.Generator) -> dict:
    times = []
    for seed in rng.integers(0, 2**31, size=resets).tolist():
        t0 = time.perf_counter()
        e.reset(seed=seed)
        times.append((time.perf_counter() - t0) * 1e3)
    return {"median": round(statistics.median(times), 2), "max": round(max(times), 2)}


def bench_marl(
    steps: int = 5_000, resets: int = 50, seed: int = 0, overrides: list[str] | None = None
) -> dict:
    """The figures, on the default env (paper-ugv without the UAV) with `overrides` after it."""
    rng = np.random.default_rng(seed)
    e = parallel_env(overrides=list(overrides or []))
    t0 = time.perf_counter()
    e.reset(seed=seed)  # the first one loads the compiled kernels
    first_ms = (time.perf_counter() - t0) * 1e3
    sc = e.scenario
    return {
        "scenario": sc.name,
        "overrides": list(overrides or []),
        "ugvs": sc.ugv.count,
        "map": [sc.map.rows, sc.map.cols] if sc.map.file is None else sc.map.file,
        "uav": sc.uav.enabled,
        "episode_ticks": sc.ticks,
        "parallel_steps_per_s": round(_parallel_steps_per_s(e, steps, rng)),
        "aec_steps_per_s": round(_aec_steps_per_s(aec_env(scenario=sc), steps, rng)),
        "reset_ms": _reset_ms(e, resets, rng),
        "first_reset_ms": round(first_ms, 1),
        "steps": steps,
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--steps", type=int, default=5_000, help="team steps (ticks) to time")
    parser.add_argument("--resets", type=int, default=50, help="resets to time, each a new seed")
    parser.add_argument("--seed", type=int, default=0)
    add_set_argument(parser, "uav.enabled=false")
