"""Ground / non-ground split of one LiDAR frame by a RANSAC plane.

Two methods, both in numpy and vectorised over hypotheses (a batch of candidate planes is
drawn, fitted and scored at once):

``"paper"``
    The paper's call of Open3D's ``segment_plane`` reproduced literally: ``ransac_n`` points
    per sample (50 as printed), least-squares plane through them (the cross product when
    ``ransac_n == 3``), 10 000 iterations, 0.2 m threshold, best = most inliers, final inliers
    from the best hypothesis and the returned plane refitted on them. With 50-point samples
    almost no sample is all ground, so the fitted planes are pulled towards the canopy; this
    mode exists to measure that.
``"constrained"`` (default)
    3-point samples; hypotheses whose normal is more than ``max_normal_angle_deg`` from the
    ground normal expected from the mount (``expected_normal``, LiDAR frame) are rejected
    before scoring; the first hypothesis is the previous frame's plane (``seed_plane``) as it
    is; hypotheses are ranked on a fixed random subset of the frame (``score_points``) and
    sampling stops as soon as the standard RANSAC bound for ``confidence`` is met; the winner
    is refitted by least squares on its inliers of the whole frame. An optional local pass
    (``local_cell_m``) follows uneven ground: per cell of a coarse grid laid in the plane, a
    robust local ground height over the plane replaces zero.

float32 points (as decoded) are scored and measured in float32, which is accurate to
micrometres over a frame; planes are always fitted in float64 on centred coordinates.
Everything is deterministic for a given ``seed`` (or ``rng``). Points are in the LiDAR frame,
metres; a plane is ``(a, b, c, d)`` with ``a x + b y + c z + d = 0``, ``(a, b, c)`` a unit
normal pointing up (towards ``expected_normal`` when given, else towards the sensor origin).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from orchardmap.errors import InputError

__all__ = [
    "GroundResult",
    "GroundTracker",
    "fit_plane_lstsq",
    "plane_distance_m",
    "segment_ground",
]

logger = logging.getLogger(__name__)

METHODS = ("constrained", "paper")
_BATCH_CONSTRAINED = 64
# Hypotheses scored at once against every point: keeps the (batch, N) distance block near 32 MB.
_SCORE_BLOCK_ELEMENTS = 1 << 22


@dataclass(frozen=True)
class GroundResult:
    """The ground split of one frame.

    Attributes
    ----------
    is_ground : ndarray of bool, shape (N,)
        True for ground points (same order as the input points).
    plane : ndarray of float64, shape (4,)
        ``(a, b, c, d)``, unit normal pointing up, LiDAR frame, metres. NaN when no plane
        could be fitted (fewer than 3 usable points).
    inliers : int
        Points within ``distance_threshold_m`` of ``plane``.
    iterations : int
        Hypotheses drawn (including the seed and the rejected ones).
    method : str
        ``"constrained"`` or ``"paper"``.
    inlier_fraction : float
        ``inliers / N`` over the finite input points.
    normal_angle_deg : float
        Angle between the plane normal and ``expected_normal`` (NaN when none was given).
    seeded : bool
        The seed plane was the winning hypothesis.
    rejected : int
        Hypotheses rejected by the normal constraint or as degenerate.
    local_cells : int
        Cells whose local ground height was used by the local pass (0 when off).
    height_m : ndarray of float64, shape (N,), optional
        Signed distance of every input point from ``plane`` (NaN for non-finite rows), when
        the method computed it anyway (``constrained``); None otherwise.
    """

    is_ground: np.ndarray
    plane: np.ndarray
    inliers: int
    iterations: int
    method: str
    inlier_fraction: float
    normal_angle_deg: float = math.nan
    seeded: bool = False
    rejected: int = 0
    local_cells: int = 0
    stats: dict = field(default_factory=dict)
    height_m: np.ndarray | None = None

    @property
    def ok(self) -> bool:
        """A plane was found."""
        return all(map(math.isfinite, np.ravel(self.plane).tolist()))


def plane_distance_m(xyz: np.ndarray, plane: np.ndarray) -> np.ndarray:
    """Signed distance of points from a plane, metres (positive on the normal's side).

    Parameters
    ----------
    xyz : ndarray, shape (N, 3)
        Points, metres.
    plane : array_like, shape (4,)
        ``(a, b, c, d)`` with a unit normal.

    Returns
    -------
    ndarray of float64, shape (N,)

    >>> plane_distance_m(np.array([[0.0, 0.0, 2.0]]), [0, 0, 1, 1.5]).tolist()
    [3.5]
    """
    p = np.asarray(plane, dtype=np.float64)
    return np.asarray(xyz, dtype=np.float64) @ p[:3] + p[3]


def fit_plane_lstsq(xyz: np.ndarray) -> np.ndarray:
    """Total-least-squares plane through points (normal = smallest principal axis).

    Parameters
    ----------
    xyz : ndarray, shape (N, 3), N >= 3
        Points, metres.

    Returns
    -------
    ndarray of float64, shape (4,)
        ``(a, b, c, d)`` with a unit normal of arbitrary sign; NaN if the points are collinear
        or fewer than 3.

    >>> p = fit_plane_lstsq(np.array([[0, 0, 1.0], [1, 0, 1], [0, 1, 1], [1, 1, 1]]))
    >>> np.round(np.abs(p), 6).tolist()
    [0.0, 0.0, 1.0, 1.0]
    """
    xyz = np.asarray(xyz)
    if xyz.dtype not in (np.float32, np.float64):
        xyz = xyz.astype(np.float64)
    if xyz.shape[0] < 3:
        return np.full(4, np.nan)
    return _fit_centred(xyz, np.asarray(xyz[0], dtype=np.float64))


def _dot(a: np.ndarray, b: np.ndarray) -> float:
    """``sum(a * b)`` of two 1-D float64 arrays, the same bits whatever the BLAS threads."""
    return float(np.einsum("i,i->", a, b))


def _fit_centred(xyz: np.ndarray, centre_m: np.ndarray) -> np.ndarray:
    """Least-squares plane through points ``xyz`` (M, 3), M >= 3, float32 or float64.

    The scatter is accumulated in float64 on coordinates relative to ``centre_m`` (3,), any
    point near the cloud: what is left of the mean is removed exactly afterwards, so the
    result does not depend on where the cloud lies. NaN plane when the points are collinear.
    """
    n_pts = xyz.shape[0]
    # one pass casts, transposes and centres; the rows of ``r`` are then contiguous, where
    # six 1-D sums of products beat a (3, M) @ (M, 3) product (which BLAS handles poorly)
    r = np.empty((3, n_pts))
    np.subtract(xyz.T, centre_m[:, None], out=r)
    rx, ry, rz = r
    s = r.sum(axis=1)
    # numpy's sums of products, not BLAS dot products: OpenBLAS splits a dot product of more
    # than 10 000 elements over its threads, which changes the sum's last bits with the thread
    # count, and every point and ray georeferenced with the attitude from this plane with them
    xx, xy, xz, yy, yz, zz = (_dot(rx, rx), _dot(rx, ry), _dot(rx, rz), _dot(ry, ry),
                              _dot(ry, rz), _dot(rz, rz))
    cov = np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]]) - np.outer(s, s / n_pts)
    w, v = np.linalg.eigh(cov)
    if not w[1] > 1e-12 * max(w[2], 1e-300):
        return np.full(4, np.nan)
    n = v[:, 0]
    return np.array([n[0], n[1], n[2], -(n @ (centre_m + s / n_pts))])


def _planes_from_samples(s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Planes through batched samples ``s`` (B, n, 3), computed in float64.

    Returns unit normals (B, 3), offsets (B,) and which samples were not degenerate (B,);
    degenerate samples get a zero normal.
    """
    s = s.astype(np.float64, copy=False)
    if s.shape[1] == 3:
        u = s[:, 1] - s[:, 0]
        v = s[:, 2] - s[:, 0]
        # the cross product spelt out: np.cross costs twice as much on (B, 3)
        n = np.empty_like(u)
        n[:, 0] = u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1]
        n[:, 1] = u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2]
        n[:, 2] = u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]
        c = s[:, 0]
    else:
        c = s.mean(axis=1)
        r = s - c[:, None, :]
        cov = np.einsum("bni,bnj->bij", r, r)
        w, v = np.linalg.eigh(cov)
        n = v[:, :, 0]
        flat = w[:, 1] <= 1e-12 * np.maximum(w[:, 2], 1e-300)
        n[flat] = 0.0
    norm = np.linalg.norm(n, axis=1)
    good = norm > 1e-12
    n /= np.where(good, norm, 1.0)[:, None]
    n *= good[:, None]
    d = -np.einsum("bi,bi->b", n, c)
    return n, d, good


def _homogeneous_t32(xyz: np.ndarray) -> np.ndarray:
    """Points (N, 3) as float32 rows x, y, z and a row of ones, shape (4, N)."""
    out = np.empty((4, xyz.shape[0]), dtype=np.float32)
    out[:3] = xyz.T
    out[3] = 1.0
    return out


def _count_inliers(pts4t: np.ndarray, n: np.ndarray, d: np.ndarray, thr: float) -> np.ndarray:
    """Inlier count (B,) of each hypothesis (normals (B, 3), offsets (B,)).

    ``pts4t`` is the (4, N) float32 array of :func:`_homogeneous_t32`: one product gives the
    signed distances, offset included.
    """
    nb = n.shape[0]
    n_pts = pts4t.shape[1]
    out = np.empty(nb, dtype=np.int64)
    step = max(1, _SCORE_BLOCK_ELEMENTS // max(1, n_pts))
    h = np.empty((nb, 4), dtype=np.float32)
    h[:, :3] = n
    h[:, 3] = d
    # a row sum over the mask's bytes is vectorised when accumulated in int16 (4x faster than
    # count_nonzero along an axis); int16 holds any count below 32768
    acc = np.int16 if n_pts < 32768 else np.int64
    for s in range(0, nb, step):
        # hypotheses along rows: the count runs over contiguous memory
        dist = h[s : s + step] @ pts4t
        np.abs(dist, out=dist)
        out[s : s + step] = (dist < thr).view(np.uint8).sum(axis=1, dtype=acc)
    return out


def _orient_up(plane: np.ndarray, expected_normal: np.ndarray | None) -> np.ndarray:
    if not all(map(math.isfinite, plane.tolist())):
        return plane
    flip = (plane[:3] @ expected_normal < 0) if expected_normal is not None else plane[3] < 0
    return -plane if flip else plane


def _normalise_expected(expected_normal) -> np.ndarray | None:
    if expected_normal is None:
        return None
    e = np.asarray(expected_normal, dtype=np.float64).reshape(-1)
    norm = math.hypot(*e.tolist()) if e.shape == (3,) else math.nan
    if not (math.isfinite(norm) and norm > 0):
        raise InputError(
            f"expected_normal must be 3 finite numbers, not zero; got {expected_normal!r}")
    return e / norm


def _check_seed_plane(seed_plane) -> np.ndarray | None:
    if seed_plane is None:
        return None
    p = np.asarray(seed_plane, dtype=np.float64).reshape(-1)
    if p.shape != (4,):
        raise InputError(f"seed_plane must be (a, b, c, d); got shape {p.shape}")
    v = p.tolist()
    if not all(map(math.isfinite, v)):
        return None
    norm = math.hypot(*v[:3])
    if norm == 0:
        return None
    return p / norm


def _distance(pts: np.ndarray, plane: np.ndarray) -> np.ndarray:
    """Signed distances (N,) of points (N, 3) from ``plane``, in the points' float dtype.

    float32 points give float32 distances, accurate to a few micrometres within the 20 m of a
    LiDAR frame: far below the data's own resolution, at half the cost of float64.
    """
    p = plane.astype(pts.dtype)
    dist = pts @ p[:3]
    dist += p[3]
    return dist


def _refit(
    pts: np.ndarray, plane: np.ndarray, thr: float, rounds: int, last: bool = True,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Least-squares refit on the inliers, ``rounds`` times.

    ``pts`` (N, 3) float32 or float64. Returns (plane, inlier mask, signed distances in the
    points' dtype), the last two of the returned plane; with ``last=False`` they are not
    computed for a refitted plane (None).
    """
    if rounds == 0 and not last:
        return plane, None, None
    dist = _distance(pts, plane)
    mask = np.abs(dist) < thr
    for k in range(rounds):
        if np.count_nonzero(mask) < 3:
            break
        # centred on the foot of the perpendicular from the sensor, a point of the ground
        new = _fit_centred(np.compress(mask, pts, axis=0), -plane[3] * plane[:3])
        if not math.isfinite(new[0]):
            break
        if new[:3] @ plane[:3] < 0:
            new = -new
        plane = new
        if k == rounds - 1 and not last:
            return plane, None, None
        dist = _distance(pts, plane)
        mask = np.abs(dist) < thr
    return plane, mask, dist


def _local_pass(
    xyz: np.ndarray, h: np.ndarray, plane: np.ndarray, thr: float, cell_m: float,
    min_cell_points: int, max_offset_m: float, quantile: float = 0.1,
) -> tuple[np.ndarray, int]:
    """Ground mask relative to a per-cell ground height over the plane.

    In a grid of ``cell_m`` cells laid in the plane, the local ground height is a low
    quantile of the residuals (height over the plane) of the cell's points within
    ``max_offset_m`` of the plane: the lowest surface of a cell is its ground, whatever stands
    on it, as long as it is near the plane (a cell that sees only crown stays on the plane). A
    point is ground if it lies within ``thr`` of its cell's height. Cells with fewer than
    ``min_cell_points`` candidates keep height 0. ``xyz`` (N, 3) float32 or float64, ``h`` (N,)
    the signed distances of the points from ``plane``, metres.
    """
    n0, n1, n2 = plane[:3].tolist()
    # Two in-plane axes: u = n x a for an axis a not parallel to n, v = n x u (unit length as
    # n and u are unit and orthogonal).
    u0, u1, u2 = (0.0, n2, -n1) if abs(n0) < 0.9 else (-n2, 0.0, n0)
    norm = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
    u0, u1, u2 = u0 / norm, u1 / norm, u2 / norm
    axes = np.array([[u0, u1, u2], [n1 * u2 - n2 * u1, n2 * u0 - n0 * u2, n0 * u1 - n1 * u0]])
    # both in-plane coordinates in one product, in the points' own dtype, as two contiguous
    # rows (2, N)
    cuv = np.floor((axes / cell_m).astype(xyz.dtype) @ xyz.T).astype(np.int64)
    cu, cv = cuv
    cu -= cu.min()
    cv -= cv.min()
    cell = cu * (cv.max() + 1)
    cell += cv
    cand = np.flatnonzero(np.abs(h) < max_offset_m)
    if cand.size == 0:
        return np.abs(h) < thr, 0
    c_in = cell[cand]
    # One sort orders the candidates by cell, then by height: the key is the cell index plus
    # the height mapped into [0, 0.5), from which the height is read back (to ~1e-13 m); a
    # plain sort of floats is several times faster than lexsort or argsort.
    scale = 0.25 / max_offset_m
    key = np.add(h[cand], max_offset_m, dtype=np.float64)  # float64 whatever h is
    key *= scale
    key += c_in
    key.sort()
    c_sorted = key.astype(np.int64)
    start = np.flatnonzero(c_sorted[1:] != c_sorted[:-1])
    start += 1
    start = np.concatenate(([0], start))
    counts = np.diff(start, append=c_sorted.size)
    cells = c_sorted[start]
    pick = start + (quantile * (counts - 1)).astype(np.int64)
    low = (key[pick] - cells) / scale - max_offset_m
    good = counts >= min_cell_points
    offset = np.zeros(int(cell.max()) + 1)
    offset[cells[good]] = low[good]
    return np.abs(h - offset[cell]) < thr, int(np.count_nonzero(good))


def segment_ground(
    xyz: np.ndarray,
    *,
    method: str = "constrained",
    distance_threshold_m: float = 0.2,
    ransac_n: int | None = None,
    max_iterations: int | None = None,
    expected_normal=None,
    max_normal_angle_deg: float = 10.0,
    seed_plane=None,
    confidence: float | None = None,
    score_points: int = 4096,
    refit_rounds: int = 2,
    local_cell_m: float | None = None,
    local_min_points: int = 10,
    local_max_offset_m: float = 0.6,
    seed: int | None = 0,
    rng: np.random.Generator | None = None,
) -> GroundResult:
    """Split one frame into ground and non-ground points with a RANSAC plane.

    Parameters
    ----------
    xyz : ndarray, shape (N, 3), float
        Points of one frame, LiDAR frame, metres. Non-finite rows are never ground.
    method : {"constrained", "paper"}
        See the module docstring.
    distance_threshold_m : float
        Inlier distance from the plane, metres (the paper: 0.2).
    ransac_n : int, optional
        Points per sample, >= 3. Default 3 (constrained) or 50 (paper, as printed).
    max_iterations : int, optional
        Hypotheses at most. Default 1000 (constrained, which normally stops far earlier) or
        10 000 (paper, all of them: Open3D's probability bound never triggers with 50-point
        samples).
    expected_normal : array_like, shape (3,), optional
        Ground normal expected from the mount, LiDAR frame (up). ``constrained`` rejects
        hypotheses further than ``max_normal_angle_deg`` from it; both methods orient the
        returned normal towards it.
    max_normal_angle_deg : float
        Cone half-angle of the normal constraint, degrees.
    seed_plane : array_like, shape (4,), optional
        Previous frame's plane; ``constrained`` tries it first.
    confidence : float, optional
        Stop once the probability of having drawn an all-inlier sample reaches this. Default
        0.999 (constrained) or Open3D's 0.99999999 (paper; with 50-point samples the bound
        stays far above 10 000, so all iterations run, as in the paper).
    score_points : int
        Points of the random subset (drawn once per frame) that samples are drawn from,
        hypotheses are ranked on and the winner is refitted on (constrained only); the final
        inlier test covers the whole frame.
    refit_rounds : int
        Least-squares refits of the winner on its inliers (constrained): the last on the whole
        frame, the others on the scoring subset; a winning ``seed_plane`` (a fitted plane
        already) gets the whole-frame one only.
    local_cell_m : float, optional
        Cell size of the local pass for uneven ground (constrained); off when None.
    local_min_points : int
        Candidate points a cell needs for its own local height.
    local_max_offset_m : float
        How far (metres, either side of the plane) the local ground may leave the plane.
    seed : int, optional
        Seed of the random generator when ``rng`` is not given.
    rng : numpy.random.Generator, optional
        Random generator to draw samples from (takes precedence over ``seed``).

    Returns
    -------
    GroundResult

    Raises
    ------
    InputError
        Bad shapes or parameters.

    >>> g = np.random.default_rng(1)
    >>> pts = np.c_[g.uniform(-5, 5, (500, 2)), g.normal(-1.5, 0.02, 500)]
    >>> res = segment_ground(pts, expected_normal=(0, 0, 1))
    >>> int(res.is_ground.sum()), np.round(res.plane, 2)[2:].tolist()
    (500, [1.0, 1.5])
    """
    if method not in METHODS:
        raise InputError(f"unknown ground method {method!r}; use one of {', '.join(METHODS)}")
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise InputError(f"points must have shape (N, 3); got {xyz.shape}")
    if not distance_threshold_m > 0:
        raise InputError(f"distance_threshold_m must be > 0; got {distance_threshold_m}")
    if ransac_n is None:
        ransac_n = 50 if method == "paper" else 3
    if ransac_n < 3:
        raise InputError(f"ransac_n must be >= 3; got {ransac_n}")
    if max_iterations is None:
        max_iterations = 10_000 if method == "paper" else 1000
    if max_iterations < 1:
        raise InputError(f"max_iterations must be >= 1; got {max_iterations}")
    if confidence is None:
        confidence = 0.99999999 if method == "paper" else 0.999
    if not 0 < confidence < 1:
        raise InputError(f"confidence must be in (0, 1); got {confidence}")
    if local_cell_m is not None and not local_cell_m > 0:
        raise InputError(f"local_cell_m must be > 0; got {local_cell_m}")
    expected = _normalise_expected(expected_normal)
    seedp = _check_seed_plane(seed_plane)
    if rng is None:
        rng = np.random.default_rng(seed)
    thr = float(distance_threshold_m)

    n_all = xyz.shape[0]
    # float32 frames (as decoded) are kept as they are: distances and scores are computed in
    # float32, only the plane fits in float64
    if xyz.dtype != np.float32 and xyz.dtype != np.float64:
        xyz = xyz.astype(np.float64)
    flat = xyz.reshape(-1)
    # fast path, no NaN or inf anywhere: the sum of squares is then finite (short of
    # coordinates beyond 1e19 m, which the exact test below handles as well)
    if np.isfinite(flat @ flat):
        idx_f = None
        pts = xyz
    else:
        idx_f = np.flatnonzero(np.all(np.isfinite(xyz), axis=1))
        pts = xyz[idx_f]
    nf = pts.shape[0]
    is_ground = np.zeros(n_all, dtype=bool)
    if nf < max(3, ransac_n):
        return GroundResult(is_ground, np.full(4, np.nan), 0, 0, method, 0.0,
                            stats={"points": nf, "reason": "too few points"})
    if method == "paper":
        return _paper(pts, idx_f, n_all, thr, ransac_n, max_iterations, expected, confidence,
                      rng)
    return _constrained(
        pts, idx_f, n_all, thr, ransac_n, max_iterations, expected, max_normal_angle_deg,
        seedp, confidence, score_points, refit_rounds, local_cell_m, local_min_points,
        local_max_offset_m, rng,
    )


def _ransac_bound(w: float, ransac_n: int, confidence: float) -> float:
    """Draws needed to see one all-inlier sample with probability ``confidence``."""
    if w <= 0:
        return math.inf
    p_good = w**ransac_n
    if p_good >= 1:
        return 1.0
    if p_good < 1e-300:
        return math.inf
    return math.log1p(-confidence) / math.log1p(-p_good)


def _paper(pts, idx_f, n_all, thr, ransac_n, max_iterations, expected, confidence,
           rng) -> GroundResult:
    nf = pts.shape[0]
    pts4t = _homogeneous_t32(pts)
    best_count = -1
    best_plane = np.full(4, np.nan)
    rejected = 0
    batch = min(max_iterations, 256)
    done = 0
    needed = max_iterations
    while done < needed:
        b = min(batch, needed - done)
        sample = rng.integers(0, nf, size=(b, ransac_n))
        n, d, good = _planes_from_samples(pts[sample])
        rejected += int(b - np.count_nonzero(good))
        if np.any(good):
            counts = _count_inliers(pts4t, n[good], d[good], thr)
            k = int(np.argmax(counts))
            if counts[k] > best_count:
                best_count = int(counts[k])
                best_plane = np.append(n[good][k], d[good][k])
                # Open3D's early exit, checked per batch instead of per draw.
                needed = int(min(max_iterations, math.ceil(
                    _ransac_bound(best_count / nf, ransac_n, confidence))))
        done += b
    is_ground = np.zeros(n_all, dtype=bool)
    if best_count < 0:
        return GroundResult(is_ground, best_plane, 0, done, "paper", 0.0, rejected=rejected)
    mask = np.abs(plane_distance_m(pts, best_plane)) < thr
    plane = fit_plane_lstsq(pts[mask])
    if not np.all(np.isfinite(plane)):
        plane = best_plane
    plane = _orient_up(plane, expected)
    is_ground[mask if idx_f is None else idx_f[mask]] = True
    inl = int(np.count_nonzero(mask))
    return GroundResult(
        is_ground, plane, inl, done, "paper", inl / nf,
        normal_angle_deg=_angle_deg(plane, expected), rejected=rejected,
    )


def _angle_deg(plane: np.ndarray, expected: np.ndarray | None) -> float:
    if expected is None or not all(map(math.isfinite, plane.tolist())):
        return math.nan
    return math.degrees(math.acos(min(1.0, abs(float(plane[:3] @ expected)))))


def _constrained(
    pts, idx_f, n_all, thr, ransac_n, max_iterations, expected, max_angle_deg, seedp,
    confidence, score_points, refit_rounds, local_cell_m, local_min_points, local_max_offset_m,
    rng,
) -> GroundResult:
    nf = pts.shape[0]
    if nf > score_points:
        # with replacement: a repeated point now and then changes nothing and is faster
        sub = np.take(pts, rng.integers(0, nf, size=score_points), axis=0)
    else:
        sub = pts
    sub4t = _homogeneous_t32(sub)
    ns = sub.shape[0]
    cos_max = math.cos(math.radians(max_angle_deg))

    best_count = -1
    best_plane = np.full(4, np.nan)
    seeded = False
    iterations = 0
    rejected = 0
    needed = max_iterations

    if seedp is not None:
        iterations += 1
        # scored as it is: the previous frame's plane is a whole-frame fit already
        if expected is None or abs(seedp[:3] @ expected) >= cos_max:
            best_count = int(np.count_nonzero(np.abs(_distance(sub, seedp)) < thr))
            best_plane = seedp
            seeded = True
        else:
            rejected += 1

    def _bound(count: int) -> float:
        return _ransac_bound(count / ns, ransac_n, confidence)

    if best_count > 0:
        needed = min(max_iterations, _bound(best_count))
    while iterations < needed:
        # no more draws than the bound asks for: the seed alone mostly sets it below a batch
        b = int(min(_BATCH_CONSTRAINED, max_iterations - iterations,
                    math.ceil(needed - iterations)))
        sample = rng.integers(0, ns, size=(b, ransac_n))
        n, d, norm_ok = _planes_from_samples(sub[sample])
        if expected is not None:
            norm_ok &= np.abs(n @ expected) >= cos_max
        iterations += b
        ok = np.flatnonzero(norm_ok)
        rejected += b - ok.size
        if ok.size:
            n, d = n[ok], d[ok]
            counts = _count_inliers(sub4t, n, d, thr)
            k = int(np.argmax(counts))
            if counts[k] > best_count:
                best_count = int(counts[k])
                best_plane = np.append(n[k], d[k])
                seeded = False
                needed = min(max_iterations, _bound(best_count))

    is_ground = np.zeros(n_all, dtype=bool)
    if best_count < 0:
        logger.debug("no plane hypothesis passed the normal constraint in %d draws", iterations)
        return GroundResult(is_ground, best_plane, 0, iterations, "constrained", 0.0,
                            rejected=rejected, stats={"reason": "no admissible plane"})
    # The first refits run on the scoring subset (not for a winning seed, which is a refitted
    # plane already); the last one, on the whole frame, pins the plane where the ground is
    # uneven and many planes hold about as many inliers.
    plane = best_plane
    if not seeded:
        plane, _, _ = _refit(sub, plane, thr, max(refit_rounds - 1, 0), last=False)
    # the whole-frame refit's mask and distances belong to its plane; orienting the plane up
    # only flips the sign of the distances (bit for bit), so they are not computed again
    plane, mask, dist = _refit(pts, plane, thr, 1 if refit_rounds > 0 else 0)
    height = dist.astype(np.float64, copy=False)
    up = _orient_up(plane, expected)
    if up is not plane:
        np.negative(height, out=height)
    plane = up
    inl = int(np.count_nonzero(mask))
    local_cells = 0
    if local_cell_m is not None:
        mask, local_cells = _local_pass(pts, height, plane, thr, local_cell_m,
                                        local_min_points, local_max_offset_m)
    if idx_f is None:
        is_ground = mask
    else:
        is_ground[idx_f[mask]] = True
        full = np.full(n_all, np.nan)
        full[idx_f] = height
        height = full
    return GroundResult(
        is_ground, plane, inl, iterations, "constrained", inl / nf,
        normal_angle_deg=_angle_deg(plane, expected), seeded=seeded, rejected=rejected,
        local_cells=local_cells, height_m=height,
    )


class GroundTracker:
    """Frame-to-frame ground split: each frame is seeded with the previous frame's plane.

    Parameters
    ----------
    expected_normal : array_like, shape (3,), optional
        Ground normal expected from the mount, LiDAR frame.
    seed : int
        Base seed; frame ``k`` (0-based count of calls) draws from ``default_rng([seed, k])``,
        so a run is reproducible and independent of earlier frames' draw counts.
    min_inlier_fraction : float
        A frame whose plane holds fewer inliers than this does not become the next seed.
    **options
        Passed to :func:`segment_ground` (``method``, ``distance_threshold_m`` …).

    >>> g = np.random.default_rng(2)
    >>> pts = np.c_[g.uniform(-5, 5, (300, 2)), g.normal(-1.5, 0.02, 300)]
    >>> tr = GroundTracker(expected_normal=(0, 0, 1))
    >>> [tr.segment(pts).seeded for _ in range(2)]
    [False, True]
    """

    def __init__(self, expected_normal=None, *, seed: int = 0, min_inlier_fraction: float = 0.05,
                 **options) -> None:
        if "seed_plane" in options or "rng" in options:
            raise InputError("GroundTracker sets seed_plane and rng itself")
        self.expected_normal = _normalise_expected(expected_normal)
        self.seed = int(seed)
        self.min_inlier_fraction = float(min_inlier_fraction)
        self.options = options
        self.plane: np.ndarray | None = None
        self.frames = 0
        self.failed = 0

    def reset(self) -> None:
        """Forget the previous plane (e.g. after a gap in the data)."""
        self.plane = None

    def segment(self, xyz: np.ndarray) -> GroundResult:
        """Ground split of the next frame (see :func:`segment_ground`)."""
        rng = np.random.default_rng([self.seed, self.frames])
        self.frames += 1
        res = segment_ground(
            xyz, expected_normal=self.expected_normal, seed_plane=self.plane, rng=rng,
            **self.options,
        )
        if res.ok and res.inlier_fraction >= self.min_inlier_fraction:
            self.plane = res.plane
        else:
            self.failed += 1
            self.plane = None
        return res
