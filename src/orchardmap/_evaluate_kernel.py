"""Compiled inner loop of the point-cloud height accumulator (``evaluate.TreeHeightAccumulator``):
the distance from every point to each of its candidate trees in one pass.

numpy gathers the candidates' coordinates into two (N, k) arrays, subtracts and calls
``hypot`` over them, then a pass to set non-finite distances to infinity; this loop does it
per element with the same libm ``hypot`` on the same float64 differences, so the distances
are bit for bit those numpy gave (``tests/test_evaluate.py`` compares the two).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def candidate_distances(x, y, tree_x, tree_y, cand):  # pragma: no cover - compiled
    """(N, k) float64 distances (m) from point ``(x[i], y[i])`` to tree ``cand[i, c]``;
    ``inf`` where ``cand`` is ``len(tree_x)`` (no candidate) or the distance is not finite."""
    n_pts, k = cand.shape
    n = tree_x.shape[0]
    out = np.empty((n_pts, k))
    for i in range(n_pts):
        for c in range(k):
            t = cand[i, c]
            if t >= n:
                out[i, c] = np.inf
            else:
                d = math.hypot(x[i] - tree_x[t], y[i] - tree_y[t])
                out[i, c] = d if math.isfinite(d) else np.inf
    return out


@njit(cache=True, nogil=True)
def candidate_pass(x, y, z, ground, tree_x, tree_y, cand, paper_r, ground_r,
                   paper_max, paper_min, paper_n):  # pragma: no cover - compiled
    """The accumulator's per-point work over each point's candidate trees, in one pass: the
    distances (as :func:`candidate_distances`), the nearest candidate (the first of equal
    distances, as ``argmin``), the paper method's max/min z and count of the points within
    ``paper_r`` of a root (updated in place; NaN propagates as in ``np.maximum.at``), and the
    ground points within ``ground_r`` of a root as (tree, point index) pairs in the order of
    the numpy code (candidate column, then point). Shapes: ``x, y, z, ground`` (N,), ``cand``
    (N, k), ``paper_*`` (n_trees,). Returns ``(nearest (N,), ground_tree (G,),
    ground_point (G,))``."""
    n_pts, k = cand.shape
    n = tree_x.shape[0]
    near = np.empty(n_pts, np.int64)
    gmask = np.zeros((k, n_pts), np.bool_)
    count = 0
    for i in range(n_pts):
        best = np.inf
        bc = 0
        zi = z[i]
        for c in range(k):
            t = cand[i, c]
            if t >= n:
                continue  # no candidate: at infinity, never nearer than column 0
            d = math.hypot(x[i] - tree_x[t], y[i] - tree_y[t])
            if not math.isfinite(d):
                continue
            if d < best:
                best = d
                bc = c
            if d <= paper_r:
                v = paper_max[t]
                if zi > v or zi != zi:
                    paper_max[t] = zi
                v = paper_min[t]
                if zi < v or zi != zi:
                    paper_min[t] = zi
                paper_n[t] += 1
            if ground[i] and d <= ground_r:
                gmask[c, i] = True
                count += 1
        near[i] = cand[i, bc]
    g_tree = np.empty(count, np.int64)
    g_point = np.empty(count, np.int64)
    j = 0
    for c in range(k):
        for i in range(n_pts):
            if gmask[c, i]:
                g_tree[j] = cand[i, c]
                g_point[j] = i
                j += 1
    return near, g_tree, g_point
