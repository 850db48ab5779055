"""Cost-to-go field: backward 8-connected Dijkstra over the free cells (cells).

Used as the SIPP heuristic and to prune cells not connected to the goal. The queue is a
bucket queue of width 1 (Dial's algorithm): every edge costs at least 1, so no node can
improve another of its own bucket and the result is the exact Dijkstra distance at O(1)
per queue operation. The 8-connected distance overestimates the any-angle distance by at
most 8.24 % (octile vs Euclidean): the search is slightly greedy (bounded suboptimal)
and very well informed; ``PlannerOptions.heuristic_weight`` rescales it.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

SQRT2 = math.sqrt(2.0)
_SLOTS = 4  # bucket index jumps by at most 2 (edge cost <= sqrt 2 < 2)


@nb.njit(cache=True, nogil=True)  # other threads (the pattern ticks) run meanwhile
def goal_distance_field(free, seed_cells, seed_dist):
    """Distances (cells) from the seeds (flat indices, initial distances) through ``free``.

    Unreached cells hold ``inf``.
    """
    h, w = free.shape
    n = h * w
    flat = free.ravel()
    dist = np.full(n, np.inf, np.float64)
    done = np.zeros(n, np.uint8)
    cap = 1024
    stacks = np.empty((_SLOTS, cap), np.int64)
    sizes = np.zeros(_SLOTS, np.int64)
    pending = 0
    for k in range(seed_cells.shape[0]):
        c = seed_cells[k]
        if seed_dist[k] < dist[c]:
            dist[c] = seed_dist[k]
            b = int(seed_dist[k]) % _SLOTS
            stacks[b, sizes[b]] = c
            sizes[b] += 1
            pending += 1
    di = np.array([-1, -1, -1, 0, 0, 1, 1, 1])
    dj = np.array([-1, 0, 1, -1, 1, -1, 0, 1])
    cost = np.array([SQRT2, 1.0, SQRT2, 1.0, 1.0, SQRT2, 1.0, SQRT2])
    bucket = 0
    while pending > 0:
        slot = bucket % _SLOTS
        while sizes[slot] > 0:
            sizes[slot] -= 1
            pending -= 1
            c = stacks[slot, sizes[slot]]
            if done[c] or int(dist[c]) != bucket:
                continue
            done[c] = 1
            d = dist[c]
            ci = c // w
            cj = c - ci * w
            for m in range(8):
                ni = ci + di[m]
                nj = cj + dj[m]
                if ni < 0 or nj < 0 or ni >= h or nj >= w:
                    continue
                nc = ni * w + nj
                if flat[nc] == 0 or done[nc]:
                    continue
                nd = d + cost[m]
                if nd < dist[nc]:
                    dist[nc] = nd
                    b = int(nd) % _SLOTS
                    if sizes[b] == stacks.shape[1]:
                        grown = np.empty((_SLOTS, 2 * stacks.shape[1]), np.int64)
                        grown[:, : stacks.shape[1]] = stacks
                        stacks = grown
                    stacks[b, sizes[b]] = nc
                    sizes[b] += 1
                    pending += 1
        bucket += 1
    return dist
