"""RRT edges are exactly collision-free; candidate paths are 4-connected walks over free cells."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.ugv.planner import PlannerMap, PlannerParams, grow_rrt
from agents.ugv.rrt import (
    build_rrt,
    edge_walk,
    greedy_chain,
    greedy_chain_in,
    rrt_tree_paths,
    with_chain,
)
from world.maps import random_map
from world.visibility import VisibilityTable, reference_visible_mask


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), edge=st.sampled_from([1.5, 3.0, 4.0, 6.5]))
def test_rrt_edges_clear_and_paths_walk_free_cells(seed, edge):
    rng = np.random.default_rng(seed)
    occ = random_map(25, 25, 5, (2, 6), rng)
    pm = PlannerMap(VisibilityTable.build(occ, 3), edge)
    params = PlannerParams(tp=5, tq=20, rrt_nodes=30, rrt_edge=edge)
    root = int(rng.integers(pm.n_free))
    samples = rng.integers(0, pm.n_free, 600)
    nodes, parent = build_rrt(
        root,
        samples,
        30,
        edge,
        pm.free_rc,
        pm.free_index_grid,
        pm.edge_masks,
        pm.offset_k,
        pm.reach,
    )
    assert nodes[0] == root and parent[0] == -1 and len(set(nodes.tolist())) == len(nodes)
    for q in range(1, len(nodes)):
        a, b = pm.free_rc[nodes[parent[q]]], pm.free_rc[nodes[q]]
        assert np.hypot(*(a - b)) <= edge + 1e-9
        assert reference_visible_mask(occ, tuple(a), edge)[tuple(b)]  # the exact segment test
    paths = grow_rrt(pm, root, params, np.random.default_rng(seed))
    assert (paths[0] == root).all()  # candidate 0 is staying put
    for path in paths:
        cells = pm.free_rc[np.concatenate([[root], path])]
        assert (np.abs(np.diff(cells, axis=0)).sum(axis=1) <= 1).all()
        assert not occ[cells[:, 0], cells[:, 1]].any()


def test_edge_walk_steps_through_corners_row_first():
    out = np.zeros((10, 2), dtype=np.int64)
    n = edge_walk(0, 0, 2, 2, out)
    assert out[:n].tolist() == [[1, 0], [1, 1], [2, 1], [2, 2]]
    n = edge_walk(3, 3, 3, 0, out)
    assert out[:n].tolist() == [[3, 2], [3, 1], [3, 0]]


def _reference_chain(table, free_rc, grid_index, root, steps, l0, rate, l_max):
    """greedy_chain by hand, from the visibility table's own masks (not the planner's lists)."""
    rows, cols = grid_index.shape
    seen_at = {}

    def view(cell, k):
        total = 0.0
        for r, c in zip(*np.nonzero(table.mask(tuple(free_rc[cell]))), strict=True):
            i = grid_index[r, c]
            v = l0[i] + rate * k if i not in seen_at else rate * (k - seen_at[i])
            total += min(v, l_max)
        return total

    def see(cell, k):
        for r, c in zip(*np.nonzero(table.mask(tuple(free_rc[cell]))), strict=True):
            seen_at[grid_index[r, c]] = k

    see(root, 0)
    here, chain = root, []
    for k in range(1, steps + 1):
        options = [here]
        r, c = free_rc[here]
        for dr, dc in ((-1, 0), (1, 0), (0, 1), (0, -1)):
            if 0 <= r + dr < rows and 0 <= c + dc < cols and grid_index[r + dr, c + dc] >= 0:
                options.append(grid_index[r + dr, c + dc])
        values = [view(o, k) for o in options]
        best = options[int(np.argmax(values))]  # the first of equals: standing still
        if best == here:
            break
        here = best
        chain.append(here)
        see(here, k)
    return chain


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31), steps=st.integers(1, 30), rate=st.sampled_from([0.02, 0.1]))
def test_greedy_chain_matches_its_definition(seed, steps, rate):
    rng = np.random.default_rng(seed)
    occ = random_map(20, 20, 4, (2, 6), rng)
    table = VisibilityTable.build(occ, 3.5)
    pm = PlannerMap(table, 4.0)
    l0 = np.round(rng.random(pm.n_free), 2)  # ties happen, and must go the same way
    root = int(rng.integers(pm.n_free))
    vis_ptr, vis_idx = pm.lists.vis_ptr, pm.lists.vis_idx
    chain = greedy_chain(root, steps, l0, rate, 1.0, pm.free_rc, pm.free_index_grid,
                         vis_ptr, vis_idx)  # fmt: skip
    expected = _reference_chain(table, pm.free_rc, pm.free_index_grid, root, steps, l0, rate, 1.0)
    assert chain.tolist() == expected
    # With its scratch reused: the same chain, and the scratch left as it was found.
    seen_at = np.full(pm.n_free, -1, dtype=np.int64)
    again = greedy_chain_in(root, steps, l0, rate, 1.0, pm.free_rc, pm.free_index_grid,
                            vis_ptr, vis_idx, seen_at)  # fmt: skip
    assert again.tolist() == expected and (seen_at == -1).all()
    cells = pm.free_rc[np.concatenate([[root], chain])]
    assert (np.abs(np.diff(cells, axis=0)).sum(axis=1) == 1).all()  # unit moves, never a stay
    nodes, parent = build_rrt(root, rng.integers(0, pm.n_free, 400), 20, 4.0, pm.free_rc,
                              pm.free_index_grid, pm.edge_masks, pm.offset_k, pm.reach)  # fmt: skip
    more_nodes, more_parent = with_chain(nodes, parent, chain)
    assert (more_nodes[: len(nodes)] == nodes).all() and (more_parent[: len(nodes)] == parent).all()
    assert (more_parent < np.arange(len(more_nodes))).all()  # parents come before children
    paths, length = rrt_tree_paths(more_nodes, more_parent, steps, pm.free_rc, pm.free_index_grid)
    if len(chain):
        assert paths[-1, : len(chain)].tolist() == chain.tolist()  # the rollout is a candidate
        assert length[-1] == len(chain)
