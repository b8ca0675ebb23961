"""Every RRT candidate's gain in one depth-first walk of the tree, sharing common prefixes.

A candidate is the tree path from the root to a node, then waiting there until tick tq. Walking
the tree depth first, the state "which cells are in view since when, and which ticks each cell
has been seen on so far" is carried from a node to its children and restored on the way back
(an undo log), so a shared prefix is walked once. At each node the candidate's gain is the
running gain of the cells already out of view plus, for the cells in view, what seeing them
until tick tq would add. It equals `objective.path_gain` of the node's path (tested), at about
half the cost.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from agents.ugv.objective import Horizon, SightArrays, cell_gain, run_bits
from world.sight import step_direction


@njit(cache=True)
def _log(c, top, seen, since, cur, log_cell, log_seen, log_since, log_cur):
    """Save cell `c`'s state on the undo log; returns the new top."""
    log_cell[top] = c
    log_seen[top] = seen[c]
    log_since[top] = since[c]
    for i in range(cur.shape[0]):
        log_cur[top, i] = cur[i, c]
    return top + 1


@njit(cache=True)
def tree_gains(
    nodes: np.ndarray,
    parent: np.ndarray,
    paths: np.ndarray,
    length: np.ndarray,
    sight: SightArrays,
    bases: np.ndarray,
    costs: np.ndarray,
    h: Horizon,
) -> np.ndarray:
    """Mean over the S rows of `bases` (each with its base_costs row in `costs`) of every node's
    candidate gain (n,)."""
    free_rc, vis_ptr, vis_idx = sight.free_rc, sight.vis_ptr, sight.vis_idx
    step_ptr, step_idx, max_step = sight.step_ptr, sight.step_idx, sight.max_step
    prefix, tq, rate, l_max, sat = h.prefix, h.tq, h.rate, h.l_max, h.sat
    n = nodes.shape[0]
    sims, n_free = bases.shape
    root = nodes[0]
    # Children in CSR form; nodes are numbered so that a parent comes before its children.
    counts = np.zeros(n + 1, dtype=np.int64)
    for q in range(1, n):
        counts[parent[q] + 1] += 1
    child_ptr = np.cumsum(counts)
    children = np.empty(max(n - 1, 1), dtype=np.int64)
    fill = child_ptr[:-1].copy()
    for q in range(1, n):
        children[fill[parent[q]]] = q
        fill[parent[q]] += 1

    since = np.full(n_free, -1, dtype=np.int64)
    seen = np.zeros(n_free, dtype=np.uint64)  # ticks seen so far, by cells now out of view
    cur = np.zeros((sims, n_free))  # each cell's current gain per simulation
    total = np.zeros(sims)
    cap = tq * 2 * max_step + 1
    log_cell = np.empty(cap, dtype=np.int64)
    log_seen = np.empty(cap, dtype=np.uint64)
    log_since = np.empty(cap, dtype=np.int64)
    log_cur = np.empty((cap, sims))
    top = 0
    gains = np.zeros(n)

    for q in range(vis_ptr[root], vis_ptr[root + 1]):
        since[vis_idx[q]] = 0
    # Explicit DFS stack: (node, log top and totals at entry) ; visit flag via `entered`.
    stack = np.empty(n, dtype=np.int64)
    saved_top = np.zeros(n, dtype=np.int64)
    saved_total = np.zeros((n, sims))
    next_child = np.zeros(n, dtype=np.int64)
    depth = 0
    stack[0] = 0
    entered = np.zeros(n, dtype=np.bool_)
    while depth >= 0:
        node = stack[depth]
        if not entered[node]:
            entered[node] = True
            saved_top[node] = top
            saved_total[node] = total
            p = parent[node]
            if node > 0 and length[p] >= tq:
                gains[node] = gains[p]  # the same path as its parent's
            else:
                start = length[p] if node > 0 else 0
                for k in range(start, length[node]):
                    a = paths[node, k - 1] if k > 0 else root
                    b = paths[node, k]
                    d = step_direction(free_rc, a, b)
                    s = (a * 4 + d) * 2
                    for qq in range(step_ptr[s + 1], step_ptr[s + 2]):  # out of view after k
                        c = step_idx[qq]
                        top = _log(c, top, seen, since, cur, log_cell, log_seen, log_since, log_cur)
                        bits = run_bits(since[c], k - 1) if k >= 1 else np.uint64(0)
                        since[c] = -1
                        if bits != 0:
                            seen[c] |= bits
                            for i in range(sims):
                                g = cell_gain(
                                    bases[i, c],
                                    seen[c],
                                    costs[i, c],
                                    c,
                                    prefix,
                                    tq,
                                    rate,
                                    l_max,
                                    sat,
                                )
                                total[i] += g - cur[i, c]
                                cur[i, c] = g
                    for qq in range(step_ptr[s], step_ptr[s + 1]):  # into view at tick k + 1
                        c = step_idx[qq]
                        top = _log(c, top, seen, since, cur, log_cell, log_seen, log_since, log_cur)
                        since[c] = k
                # This node's candidate: the cells in view stay in view until tick tq.
                here = paths[node, length[node] - 1] if length[node] > 0 else root
                acc = 0.0
                for i in range(sims):
                    acc += total[i]
                for qq in range(vis_ptr[here], vis_ptr[here + 1]):
                    c = vis_idx[qq]
                    final = seen[c] | run_bits(since[c], tq - 1)
                    for i in range(sims):
                        g = cell_gain(
                            bases[i, c], final, costs[i, c], c, prefix, tq, rate, l_max, sat
                        )
                        acc += g - cur[i, c]
                gains[node] = acc / sims
        if next_child[node] < child_ptr[node + 1] - child_ptr[node]:
            child = children[child_ptr[node] + next_child[node]]
            next_child[node] += 1
            depth += 1
            stack[depth] = child
            continue
        # Leave the node: undo what entering it did.
        while top > saved_top[node]:
            top -= 1
            c = log_cell[top]
            seen[c] = log_seen[top]
            since[c] = log_since[top]
            for i in range(sims):
                cur[i, c] = log_cur[top, i]
        total[:] = saved_total[node]
        depth -= 1
    for q in range(vis_ptr[root], vis_ptr[root + 1]):
        since[vis_idx[q]] = -1
    return gains
