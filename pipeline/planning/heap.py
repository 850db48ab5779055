"""A binary min-heap on parallel arrays for numba kernels.

Keys are ``(k1, k2)`` compared lexicographically; ``val`` is an int64 payload. Callers
own the arrays and grow them with :func:`grow_heap` when ``size == len``. Entries are
never decreased: stale ones are pushed again and skipped on pop (lazy deletion).
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, nogil=True, inline="always")
def _less(k1, k2, i, j):
    return k1[i] < k1[j] or (k1[i] == k1[j] and k2[i] < k2[j])


@nb.njit(cache=True, nogil=True)
def heap_push(k1, k2, val, size, a, b, v):
    """Insert (a, b) -> v; returns the new size (arrays must have room)."""
    i = size
    k1[i] = a
    k2[i] = b
    val[i] = v
    while i > 0:
        p = (i - 1) >> 1
        if _less(k1, k2, i, p):
            k1[i], k1[p] = k1[p], k1[i]
            k2[i], k2[p] = k2[p], k2[i]
            val[i], val[p] = val[p], val[i]
            i = p
        else:
            break
    return size + 1


@nb.njit(cache=True, nogil=True)
def heap_pop(k1, k2, val, size):
    """Remove the smallest entry; returns (payload, new size). Size must be > 0."""
    top = val[0]
    size -= 1
    k1[0] = k1[size]
    k2[0] = k2[size]
    val[0] = val[size]
    i = 0
    while True:
        l = 2 * i + 1
        if l >= size:
            break
        c = l
        r = l + 1
        if r < size and _less(k1, k2, r, l):
            c = r
        if _less(k1, k2, c, i):
            k1[i], k1[c] = k1[c], k1[i]
            k2[i], k2[c] = k2[c], k2[i]
            val[i], val[c] = val[c], val[i]
            i = c
        else:
            break
    return top, size


@nb.njit(cache=True, nogil=True)
def grow_heap(k1, k2, val):
    """Copies of the three arrays with twice the capacity."""
    n = k1.shape[0]
    a = np.empty(2 * n, k1.dtype)
    b = np.empty(2 * n, k2.dtype)
    c = np.empty(2 * n, val.dtype)
    a[:n] = k1
    b[:n] = k2
    c[:n] = val
    return a, b, c
