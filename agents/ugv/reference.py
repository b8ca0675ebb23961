"""A straightforward Python/numpy planning round: the speed baseline for `vpm bench planner`.

The same Algorithm 1 round as agents.ugv.planner, written the way one would first write it: RRTs
in Python, and every candidate path scored by simulating the whole latency map tick by tick.
"""

from __future__ import annotations

import numpy as np

from agents.ugv.planner import PlannerMap, PlannerParams
from world.visibility import reference_visible_mask


def _rrt(pm: PlannerMap, root: int, params: PlannerParams, rng: np.random.Generator):
    nodes, parent = [root], [-1]
    occ = pm.table.occupancy
    for _ in range(20 * params.rrt_nodes):
        if len(nodes) == params.rrt_nodes:
            break
        s = pm.free_rc[rng.integers(pm.n_free)]
        d = [float(np.hypot(*(pm.free_rc[n] - s))) for n in nodes]
        q = int(np.argmin(d))
        near = pm.free_rc[nodes[q]]
        if d[q] == 0:
            continue
        target = (
            s
            if d[q] <= params.rrt_edge
            else np.floor(near + (s - near) * params.rrt_edge / d[q] + 0.5).astype(int)
        )
        t = pm.row(tuple(target)) if not occ[tuple(target)] else -1
        if (
            t < 0
            or t in nodes
            or not reference_visible_mask(occ, tuple(near), params.rrt_edge)[tuple(target)]
        ):
            continue
        nodes.append(t)
        parent.append(q)
    paths = []
    for q in range(len(nodes)):
        chain = []
        while q > 0:
            chain.append(q)
            q = parent[q]
        cells, here = [], tuple(pm.free_rc[root])
        for node in reversed(chain):
            goal = tuple(pm.free_rc[nodes[node]])
            cells += [pm.row(c) for c in _walk(here, goal)]
            here = goal
        cells = (cells + [cells[-1] if cells else root] * params.tq)[: params.tq]
        paths.append(np.array(cells))
    return paths


def _walk(a: tuple[int, int], b: tuple[int, int]) -> list[tuple[int, int]]:
    """Cells crossed between two cell centres, stepping by the boundary crossed first."""
    (r, c), (dr, dc) = a, (b[0] - a[0], b[1] - a[1])
    ar, ac, i, j, out = abs(dr), abs(dc), 0, 0, []
    while i < ar or j < ac:
        if j >= ac or (i < ar and (2 * i + 1) * ac <= (2 * j + 1) * ar):
            r, i = r + (1 if dr > 0 else -1), i + 1
        else:
            c, j = c + (1 if dc > 0 else -1), j + 1
        out.append((r, c))
    return out


def _objective(pm, masks_by_cell, paths, l0, params) -> float:
    lat = l0.copy()
    total = 0.0
    for k in range(params.tq):
        seen = np.zeros(pm.n_free, dtype=bool)
        for path in paths:
            seen |= masks_by_cell[path[k]]
        lat = np.where(seen, 0.0, np.minimum(lat + params.rate, params.l_max))
        total += lat.sum()
    return total


def reference_round(
    pm: PlannerMap,
    me: int,
    belief: np.ndarray,
    l0: np.ndarray,
    params: PlannerParams,
    rng: np.random.Generator,
    masks_by_cell,
) -> np.ndarray:
    """One planning round; returns the chosen path (tq,) of table rows."""
    n = len(belief)
    sims = []
    for _ in range(params.simulations):
        x = belief[np.arange(n), rng.integers(0, belief.shape[1], n)]
        given: list[np.ndarray] = []
        chosen = {}
        for j in rng.permutation(n):
            cands = _rrt(pm, int(x[j]), params, rng)
            costs = [_objective(pm, masks_by_cell, given + [p], l0, params) for p in cands]
            chosen[j] = cands[int(np.argmin(costs))]
            given.append(chosen[j])
        sims.append([chosen[j] for j in range(n) if j != me])
    cands = _rrt(pm, int(belief[me, 0]), params, rng)
    scores = [
        np.mean([_objective(pm, masks_by_cell, team + [p], l0, params) for team in sims])
        for p in cands
    ]
    return cands[int(np.argmin(scores))]


def masks_by_cell(pm: PlannerMap) -> np.ndarray:
    """(n_free, n_free) bool: which free cells each free cell sees."""
    out = np.zeros((pm.n_free, pm.n_free), dtype=bool)
    for i in range(pm.n_free):
        out[i, pm.sight.vis_idx[pm.sight.vis_ptr[i] : pm.sight.vis_ptr[i + 1]]] = True
    return out
