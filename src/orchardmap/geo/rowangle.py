"""Tree-row bearing from the heading histogram (paper §2.2.1), refined below the bin width.

The vehicle drives along the alleys, in both directions, so headings are folded modulo 180°.
The paper takes the histogram's peak bin (its 0.25° error is one bin). Here the peak bin only
selects the samples: the estimate is the axial (doubled-angle) circular mean of the samples
within ``refine_halfwidth_deg`` of the peak, which is unbiased for symmetric heading noise and
free of the bin grid.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from orchardmap.errors import InputError

__all__ = ["RowAngle", "row_angle_from_headings", "row_angle_from_passes", "axial_difference_deg"]


@dataclass(frozen=True)
class RowAngle:
    """A row-bearing estimate.

    Attributes
    ----------
    row_angle_deg : float
        Row bearing, degrees clockwise from north, in [0, 180).
    peak_bin_deg : float
        Centre of the histogram's peak bin (the paper's estimate), degrees.
    samples : int
        Heading samples that entered the histogram.
    samples_used : int
        Samples within the refinement window around the peak.
    spread_deg : float
        Axial standard deviation of the used samples, degrees.
    stderr_deg : float
        Standard error of the estimate (spread / sqrt(used)), degrees.
    method : str
        ``"histogram"`` or ``"given"``.
    """

    row_angle_deg: float
    peak_bin_deg: float
    samples: int
    samples_used: int
    spread_deg: float
    stderr_deg: float
    method: str = "histogram"

    def to_dict(self) -> dict:
        return asdict(self)


def axial_difference_deg(a_deg, b_deg):
    """Signed difference ``a − b`` of two axial angles (mod 180°), in [−90, 90) degrees."""
    return (np.asarray(a_deg, dtype=np.float64) - b_deg + 90.0) % 180.0 - 90.0


def row_angle_from_headings(
    heading_deg,
    *,
    bin_deg: float = 0.5,
    refine_halfwidth_deg: float = 3.0,
    weights=None,
) -> RowAngle:
    """Row bearing from vehicle headings.

    Parameters
    ----------
    heading_deg : array_like, shape (N,)
        Vehicle headings, degrees clockwise from north, already restricted to moving,
        RTK-fixed samples. NaNs are ignored.
    bin_deg : float
        Histogram bin width, degrees (the peak search resolution).
    refine_halfwidth_deg : float
        Samples within this axial distance of the peak bin centre are averaged.
    weights : array_like, shape (N,), optional
        Per-sample weights (e.g. distance travelled); default equal.

    Returns
    -------
    RowAngle

    Raises
    ------
    InputError
        No finite heading samples.
    """
    h = np.asarray(heading_deg, dtype=np.float64)
    w = np.ones_like(h) if weights is None else np.asarray(weights, dtype=np.float64)
    ok = np.isfinite(h) & np.isfinite(w) & (w > 0)
    h, w = h[ok] % 180.0, w[ok]
    if h.size == 0:
        raise InputError("no moving RTK-fixed heading samples to estimate the row angle from")
    nbins = max(1, int(round(180.0 / bin_deg)))
    width = 180.0 / nbins
    counts = np.bincount(
        np.minimum((h / width).astype(np.int64), nbins - 1), weights=w, minlength=nbins
    )
    # smooth circularly over three bins so a peak split across a bin edge is still found
    smooth = counts + 0.5 * (np.roll(counts, 1) + np.roll(counts, -1))
    peak = (int(np.argmax(smooth)) + 0.5) * width
    # two rounds: the mean of the window, then the window re-centred on that mean
    est = peak
    for _ in range(2):
        d = axial_difference_deg(h, est)
        near = np.abs(d) <= refine_halfwidth_deg
        if not np.any(near):
            break
        two = np.deg2rad(2.0 * h[near])
        mean2 = np.arctan2(np.sum(w[near] * np.sin(two)), np.sum(w[near] * np.cos(two)))
        est = float(np.rad2deg(mean2) / 2.0) % 180.0
    d = axial_difference_deg(h[near], est)
    used = int(np.count_nonzero(near))
    spread = float(np.sqrt(np.average(d**2, weights=w[near]))) if used else float("nan")
    return RowAngle(
        row_angle_deg=est,
        peak_bin_deg=peak,
        samples=int(h.size),
        samples_used=used,
        spread_deg=spread,
        stderr_deg=spread / np.sqrt(max(used, 1)),
    )


def row_angle_from_passes(enu_m, pass_id, *, min_points: int = 20) -> RowAngle:
    """Row bearing from the driven lines: one direction shared by every pass (total least squares).

    Each pass's positions are centred on their mean; the principal axis of the pooled scatter
    is the common direction. The autosteer's wobble and the heading sensor's noise and bias do
    not enter; the RTK positions' centimetre noise over tens of metres of pass does, negligibly.

    Parameters
    ----------
    enu_m : ndarray, shape (M, 2) or (M, 3)
        Antenna positions, ENU metres.
    pass_id : ndarray, shape (M,)
        Pass of each position (0 = none).
    min_points : int
        Passes with fewer positions are left out.

    Raises
    ------
    InputError
        No pass with enough positions.
    """
    xy = np.asarray(enu_m, dtype=np.float64)[:, :2]
    pid = np.asarray(pass_id)
    s = np.zeros((2, 2))
    used = 0
    passes_used = 0
    for p in np.unique(pid[pid > 0]):  # one iteration per pass
        q = xy[pid == p]
        if q.shape[0] < min_points:
            continue
        c = q - q.mean(axis=0)
        s += c.T @ c
        used += q.shape[0]
        passes_used += 1
    if used == 0:
        raise InputError("no pass long enough to fit the row direction")
    w, v = np.linalg.eigh(s)
    d = v[:, -1]
    est = float(np.rad2deg(np.arctan2(d[0], d[1]))) % 180.0
    # spread across the rows vs along them, as an angle: the fit's own uncertainty
    spread = float(np.rad2deg(np.sqrt(max(w[0], 0.0) / max(w[1], 1e-12))))
    return RowAngle(
        row_angle_deg=est,
        peak_bin_deg=float("nan"),
        samples=int(used),
        samples_used=passes_used,
        spread_deg=spread,
        stderr_deg=spread / np.sqrt(max(used, 1)),
        method="passes",
    )
