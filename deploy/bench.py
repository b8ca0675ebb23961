"""`vpm bench NAME`: benchmark figures printed as JSON (never asserted: figures, not flaky tests)."""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from collections.abc import Callable

import numpy as np
from numba import njit

from world.latency import LatencyField, LatencyParams, _tick, step_latency
from world.maps import random_free_cells, random_map
from world.visibility import VisibilityTable, disk_offsets


def _best_of(fn: Callable[[], object], repeats: int) -> float:
    """Best wall time of `repeats` calls, in seconds (the least disturbed by other load)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _per_call(fn: Callable[[], object], calls: int, repeats: int = 5) -> float:
    """Best-of-`repeats` mean time of one call over `calls` calls, in seconds."""

    def batch() -> None:
        for _ in range(calls):
            fn()

    return _best_of(batch, repeats) / calls


def numpy_visible_mask(occupancy: np.ndarray, origin, radius: float, step: float = 0.05):
    """A straightforward baseline: sample points every `step` cells along each ray.

    Approximate (it can miss corner touches), which is why the project does not use it; it is here
    only as the speed baseline a researcher would write first.
    """
    offsets = disk_offsets(radius)
    r0, c0 = origin
    targets = offsets + np.array([r0, c0])
    inside = (
        (targets[:, 0] >= 0)
        & (targets[:, 0] < occupancy.shape[0])
        & (targets[:, 1] >= 0)
        & (targets[:, 1] < occupancy.shape[1])
    )
    targets, offsets = targets[inside], offsets[inside]
    n = int(np.ceil(radius / step)) + 1
    t = np.linspace(0.0, 1.0, n)
    ys = r0 + 0.5 + offsets[:, 0:1] * t
    xs = c0 + 0.5 + offsets[:, 1:2] * t
    hit = occupancy[ys.astype(np.int64), xs.astype(np.int64)].any(axis=1)
    out = np.zeros_like(occupancy)
    clear = targets[~hit]
    out[clear[:, 0], clear[:, 1]] = True
    return out


def _random_walks(occ: np.ndarray, n: int, ticks: int, rng: np.random.Generator) -> np.ndarray:
    from world.grid import apply_move

    pos = [tuple(p) for p in random_free_cells(occ, n, rng)]
    out = []
    for _ in range(ticks):
        out.append(np.array(pos))
        pos = [apply_move(occ, p, int(m)) for p, m in zip(pos, rng.integers(0, 5, n), strict=True)]
    return np.array(out)


@njit(cache=True)
def _tick_loop(
    lins,
    positions,
    free_index,
    life,
    free_rc,
    vis_ptr,
    vis_idx,
    step_ptr,
    step_idx,
    viewers,
    seen,
    cnt,
    totals,
    grown,
    initial_grown,
) -> float:
    total = 0.0
    for t in range(1, lins.shape[0]):
        total += _tick(
            t,
            positions,
            lins[t],
            free_index,
            life,
            free_rc,
            vis_ptr,
            vis_idx,
            step_ptr,
            step_idx,
            viewers,
            seen,
            cnt,
            totals,
            grown,
            initial_grown,
        )
    return total


def _compiled_episode(table, params, sight, walks, lins) -> None:
    field = LatencyField(table, params, sight)
    field.observe(walks[0])
    field.cnt = np.zeros(len(lins) + 1, dtype=np.int64)
    _tick_loop(
        np.array(lins),
        field.positions,
        table.free_index,
        field.life,
        sight.free_rc,
        sight.vis_ptr,
        sight.vis_idx,
        sight.step_ptr,
        sight.step_idx,
        field.viewers,
        field.seen,
        field.cnt,
        field.totals,
        field.grown,
        field.initial_grown,
    )


def bench_visibility(
    size: int = 120, obstacles: int = 60, radius: float = 15, ugvs: int = 10, seed: int = 0
) -> dict:
    rng = np.random.default_rng(seed)
    occ = random_map(size, size, obstacles, (4, 11), rng)
    VisibilityTable.build(occ, radius)  # compile (or load the numba cache) outside the timing
    build_s = _best_of(lambda: VisibilityTable.build(occ, radius), 5)
    table = VisibilityTable.build(occ, radius)
    params = LatencyParams()
    walks = _random_walks(occ, ugvs, 2000, rng)  # (ticks, ugvs, 2): every UGV moves or waits
    lins = [table.linear(p) for p in walks]

    sight = LatencyField(table, params).sight  # the per-map lists, built once

    def episode() -> None:
        field = LatencyField(table, params, sight)
        field.observe(walks[0])
        for lin in lins[1:]:
            field.tick_linear(lin)
            field.average()

    episode()
    tick_s = _best_of(episode, 5) / (len(lins) - 1)
    loop_s = _best_of(lambda: _compiled_episode(table, params, sight, walks, lins), 5)
    loop_s /= len(lins) - 1
    field = LatencyField(table, params, sight)
    field.observe(walks[0])
    checked = iter(walks[1:])
    tick_checked_s = _per_call(lambda: field.tick(next(checked)), 300, repeats=1)

    latency = np.where(occ, 0.0, params.initial)
    steps = iter(walks[1:])

    def numpy_tick() -> None:
        nonlocal latency
        visible = np.zeros_like(occ)
        for p in next(steps):
            visible |= numpy_visible_mask(occ, tuple(p), radius)
        latency = step_latency(latency, visible, occ, params)

    numpy_tick_s = _per_call(numpy_tick, 20, repeats=3)

    big = random_map(500, 500, 1000, (4, 11), rng)
    big_build_s = _best_of(lambda: VisibilityTable.build(big, radius), 1)
    big_mb = VisibilityTable.build(big, radius).nbytes / 2**20
    return {
        "benchmark": "visibility",
        "map": f"{size}x{size}, {obstacles} obstacles, radius {radius}, {ugvs} UGVs",
        "free_cells": int((~occ).sum()),
        "disk_offsets": int(len(table.offsets)),
        "table_build_s": round(build_s, 4),
        # A tick with the UGVs random-walking, including the average latency: through the Python
        # API (one numba dispatch a tick), and from a compiled loop (the kernel alone).
        "tick_us": round(tick_s * 1e6, 2),
        "tick_compiled_loop_us": round(loop_s * 1e6, 2),
        "tick_with_input_checks_us": round(tick_checked_s * 1e6, 2),
        "numpy_tick_us": round(numpy_tick_s * 1e6, 1),
        "speedup_vs_numpy": round(numpy_tick_s / tick_s, 1),
        "table_mb_500x500_r15": round(big_mb, 2),
        "table_build_s_500x500_r15": round(big_build_s, 3),
        "targets": {
            "table_build_s": 0.2,
            "tick_us": 5,
            "speedup_vs_numpy": 100,
            "table_mb_500x500_r15": 100,
        },
        "reference_cpp_ieranik_vpm": {"table_build_s": 0.38, "tick_us": 220},
    }


BENCHMARKS: dict[str, Callable[..., dict]] = {"visibility": bench_visibility}


def main(name: str, args=None) -> int:
    if name not in BENCHMARKS:
        print(
            f"vpm: error: unknown benchmark {name!r} (known: {', '.join(BENCHMARKS)})",
            file=sys.stderr,
        )
        return 2
    if args:
        print(
            f"vpm: error: benchmark {name!r} takes no arguments, got {' '.join(args)}",
            file=sys.stderr,
        )
        return 2
    print(json.dumps(BENCHMARKS[name](), indent=2))
    return 0


def _paper_planner(size: int, obstacles: int, radius: float, ugvs: int, seed: int = 0):
    from agents.ugv.planner import PlannerMap, PlannerParams

    rng = np.random.default_rng(seed)
    occ = random_map(size, size, obstacles, (4, 11), rng)
    pm = PlannerMap(VisibilityTable.build(occ, radius), 4.0)
    belief = np.repeat(rng.integers(0, pm.n_free, (ugvs, 1)), 10, axis=1)
    belief[1:] = rng.integers(0, pm.n_free, (ugvs - 1, 10))
    return pm, PlannerParams(tp=10, tq=30), belief, rng


def _us_per_path(pm, params, rng, repeats: int = 20) -> tuple[float, float]:
    """Microseconds per candidate path evaluated, over RRTs' candidates, against the visits of
    four teammates already given paths (as in the greedy assignment): the planner's tree walk,
    and each path scored on its own (objective.path_gain)."""
    from agents.ugv.objective import add_path, base_costs, horizon_tables, path_gain, saturation
    from agents.ugv.planner import grow_tree
    from agents.ugv.tree import tree_gains

    l0 = rng.random(pm.n_free)
    prefix = horizon_tables(l0, params.tq, params.rate, params.l_max)
    horizon = (prefix, params.tq, params.rate, params.l_max, saturation(params.rate, params.l_max))
    base = np.zeros(pm.n_free, dtype=np.uint64)
    scratch = pm.sight.scratch()
    costs = base_costs(base, *horizon)
    for _ in range(4):
        team = grow_tree(pm, int(rng.integers(pm.n_free)), params, rng)[2]
        add_path(team[-1], *pm.sight.arrays, base, costs, *horizon, *scratch)
    trees = [grow_tree(pm, int(rng.integers(pm.n_free)), params, rng) for _ in range(repeats)]
    n = sum(len(t[0]) for t in trees)

    def walk_trees() -> None:
        for nodes, parent, paths, length in trees:
            tree_gains(
                nodes,
                parent,
                paths,
                length,
                params.tq,
                *pm.sight.arrays,
                base[None],
                costs[None],
                prefix,
                *horizon[2:],
                pm.sight.max_step,
            )

    def each_path() -> None:
        for _, _, paths, _ in trees:
            for path in paths:
                path_gain(path, *pm.sight.arrays, base, costs, *horizon, *scratch)

    walk_trees()
    each_path()
    return _best_of(walk_trees, 5) / n * 1e6, _best_of(each_path, 5) / n * 1e6


def _path_figures(size: str, figures: tuple[float, float]) -> dict:
    tree, single = figures
    return {
        f"us_per_path_{size}": round(tree, 2),
        f"us_per_path_scored_alone_{size}": round(single, 2),
    }


def bench_planner(reference: bool = True) -> dict:
    from agents.ugv.planner import plan_round
    from deploy.config import load_scenario, with_changes
    from deploy.local import run_inprocess

    pm, params, belief, rng = _paper_planner(50, 10, 5, 5)
    l0 = rng.random(pm.n_free)
    rolled = dataclasses.replace(params, rollout=True)
    for p in (params, rolled):
        plan_round(pm, 0, belief, l0, p, rng)  # compile / load the cache
    round_s = _best_of(lambda: plan_round(pm, 0, belief, l0, params, rng), 10)
    out = {
        "benchmark": "planner",
        "setup": "paper: 50x50, 10 obstacles, radius 5, 5 UGVs, tq=30, 10 simulations, "
        "RRT 50 nodes, 10 particles; round and per-path figures with the paper's candidate set "
        "(as the reference has it), episodes as shipped (greedy rollout on) and without it",
        "round_ms": round(round_s * 1e3, 2),
        "round_ms_with_rollout": round(
            _best_of(lambda: plan_round(pm, 0, belief, l0, rolled, rng), 10) * 1e3, 2
        ),
        **_path_figures("50x50_r5", _us_per_path(pm, params, rng)),
    }
    if reference:
        from agents.ugv.reference import masks_by_cell, reference_round

        masks = masks_by_cell(pm)
        ref_s = _best_of(lambda: reference_round(pm, 0, belief, l0, params, rng, masks), 1)
        out["reference_round_s"] = round(ref_s, 2)
        out["round_speedup_vs_reference"] = round(ref_s / round_s, 1)
    sc = load_scenario("paper-ugv", ['ugv.planner="vpm"', "uav.enabled=false"])
    run_inprocess(
        load_scenario("paper-ugv", ["uav.enabled=false", "ticks=20"]), None, False, record=False
    )
    episode = run_inprocess(sc, None, progress=False, record=False)
    out["episode_s"] = episode["wall_s"]
    out["episode_avg_latency"] = round(episode["avg_latency"], 4)
    plain = run_inprocess(with_changes(sc, {"ugv.rollout": False}), None, False, record=False)
    out["episode_s_paper_candidates"] = plain["wall_s"]
    out["episode_avg_latency_paper_candidates"] = round(plain["avg_latency"], 4)
    pm2, params2, _, rng2 = _paper_planner(120, 60, 15, 10)
    out.update(_path_figures("120x120_r15", _us_per_path(pm2, params2, rng2)))
    fig2 = load_scenario("paper-fig2", ["ticks=60"])
    t0 = time.perf_counter()
    run_inprocess(fig2, None, progress=False, record=False)
    out["fig2_ticks_per_s"] = round(60 / (time.perf_counter() - t0), 1)
    out["targets"] = {
        "episode_s": 5.0,
        "episode_s_goal": 1.0,
        "round_speedup_vs_reference": 200,
        "us_per_path_50x50_r5": round(8 / 3, 2),
        "us_per_path_120x120_r15": round(25 / 3, 2),
    }
    out["reference_cpp_ieranik_vpm_us_per_path"] = {"50x50_r5": 8, "120x120_r15": 25}
    return out


def bench_uav() -> dict:
    from deploy.bench_uav import bench_uav as run

    return run()


def bench_transport() -> dict:
    from deploy.bench_transport import bench_transport as run

    return run()


BENCHMARKS["planner"] = bench_planner
BENCHMARKS["uav"] = bench_uav
BENCHMARKS["transport"] = bench_transport
