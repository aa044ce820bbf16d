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
