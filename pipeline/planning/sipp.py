"""Single-agent any-angle SIPP for a disk among moving disks (numba kernel).

Search states are (vertex, safe interval). Vertices are the free cell centres (flat index
``i * W + j``), the start point (index ``N``) and the goal point (``N + 1``). Successors
are the 8 neighbouring cells (plus the goal from the 3x3 cells around it). As in
AA-SIPP(m) a successor is first connected to the *ancestors* of the expanded node
(Theta*-style any-angle shortcut; the paper tries the parent only, here up to
``max_ancestors`` ancestors while they stay in line of sight) and then to the node
itself; the earliest collision-free arrival wins. The arrival is exact: the departure
from the chosen ancestor is the earliest time in its safe interval outside every blocked
departure interval of :func:`.intervals.departure_blocked_interval` (the paper waits in
fixed steps). Goals are held forever: the search ends at the goal's last, unbounded safe
interval. The search is budgeted in work: it stops with ``BUDGET`` after
``max_expansions`` expansions, so its answer does not depend on the machine's load; a
wall-clock deadline, polled every 64 expansions, is only an outer guard (``TIMEOUT``).
"""

from __future__ import annotations

import math
import time

import numba as nb
import numpy as np
from oetdm.pipeline.planning.cspace import segment_is_clear
from oetdm.pipeline.planning.heap import grow_heap, heap_pop, heap_push
from oetdm.pipeline.planning.intervals import (
    INF,
    NEVER,
    complement_into,
    departure_blocked_interval,
    earliest_clear_time,
    point_blocked_interval,
)

FOUND = 0
NO_PATH = 1
TIMEOUT = 2
BAD_START = 3
BUDGET = 4
#: Line-of-sight results of the any-angle shortcuts kept per search (direct-mapped, 2^bits).
LOS_CACHE_BITS = 16


@nb.njit(cache=True)  # takes the GIL for the clock (object mode), called every 64 expansions
def _now():
    with nb.objmode(t="float64"):
        t = time.perf_counter()
    return t


@nb.njit(cache=True, nogil=True)
def _grow_f(a):
    b = np.empty(2 * a.shape[0], a.dtype)
    b[: a.shape[0]] = a
    return b


@nb.njit(cache=True, nogil=True)
def _grow_i(a):
    b = np.full(2 * a.shape[0], -1, a.dtype)
    b[: a.shape[0]] = a
    return b


@nb.njit(cache=True, nogil=True)
def _vertex_intervals(x, y, seg, b_start, b_items, bsize, nbx, nby, buf_lo, buf_hi, out_lo, out_hi, at):
    """Safe intervals of a robot resting at (x, y), written to ``out_*[at:]``; returns count.

    ``out_*`` need room for the bucket's segment count + 1 entries.
    """
    bx = min(max(int(x / bsize), 0), nbx - 1)
    by = min(max(int(y / bsize), 0), nby - 1)
    b = by * nbx + bx
    n = 0
    for k in range(b_start[b], b_start[b + 1]):
        s = b_items[k]
        found, a, z = point_blocked_interval(
            x, y, seg[s, 0], seg[s, 1], seg[s, 2], seg[s, 3], seg[s, 4], seg[s, 5], seg[s, 6]
        )
        if found:
            buf_lo[n] = a
            buf_hi[n] = z
            n += 1
    return complement_into(buf_lo, buf_hi, n, INF, out_lo, out_hi, at)


@nb.njit(cache=True, nogil=True, inline="always")
def _vertex_xy(v, w, n_cells, sx, sy, gx, gy):
    """Position (cells) of vertex ``v``: a cell centre, the start (``N``) or the goal (``N + 1``)."""
    if v == n_cells:
        return sx, sy
    if v == n_cells + 1:
        return gx, gy
    i = v // w
    return v - i * w + 0.5, i + 0.5


@nb.njit(cache=True, nogil=True, inline="always")
def _rank(f, t_goal):
    """Heap key of a state with ``f = g + h``: no arrival is earlier than ``t_goal``, the
    opening of the goal's last safe interval, so ``f`` is raised to it (within 1e-6, so that
    states that can arrive just then tie with the rest and are taken by smaller ``h``)."""
    return t_goal if f < t_goal + 1e-6 else f


@nb.njit(cache=True, nogil=True)
def _bucket_load(x, y, b_start, bsize, nbx, nby):
    bx = min(max(int(x / bsize), 0), nbx - 1)
    by = min(max(int(y / bsize), 0), nby - 1)
    b = by * nbx + bx
    return b_start[b + 1] - b_start[b]


@nb.njit(cache=True, nogil=True)
def _earliest_departure(
    px, py, qx, qy, tau, dep_lo, dep_hi, seg, b_start, b_items, bsize, nbx, nby, stamp, tag, buf_lo, buf_hi
):
    """Earliest departure in [dep_lo, dep_hi] of the move p -> q clear of all segments.

    Returns -1 when none.
    """
    if dep_lo > dep_hi:
        return -1.0
    bx0 = min(max(int(min(px, qx) / bsize), 0), nbx - 1)
    bx1 = min(max(int(max(px, qx) / bsize), 0), nbx - 1)
    by0 = min(max(int(min(py, qy) / bsize), 0), nby - 1)
    by1 = min(max(int(max(py, qy) / bsize), 0), nby - 1)
    n = 0
    t_end = dep_hi + tau
    mx0 = min(px, qx)
    mx1 = max(px, qx)
    my0 = min(py, qy)
    my1 = max(py, qy)
    for by in range(by0, by1 + 1):
        for bx in range(bx0, bx1 + 1):
            b = by * nbx + bx
            for k in range(b_start[b], b_start[b + 1]):
                s = b_items[k]
                if stamp[s] == tag:
                    continue
                stamp[s] = tag
                if seg[s, 1] < dep_lo or seg[s, 0] > t_end:
                    continue
                # exact prefilter: the other robot's trace while both move, inflated by R,
                # must meet the bounding box of the move
                rr = seg[s, 6]
                ta = max(seg[s, 0], dep_lo) - seg[s, 0]
                tb = min(seg[s, 1], t_end) - seg[s, 0]
                xa = seg[s, 2] + seg[s, 4] * ta
                xb = seg[s, 2] + seg[s, 4] * tb
                if min(xa, xb) - rr > mx1 or max(xa, xb) + rr < mx0:
                    continue
                ya = seg[s, 3] + seg[s, 5] * ta
                yb = seg[s, 3] + seg[s, 5] * tb
                if min(ya, yb) - rr > my1 or max(ya, yb) + rr < my0:
                    continue
                found, a, z = departure_blocked_interval(
                    px, py, qx, qy, tau, seg[s, 0], seg[s, 1], seg[s, 2], seg[s, 3], seg[s, 4], seg[s, 5], seg[s, 6]
                )
                if found:
                    buf_lo[n] = a
                    buf_hi[n] = z
                    n += 1
    t = earliest_clear_time(buf_lo, buf_hi, n, dep_lo)
    if t > dep_hi or t >= NEVER:
        return -1.0
    return t


@nb.njit(cache=True, nogil=True)  # other threads (the pattern ticks) run meanwhile
def sipp_search(
    lattice,
    brow,
    bcol,
    free,
    radius,
    sx,
    sy,
    gx,
    gy,
    start_lo,
    start_hi,
    hfield,
    seg,
    b_start,
    b_items,
    bsize,
    nbx,
    nby,
    max_ancestors,
    max_expansions,
    deadline,
    max_arrival,
    h_scale,
    step,
):
    """Plan one robot. Returns ``(status, path (K, 3) of t, x, y, expansions)``.

    ``step`` (cells, >= 1): the vertices are the free cell centres ``step`` apart in both
    directions, anchored at the start's cell (1: every free cell centre); successors are
    the 8 neighbours ``step`` away, the goal is reached from the vertices within ``step``
    cells of its cell. A coarser lattice explores a region with fewer states; moves
    between its vertices get the same exact clearance test.

    ``max_arrival`` (time units; ``INF``: none): states that cannot reach the goal by then
    are not generated — arrival time plus ``h_scale`` times the cost-to-go, a lower bound of
    the remaining time (the 8-connected distance is at most 1 / cos 22.5° of the
    any-angle one) — so a search for something cheaper than a known answer (PBS's branch
    and bound) ends with ``NO_PATH`` as soon as it cannot succeed.
    """
    h, w = free.shape
    n_cells = h * w
    nv = n_cells + 2
    V_START = n_cells
    V_GOAL = n_cells + 1
    flat_free = free.ravel()
    empty = np.zeros((0, 3), np.float64)

    iv_first = np.full(nv, -1, np.int64)
    iv_count = np.zeros(nv, np.int32)
    cap = 1 << 14
    pool_lo = np.empty(cap, np.float64)
    pool_hi = np.empty(cap, np.float64)
    pool_node = np.full(cap, -1, np.int64)
    n_pool = 0
    node_v = np.empty(cap, np.int64)
    node_iv = np.empty(cap, np.int64)
    node_g = np.empty(cap, np.float64)
    node_par = np.empty(cap, np.int64)
    node_closed = np.zeros(cap, np.uint8)
    n_nodes = 0
    hk1 = np.empty(cap, np.float64)
    hk2 = np.empty(cap, np.float64)
    hval = np.empty(cap, np.int64)
    hsize = 0
    m_seg = seg.shape[0]
    stamp = np.zeros(max(m_seg, 1), np.int64)
    tag = 0
    buf_lo = np.empty(m_seg + 1, np.float64)
    buf_hi = np.empty(m_seg + 1, np.float64)

    lo = np.empty(m_seg + 1, np.float64)
    hi = np.empty(m_seg + 1, np.float64)
    # a goal taken forever by a robot at rest: no search can end there
    n_iv = _vertex_intervals(gx, gy, seg, b_start, b_items, bsize, nbx, nby, buf_lo, buf_hi, lo, hi, 0)
    if n_iv == 0 or hi[n_iv - 1] < INF:
        return NO_PATH, empty, 0
    # no arrival before the goal's last safe interval opens: a lower bound of every f
    t_goal = lo[n_iv - 1]
    if t_goal > max_arrival:
        return NO_PATH, empty, 0
    # the start vertex and its interval
    n_iv = _vertex_intervals(sx, sy, seg, b_start, b_items, bsize, nbx, nby, buf_lo, buf_hi, lo, hi, 0)
    k_start = -1
    for k in range(n_iv):
        if lo[k] <= start_lo <= hi[k]:
            k_start = k
    if k_start < 0 or not segment_is_clear(lattice, brow, bcol, sx, sy, sx, sy, radius, True):
        return BAD_START, empty, 0
    pool_lo[0] = start_lo
    pool_hi[0] = min(hi[k_start], start_hi)
    iv_first[V_START] = 0
    iv_count[V_START] = 1
    n_pool = 1
    node_v[0] = V_START
    node_iv[0] = 0
    node_g[0] = start_lo
    node_par[0] = -1
    pool_node[0] = 0
    n_nodes = 1
    sci = int(math.floor(sy))
    scj = int(math.floor(sx))
    gci = int(math.floor(gy))
    gcj = int(math.floor(gx))
    h_start = hfield[sci * w + scj] if 0 <= sci < h and 0 <= scj < w else 0.0
    if not h_start < np.inf:
        h_start = math.hypot(gx - sx, gy - sy)
    hsize = heap_push(hk1, hk2, hval, hsize, _rank(start_lo + h_start, t_goal), h_start, 0)

    succ = np.empty(10, np.int64)
    vis_node = np.empty(max_ancestors + 1, np.int64)
    los_mask = (1 << LOS_CACHE_BITS) - 1
    los_key = np.full(los_mask + 1, -1, np.int64)
    los_val = np.zeros(los_mask + 1, np.uint8)
    vis_x = np.empty(max_ancestors + 1, np.float64)
    vis_y = np.empty(max_ancestors + 1, np.float64)
    expansions = 0
    goal_node = -1
    while hsize > 0:
        nd, hsize = heap_pop(hk1, hk2, hval, hsize)
        if node_closed[nd]:
            continue
        node_closed[nd] = 1
        expansions += 1
        if expansions > max_expansions:
            return BUDGET, empty, expansions
        if (expansions & 63) == 0 and _now() > deadline:
            return TIMEOUT, empty, expansions
        v = node_v[nd]
        g = node_g[nd]
        if v == V_GOAL and pool_hi[node_iv[nd]] >= INF:
            goal_node = nd
            break
        # successors
        if v == V_START:
            ci, cj = sci, scj
        elif v == V_GOAL:  # the lattice vertex at or before the goal's cell
            ci = sci + ((gci - sci) // step) * step
            cj = scj + ((gcj - scj) // step) * step
        else:
            ci = v // w
            cj = v - ci * w
        n_succ = 0
        for di in range(-1, 2):
            for dj in range(-1, 2):
                if di == 0 and dj == 0 and v < n_cells:
                    continue
                ni = ci + di * step
                nj = cj + dj * step
                if ni < 0 or nj < 0 or ni >= h or nj >= w:
                    continue
                c = ni * w + nj
                if flat_free[c] == 0 or not hfield[c] < np.inf:
                    continue
                succ[n_succ] = c
                n_succ += 1
        if v != V_GOAL and abs(gci - ci) <= step and abs(gcj - cj) <= step:
            succ[n_succ] = V_GOAL
            n_succ += 1
        for m in range(n_succ):
            q = succ[m]
            qx, qy = _vertex_xy(q, w, n_cells, sx, sy, gx, gy)
            hq = 0.0 if q == V_GOAL else hfield[q]
            if iv_first[q] < 0:
                while n_pool + _bucket_load(qx, qy, b_start, bsize, nbx, nby) + 1 > pool_lo.shape[0]:
                    pool_lo = _grow_f(pool_lo)
                    pool_hi = _grow_f(pool_hi)
                    pool_node = _grow_i(pool_node)
                n_iv = _vertex_intervals(
                    qx, qy, seg, b_start, b_items, bsize, nbx, nby, buf_lo, buf_hi, pool_lo, pool_hi, n_pool
                )
                iv_first[q] = n_pool
                iv_count[q] = n_iv
                for k in range(n_pool, n_pool + n_iv):
                    pool_node[k] = -1
                n_pool += n_iv
            n_vis = -1  # ancestors in line of sight of q: found once
            for k in range(iv_first[q], iv_first[q] + iv_count[q]):
                ivlo = pool_lo[k]
                ivhi = pool_hi[k]
                if ivhi < g:
                    continue
                qn = pool_node[k]
                if qn >= 0 and node_closed[qn]:
                    continue
                if n_vis < 0:
                    n_vis = 0
                    a = nd
                    while a >= 0 and n_vis <= max_ancestors:
                        av = node_v[a]
                        ax, ay = _vertex_xy(av, w, n_cells, sx, sy, gx, gy)
                        if n_vis == 0:
                            seen = segment_is_clear(lattice, brow, bcol, ax, ay, qx, qy, radius, True)
                        else:  # the shortcuts repeat across siblings: cached
                            key = av * nv + q
                            slot = ((av * 2654435761) ^ (q * 40503)) & los_mask
                            if los_key[slot] == key:
                                seen = los_val[slot] == 1
                            else:
                                seen = segment_is_clear(lattice, brow, bcol, ax, ay, qx, qy, radius, False)
                                los_key[slot] = key
                                los_val[slot] = 1 if seen else 0
                        if not seen:
                            break
                        vis_node[n_vis] = a
                        vis_x[n_vis] = ax
                        vis_y[n_vis] = ay
                        n_vis += 1
                        a = node_par[a]
                best_t = INF
                best_par = -1
                # farthest ancestor first (without waits it arrives first); a nearer one
                # only when it could arrive earlier by more than 1e-9
                for d in range(n_vis - 1, -1, -1):
                    a = vis_node[d]
                    ax = vis_x[d]
                    ay = vis_y[d]
                    dist = math.hypot(qx - ax, qy - ay)
                    dep_lo = max(node_g[a], ivlo - dist)
                    if dep_lo + dist >= best_t - 1e-9:
                        continue
                    dep_hi = min(pool_hi[node_iv[a]], ivhi - dist)
                    tag += 1
                    td = _earliest_departure(
                        ax,
                        ay,
                        qx,
                        qy,
                        dist,
                        dep_lo,
                        dep_hi,
                        seg,
                        b_start,
                        b_items,
                        bsize,
                        nbx,
                        nby,
                        stamp,
                        tag,
                        buf_lo,
                        buf_hi,
                    )
                    if td >= 0.0 and td + dist < best_t - 1e-9:
                        best_t = td + dist
                        best_par = a
                if best_par < 0 or best_t + h_scale * hq > max_arrival:
                    continue
                if qn < 0:
                    if n_nodes == node_v.shape[0]:
                        node_v = _grow_i(node_v)
                        node_iv = _grow_i(node_iv)
                        node_g = _grow_f(node_g)
                        node_par = _grow_i(node_par)
                        closed2 = np.zeros(2 * node_closed.shape[0], np.uint8)
                        closed2[: node_closed.shape[0]] = node_closed
                        node_closed = closed2
                    qn = n_nodes
                    n_nodes += 1
                    node_v[qn] = q
                    node_iv[qn] = k
                    pool_node[k] = qn
                elif best_t >= node_g[qn] - 1e-12:
                    continue
                node_g[qn] = best_t
                node_par[qn] = best_par
                if hsize == hk1.shape[0]:
                    hk1, hk2, hval = grow_heap(hk1, hk2, hval)
                hsize = heap_push(hk1, hk2, hval, hsize, _rank(best_t + hq, t_goal), hq, qn)
    if goal_node < 0:
        return NO_PATH, empty, expansions
    return FOUND, _reconstruct(goal_node, node_v, node_g, node_par, w, n_cells, sx, sy, gx, gy), expansions


@nb.njit(cache=True, nogil=True)
def _reconstruct(goal_node, node_v, node_g, node_par, w, n_cells, sx, sy, gx, gy):
    """Rows (t, x, y) from the start to the goal, waits as repeated points."""
    chain = []
    a = goal_node
    while a >= 0:
        chain.append(a)
        a = node_par[a]
    n = len(chain)
    out = np.empty((2 * n, 3), np.float64)
    k = 0
    px = 0.0
    py = 0.0
    for idx in range(n - 1, -1, -1):
        a = chain[idx]
        x, y = _vertex_xy(node_v[a], w, n_cells, sx, sy, gx, gy)
        t = node_g[a]
        if k > 0:
            dep = t - math.hypot(x - px, y - py)
            if dep > out[k - 1, 0] + 1e-12:
                out[k, 0] = dep
                out[k, 1] = px
                out[k, 2] = py
                k += 1
        out[k, 0] = t
        out[k, 1] = x
        out[k, 2] = y
        k += 1
        px, py = x, y
    return out[:k].copy()
