"""`vpm bench visibility`: the exact-visibility table and the per-tick latency update."""

from __future__ import annotations

import numpy as np
from numba import njit

from deploy.bench import met
from deploy.bench.timing import best_of, per_call
from world.latency import LatencyField, LatencyParams, _tick, step_latency
from world.maps import random_free_cells, random_map
from world.visibility import VisibilityTable, disk_offsets

TARGETS = {"table_build_s": 0.2, "tick_us": 5, "speedup_vs_numpy": 100, "table_mb_500x500_r15": 100}
FLOORS = ("speedup_vs_numpy",)  # targets that are lower bounds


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
    build_s = best_of(lambda: VisibilityTable.build(occ, radius), 5)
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
    tick_s = best_of(episode, 5) / (len(lins) - 1)
    loop_s = best_of(lambda: _compiled_episode(table, params, sight, walks, lins), 5)
    loop_s /= len(lins) - 1
    field = LatencyField(table, params, sight)
    field.observe(walks[0])
    checked = iter(walks[1:])
    tick_checked_s = per_call(lambda: field.tick(next(checked)), 300, repeats=1)

    latency = np.where(occ, 0.0, params.initial)
    steps = iter(walks[1:])

    def numpy_tick() -> None:
        nonlocal latency
        visible = np.zeros_like(occ)
        for p in next(steps):
            visible |= numpy_visible_mask(occ, tuple(p), radius)
        latency = step_latency(latency, visible, occ, params)

    numpy_tick_s = per_call(numpy_tick, 20, repeats=3)

    big = random_map(500, 500, 1000, (4, 11), rng)
    big_build_s = best_of(lambda: VisibilityTable.build(big, radius), 1)
    big_mb = VisibilityTable.build(big, radius).nbytes / 2**20
    out = {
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
        "targets": TARGETS,
        "reference_cpp_ieranik_vpm": {"table_build_s": 0.38, "tick_us": 220},
    }
    out["met"] = met(out, TARGETS, FLOORS)
    return out
