"""`vpm bench planner`: Algorithm 1's planning round, per candidate path and per episode."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from deploy.bench import met
from deploy.bench.timing import best_of
from world.maps import random_map
from world.visibility import VisibilityTable

TARGETS = {
    "episode_s": 5.0,
    "episode_s_goal": 1.0,
    "round_speedup_vs_reference": 200,
    "us_per_path_50x50_r5": round(8 / 3, 2),
    "us_per_path_120x120_r15": round(25 / 3, 2),
}
FLOORS = ("round_speedup_vs_reference",)  # targets that are lower bounds
JUDGED = {"episode_s_goal": "episode_s"}  # the goal is the same figure as its target, lower


def _paper_planner(size: int, obstacles: int, radius: float, ugvs: int, seed: int = 0):
    from agents.ugv.planner import PlannerMap, PlannerParams

    rng = np.random.default_rng(seed)
    occ = random_map(size, size, obstacles, (4, 11), rng)
    pm = PlannerMap(VisibilityTable.build(occ, radius), 4.0)
    belief = np.repeat(rng.integers(0, pm.n_free, (ugvs, 1)), 10, axis=1)
    belief[1:] = rng.integers(0, pm.n_free, (ugvs - 1, 10))
    return pm, PlannerParams(tp=10, tq=30, rollout=False), belief, rng  # the paper's planner


def _us_per_path(pm, params, rng, repeats: int = 20) -> tuple[float, float]:
    """Microseconds per candidate path evaluated, over RRTs' candidates, against the visits of
    four teammates already given paths (as in the greedy assignment): the planner's tree walk,
    and each path scored on its own (objective.path_gain)."""
    from agents.ugv.objective import Horizon, add_path, base_costs, path_gain
    from agents.ugv.planner import grow_tree
    from agents.ugv.tree import tree_gains

    l0 = rng.random(pm.n_free)
    h = Horizon.build(l0, params.tq, params.rate, params.l_max)
    s = pm.lists
    # The visibility lists one by one, as the per-path kernels take them.
    lists = (s.free_rc, s.vis_ptr, s.vis_idx, s.step_ptr, s.step_idx)
    base = np.zeros(pm.n_free, dtype=np.uint64)
    scratch = pm.sight.scratch()
    costs = base_costs(base, h)
    for _ in range(4):
        team = grow_tree(pm, int(rng.integers(pm.n_free)), params, rng)[2]
        add_path(team[-1], *lists, base, costs, *h, *scratch)
    trees = [grow_tree(pm, int(rng.integers(pm.n_free)), params, rng) for _ in range(repeats)]
    n = sum(len(t[0]) for t in trees)

    def walk_trees() -> None:
        for nodes, parent, paths, length in trees:
            tree_gains(nodes, parent, paths, length, s, base[None], costs[None], h)

    def each_path() -> None:
        for _, _, paths, _ in trees:
            for path in paths:
                path_gain(path, *lists, base, costs, *h, *scratch)

    walk_trees()
    each_path()
    return best_of(walk_trees, 5) / n * 1e6, best_of(each_path, 5) / n * 1e6


def _path_figures(size: str, figures: tuple[float, float]) -> dict:
    tree, single = figures
    return {
        f"us_per_path_{size}": round(tree, 2),
        f"us_per_path_scored_alone_{size}": round(single, 2),
    }


def bench_planner(reference: bool = True) -> dict:
    from agents.ugv.planner import plan_round
    from deploy.runtime.local import run_inprocess
    from deploy.scenario.config import load_scenario, with_changes

    pm, params, belief, rng = _paper_planner(50, 10, 5, 5)
    l0 = rng.random(pm.n_free)
    rolled = dataclasses.replace(params, rollout=True)
    for p in (params, rolled):
        plan_round(pm, 0, belief, l0, p, rng)  # compile / load the cache
    round_s = best_of(lambda: plan_round(pm, 0, belief, l0, params, rng), 10)
    out = {
        "benchmark": "planner",
        "setup": "paper: 50x50, 10 obstacles, radius 5, 5 UGVs, tq=30, 10 simulations, "
        "RRT 50 nodes, 10 particles; round and per-path figures with the paper's candidate set "
        "(as the reference has it), episodes as shipped (greedy rollout on) and without it",
        "round_ms": round(round_s * 1e3, 2),
        "round_ms_with_rollout": round(
            best_of(lambda: plan_round(pm, 0, belief, l0, rolled, rng), 10) * 1e3, 2
        ),
        **_path_figures("50x50_r5", _us_per_path(pm, params, rng)),
    }
    if reference:
        from agents.ugv.reference import masks_by_cell, reference_round

        masks = masks_by_cell(pm)
        ref_s = best_of(lambda: reference_round(pm, 0, belief, l0, params, rng, masks), 1)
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
    out["targets"] = TARGETS
    out["met"] = met(out, TARGETS, FLOORS, JUDGED)
    out["reference_cpp_ieranik_vpm_us_per_path"] = {"50x50_r5": 8, "120x120_r15": 25}
    return out
