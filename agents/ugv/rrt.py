"""RRTs on the grid (paper Sec. IV-C.1) and their root-to-node paths as 4-connected unit moves.

Samples are drawn uniformly from the free cells (pre-drawn by the caller's generator, so the
kernel holds no random state). Each sample is joined to the nearest node; if it is farther than
the maximum edge length, the new node is the cell at that length along the way (rounded to the
nearest cell). An edge is kept only if the closed segment between the two cell centres touches no
blocked square — the exact visibility test, read from a visibility table built at the edge length —
so the 4-connected walk along it (the cells it crosses) is entirely free.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from agents.ugv.objective import TICK


@njit(cache=True, nogil=True)
def _edge_ok(
    a: int, b: int, free_rc: np.ndarray, edge_masks: np.ndarray, offset_k: np.ndarray, reach: int
) -> bool:
    dr = free_rc[b, 0] - free_rc[a, 0]
    dc = free_rc[b, 1] - free_rc[a, 1]
    if abs(dr) > reach or abs(dc) > reach:
        return False
    k = offset_k[dr + reach, dc + reach]
    if k < 0:
        return False
    return (edge_masks[a, k // 64] >> np.uint64(k % 64)) & np.uint64(1) == np.uint64(1)


@njit(cache=True, nogil=True)
def build_rrt(
    root: int,
    samples: np.ndarray,
    n_nodes: int,
    edge: float,
    free_rc: np.ndarray,
    free_index_grid: np.ndarray,
    edge_masks: np.ndarray,
    offset_k: np.ndarray,
    reach: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Nodes (table rows) and parents (-1 for the root) of an RRT grown from `root`."""
    nodes = np.full(n_nodes, -1, dtype=np.int64)
    parent = np.full(n_nodes, -1, dtype=np.int64)
    nodes[0] = root
    count = 1
    rows, cols = free_index_grid.shape
    for s in samples:
        if count == n_nodes:
            break
        sr, sc = free_rc[s, 0], free_rc[s, 1]
        best, best_d2 = 0, 1 << 62
        for q in range(count):
            d2 = (free_rc[nodes[q], 0] - sr) ** 2 + (free_rc[nodes[q], 1] - sc) ** 2
            if d2 < best_d2:
                best, best_d2 = q, d2
        if best_d2 == 0:
            continue
        near = nodes[best]
        target = s
        if best_d2 > edge * edge:
            scale = edge / np.sqrt(best_d2)
            r = int(np.floor(free_rc[near, 0] + (sr - free_rc[near, 0]) * scale + 0.5))
            c = int(np.floor(free_rc[near, 1] + (sc - free_rc[near, 1]) * scale + 0.5))
            if not (0 <= r < rows and 0 <= c < cols) or free_index_grid[r, c] < 0:
                continue
            target = free_index_grid[r, c]
            if target == near:
                continue
        duplicate = False
        for q in range(count):
            if nodes[q] == target:
                duplicate = True
                break
        if duplicate or not _edge_ok(near, target, free_rc, edge_masks, offset_k, reach):
            continue
        nodes[count] = target
        parent[count] = best
        count += 1
    return nodes[:count], parent[:count]


@njit(cache=True, nogil=True)
def edge_walk(r0: int, c0: int, r1: int, c1: int, out: np.ndarray) -> int:
    """The cells a 4-connected walk visits crossing the segment between two cell centres.

    Steps in row or column by which cell boundary the segment crosses first; at an exact corner
    crossing it steps the row first (both cells at the corner touch the segment, so both are free
    whenever the segment is clear). Writes (row, col) of each cell after the start into `out`.
    """
    dr, dc = r1 - r0, c1 - c0
    sr = 1 if dr > 0 else -1
    sc = 1 if dc > 0 else -1
    ar, ac = abs(dr), abs(dc)
    i = j = 0
    r, c = r0, c0
    n = 0
    while i < ar or j < ac:
        # Next row crossing at t = (2i + 1) / (2 ar), next column crossing at (2j + 1) / (2 ac).
        if j >= ac or (i < ar and (2 * i + 1) * ac <= (2 * j + 1) * ar):
            r += sr
            i += 1
        else:
            c += sc
            j += 1
        out[n, 0] = r
        out[n, 1] = c
        n += 1
    return n


@njit(cache=True, nogil=True)
def rrt_tree_paths(nodes, parent, tq, free_rc, free_index_grid):
    """(n, tq) paths of every node (as objective paths: the cell at ticks 1..tq) and each node's
    length in unit steps, capped at tq; row 0 is the root (staying put)."""
    n = nodes.shape[0]
    paths = np.empty((n, tq), dtype=np.int64)
    length = np.zeros(n, dtype=np.int64)
    paths[0, :] = nodes[0]
    walk = np.empty((free_index_grid.shape[0] + free_index_grid.shape[1] + 2, 2), dtype=np.int64)
    for q in range(1, n):
        p = parent[q]
        k = length[p]
        paths[q, :k] = paths[p, :k]
        if k < tq:
            a, b = nodes[p], nodes[q]
            steps = edge_walk(free_rc[a, 0], free_rc[a, 1], free_rc[b, 0], free_rc[b, 1], walk)
            for s in range(steps):
                if k == tq:
                    break
                paths[q, k] = free_index_grid[walk[s, 0], walk[s, 1]]
                k += 1
        length[q] = k
        paths[q, k:] = paths[q, k - 1] if k > 0 else nodes[0]
    return paths, length


def distinct_candidates(parent: np.ndarray, length: np.ndarray, tq: int) -> np.ndarray:
    """Which nodes add a candidate of their own: a node whose parent is already tq steps from
    the root has its parent's path exactly (about three nodes in four at tq = 10)."""
    keep = np.ones(len(parent), dtype=bool)
    keep[1:] = length[parent[1:]] < tq
    return keep


@njit(cache=True, nogil=True)
def _view_value(cell, k, l0, seen_at, rate, l_max, vis_ptr, vis_idx) -> float:
    """Believed latency in view of `cell` at tick k of a rollout, given what it saw already."""
    total = 0.0
    for q in range(vis_ptr[cell], vis_ptr[cell + 1]):
        c = vis_idx[q]
        v = l0[c] + rate * k if seen_at[c] < 0 else rate * (k - seen_at[c])
        total += min(v, l_max)
    return total


@njit(cache=True, nogil=True)
def greedy_chain(root, steps, l0, rate, l_max, free_rc, grid_index, vis_ptr, vis_idx):
    """A greedy rollout from `root` (beyond the paper): up to `steps` unit moves, each to the
    4-neighbour whose view then holds the most believed latency (`l0` grown by `rate`; a cell
    seen earlier in the rollout counts only what it regrew since), ties to the first of north,
    south, east, west. It stops where standing still would see as much. Returns table rows."""
    seen_at = np.full(l0.shape[0], -1, dtype=TICK)  # the tick each cell was seen at, or -1
    return greedy_chain_in(root, steps, l0, rate, l_max, free_rc, grid_index, vis_ptr, vis_idx,
                           seen_at)  # fmt: skip


@njit(cache=True, nogil=True)
def greedy_chain_in(root, steps, l0, rate, l_max, free_rc, grid_index, vis_ptr, vis_idx, seen_at):
    """greedy_chain with its scratch `seen_at` (n_free,) passed in, all -1, and left so."""
    chain = _greedy_chain(root, steps, l0, rate, l_max, free_rc, grid_index, vis_ptr, vis_idx,
                          seen_at)  # fmt: skip
    for k in range(-1, chain.shape[0]):  # only the cells the chain saw were marked
        here = root if k < 0 else chain[k]
        for q in range(vis_ptr[here], vis_ptr[here + 1]):
            seen_at[vis_idx[q]] = -1
    return chain


@njit(cache=True, nogil=True)
def _greedy_chain(root, steps, l0, rate, l_max, free_rc, grid_index, vis_ptr, vis_idx, seen_at):
    rows, cols = grid_index.shape
    for q in range(vis_ptr[root], vis_ptr[root + 1]):
        seen_at[vis_idx[q]] = 0
    chain = np.empty(steps, dtype=np.int64)
    here = root
    for k in range(1, steps + 1):
        best = here
        best_value = _view_value(here, k, l0, seen_at, rate, l_max, vis_ptr, vis_idx)
        r, c = free_rc[here, 0], free_rc[here, 1]
        for dr, dc in ((-1, 0), (1, 0), (0, 1), (0, -1)):
            nr, nc = r + dr, c + dc
            if 0 <= nr < rows and 0 <= nc < cols and grid_index[nr, nc] >= 0:
                b = grid_index[nr, nc]
                value = _view_value(b, k, l0, seen_at, rate, l_max, vis_ptr, vis_idx)
                if value > best_value:
                    best, best_value = b, value
        if best == here:
            return chain[: k - 1]
        here = best
        chain[k - 1] = here
        for q in range(vis_ptr[here], vis_ptr[here + 1]):
            seen_at[vis_idx[q]] = k
    return chain


@njit(cache=True, nogil=True)
def with_chain(nodes, parent, chain):
    """The tree with `chain` hung from its root as a path of unit edges (appended nodes)."""
    n, m = nodes.shape[0], chain.shape[0]
    out_nodes = np.empty(n + m, dtype=np.int64)
    out_parent = np.empty(n + m, dtype=np.int64)
    out_nodes[:n] = nodes
    out_parent[:n] = parent
    for i in range(m):
        out_nodes[n + i] = chain[i]
        out_parent[n + i] = 0 if i == 0 else n + i - 1
    return out_nodes, out_parent
