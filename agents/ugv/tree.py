"""Every RRT candidate's gain in one depth-first walk of the tree, sharing common prefixes.

A candidate is the tree path from the root to a node, then waiting there until tick tq. Walking
the tree depth first, the state "which cells are in view since when, and which ticks each cell
has been seen on so far" is carried from a node to its children and restored on the way back
(an undo log), so a shared prefix is walked once. At each node the candidate's gain is the
running gain of the cells already out of view plus, for the cells in view, what seeing them
until tick tq would add. It equals `objective.path_gain` of the node's path (tested), at about
half the cost.

The walk's state and log are arrays passed one by one to the step kernels, which run once per
unit step of the tree: numba refcounts arrays unpacked from tuples on every call.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from agents.ugv.objective import Horizon, SightArrays, cell_gain, run_bits
from world.sight import step_direction

# These kernels inline objective.cell_gain, whose horizon table is tick-major (prefix[k, c]) since
# 2026-12-18. numba's cache of this file does not see changes there: see docs/design.md, Kernels.


@njit(cache=True, nogil=True)
def _children(parent):
    """Each node's children in CSR form (child_ptr (n + 1,), children); nodes are numbered so
    that a parent comes before its children."""
    n = parent.shape[0]
    counts = np.zeros(n + 1, dtype=np.int64)
    for q in range(1, n):
        counts[parent[q] + 1] += 1
    child_ptr = np.cumsum(counts)
    children = np.empty(max(n - 1, 1), dtype=np.int64)
    fill = child_ptr[:-1].copy()
    for q in range(1, n):
        children[fill[parent[q]]] = q
        fill[parent[q]] += 1
    return child_ptr, children


@njit(cache=True, nogil=True)
def _log(c, top, seen, since, cur, log_cell, log_seen, log_since, log_cur):
    """Save cell `c`'s state on the undo log; returns the new top."""
    log_cell[top] = c
    log_seen[top] = seen[c]
    log_since[top] = since[c]
    for i in range(cur.shape[0]):
        log_cur[top, i] = cur[i, c]
    return top + 1


@njit(cache=True, nogil=True)
def _undo(top, to, seen, since, cur, log_cell, log_seen, log_since, log_cur):
    """Restore the cells logged above `to`, newest first; returns the new top (`to`)."""
    while top > to:
        top -= 1
        c = log_cell[top]
        seen[c] = log_seen[top]
        since[c] = log_since[top]
        for i in range(cur.shape[0]):
            cur[i, c] = log_cur[top, i]
    return top


@njit(cache=True, nogil=True)
def _step(
    a, b, k, free_rc, step_ptr, step_idx, bases, costs, prefix, tq, rate, l_max, sat,
    seen, since, cur, total, top, log_cell, log_seen, log_since, log_cur,
):  # fmt: skip
    """The unit step from cell a (tick k) to cell b (tick k + 1): the cells going out of view
    add their run of ticks to `seen` and their gain to `total`; the cells coming into view start
    a run at tick k + 1. Every cell touched is logged first; returns the new log top."""
    sims = bases.shape[0]
    s = (a * 4 + step_direction(free_rc, a, b)) * 2
    for qq in range(step_ptr[s + 1], step_ptr[s + 2]):  # out of view after tick k
        c = step_idx[qq]
        top = _log(c, top, seen, since, cur, log_cell, log_seen, log_since, log_cur)
        bits = run_bits(since[c], k - 1) if k >= 1 else np.uint64(0)
        since[c] = -1
        if bits != 0:
            seen[c] |= bits
            for i in range(sims):
                g = cell_gain(bases[i, c], seen[c], costs[i, c], c, prefix, tq, rate, l_max, sat)
                total[i] += g - cur[i, c]
                cur[i, c] = g
    for qq in range(step_ptr[s], step_ptr[s + 1]):  # into view at tick k + 1
        c = step_idx[qq]
        top = _log(c, top, seen, since, cur, log_cell, log_seen, log_since, log_cur)
        since[c] = k
    return top


@njit(cache=True, nogil=True)
def _candidate_gain(
    here, vis_ptr, vis_idx, bases, costs, prefix, tq, rate, l_max, sat, seen, since, cur, total
):
    """Mean gain over the simulations of the path walked so far, then waiting at `here` until
    tick tq: the cells in view stay in view to the end."""
    sims = bases.shape[0]
    acc = 0.0
    for i in range(sims):
        acc += total[i]
    for qq in range(vis_ptr[here], vis_ptr[here + 1]):
        c = vis_idx[qq]
        final = seen[c] | run_bits(since[c], tq - 1)
        for i in range(sims):
            g = cell_gain(bases[i, c], final, costs[i, c], c, prefix, tq, rate, l_max, sat)
            acc += g - cur[i, c]
    return acc / sims


@njit(cache=True, nogil=True)
def walk_state(n_free, sims):
    """The walk's per-cell state at the root, before the root's view opens: (since, seen, cur).
    tree_gains_in leaves it so again, so one state serves every walk of a simulation."""
    since = np.full(n_free, -1, dtype=np.int64)  # tick a cell in view came into view, else -1
    seen = np.zeros(n_free, dtype=np.uint64)  # ticks seen so far, by cells now out of view
    cur = np.zeros((sims, n_free))  # each cell's current gain per simulation
    return since, seen, cur


@njit(cache=True, nogil=True)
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
    since, seen, cur = walk_state(bases.shape[1], bases.shape[0])
    return tree_gains_in(nodes, parent, paths, length, sight, bases, costs, h, since, seen, cur)


@njit(cache=True, nogil=True)
def tree_gains_in(nodes, parent, paths, length, sight, bases, costs, h, since, seen, cur):
    """tree_gains in a state from walk_state, left as it was found: the walk touches only the
    cells its paths see, so a map-sized state is not made (about 1.3 MB at 250x250) for each
    simulated teammate."""
    free_rc, vis_ptr, vis_idx = sight.free_rc, sight.vis_ptr, sight.vis_idx
    step_ptr, step_idx = sight.step_ptr, sight.step_idx
    prefix, tq, rate, l_max, sat = h.prefix, h.tq, h.rate, h.l_max, h.sat
    n = nodes.shape[0]
    sims = bases.shape[0]
    root = nodes[0]
    child_ptr, children = _children(parent)

    cap = tq * 2 * sight.max_step + 1  # a path logs two lists a step, for at most tq steps
    total = np.zeros(sims)  # the gain banked by the cells out of view, per simulation
    log_cell = np.empty(cap, dtype=np.int64)
    log_seen = np.empty(cap, dtype=np.uint64)
    log_since = np.empty(cap, dtype=np.int64)
    log_cur = np.empty((cap, sims))
    for q in range(vis_ptr[root], vis_ptr[root + 1]):
        since[vis_idx[q]] = 0
    top = 0
    gains = np.zeros(n)
    # Explicit DFS stack; a node's log top and totals are saved on entering it.
    stack = np.empty(n, dtype=np.int64)
    saved_top = np.zeros(n, dtype=np.int64)
    saved_total = np.zeros((n, sims))
    next_child = np.zeros(n, dtype=np.int64)
    entered = np.zeros(n, dtype=np.bool_)
    depth = 0
    stack[0] = 0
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
                for k in range(length[p] if node > 0 else 0, length[node]):
                    a = paths[node, k - 1] if k > 0 else root
                    top = _step(
                        a, paths[node, k], k, free_rc, step_ptr, step_idx, bases, costs,
                        prefix, tq, rate, l_max, sat, seen, since, cur, total, top,
                        log_cell, log_seen, log_since, log_cur,
                    )  # fmt: skip
                here = paths[node, length[node] - 1] if length[node] > 0 else root
                gains[node] = _candidate_gain(
                    here, vis_ptr, vis_idx, bases, costs, prefix, tq, rate, l_max, sat,
                    seen, since, cur, total,
                )  # fmt: skip
        if next_child[node] < child_ptr[node + 1] - child_ptr[node]:
            depth += 1
            stack[depth] = children[child_ptr[node] + next_child[node]]
            next_child[node] += 1
            continue
        # Leave the node: undo what entering it did.
        top = _undo(top, saved_top[node], seen, since, cur, log_cell, log_seen, log_since, log_cur)
        total[:] = saved_total[node]
        depth -= 1
    for q in range(vis_ptr[root], vis_ptr[root + 1]):  # the state as it was found
        since[vis_idx[q]] = -1
    return gains
