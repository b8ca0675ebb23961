"""RRT edges are exactly collision-free; candidate paths are 4-connected walks over free cells."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.ugv.planner import PlannerMap, PlannerParams, grow_rrt
from agents.ugv.rrt import build_rrt, edge_walk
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
    nodes, parent = build_rrt(root, samples, 30, edge, pm.free_rc, pm.free_index_grid,
                              pm.edge_masks, pm.offset_k, pm.reach)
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
