"""Analysis of grain configurations: touching pairs, angle histograms, κ(φ) fit (SI units).

Everything here is a pure function of arrays; results are frozen dataclasses. Conventions:

* ``positions`` is an (N, 2) float64 array of grain centres in metres; every grain has the same
  diameter ``d`` (m). x is periodic with period ``lx`` (m); y is bounded (the flow runs along −y).
* Angles are in degrees. The angle α of a pair is the angle between the line joining the two
  centres and the x axis (orthogonal to the flow), taken modulo 180°, so α ∈ [0°, 180°):
  α = 0° is a pair side by side across the flow, α = 90° a pair aligned with the flow.
  The periodic minimum image is used in x.
* A pair "touches" when its periodic centre distance is ≤ d·(1 + δ). In the simulation grains
  in contact sit at a distance d (up to the 1e-9·d overlap tolerance), so δ only decides how
  close a *near* contact must be to count; :func:`delta_sensitivity` tabulates its effect.

Statistics over realizations (Section III of the paper, Fig. 7): :func:`mean_histogram` averages
N(α) over realizations and gives standard errors of the mean (sample standard deviation with
ddof = 1 divided by √R). :func:`histogram_peaks` locates the main maxima of the averaged profile
after a circular Gaussian smoothing (α is periodic with period 180°) and, by default, folds the
profile with the symmetry α ↔ 180° − α (the flow is symmetric under x → −x).

The permeability fit κ/κ0 = (a + b ln φ)⁻¹ (Fig. 8) is :func:`fit_inverse_log`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import curve_fit
from scipy.signal import find_peaks
from scipy.spatial import cKDTree

from porenet.errors import InputError, require, require_range
from porenet.params import area_fraction, slab_porosity

__all__ = [
    "relative_drift",
    "DEFAULT_DELTA",
    "DEFAULT_SMOOTH_DEG",
    "DeltaRow",
    "DeltaSensitivity",
    "HistogramPeaks",
    "HistogramStats",
    "InverseLogBootstrap",
    "InverseLogFit",
    "PAPER_FIT_A",
    "PAPER_FIT_B",
    "PeakUncertainty",
    "RangeFlatness",
    "THRESHOLD_RTOL",
    "angle_bin_edges",
    "angle_histogram",
    "bootstrap_inverse_log",
    "contact_number",
    "delta_sensitivity",
    "fit_inverse_log",
    "histogram_peaks",
    "histogram_stats_from_counts",
    "inverse_log_model",
    "mean_histogram",
    "pair_angles",
    "peak_uncertainty",
    "porosity",
    "porosity_area_fraction",
    "range_flatness",
    "standard_error",
    "touching_pairs",
]

#: default relative touching tolerance δ (pairs with distance ≤ d·(1 + δ) touch)
DEFAULT_DELTA = 0.01
#: relative slack added to the threshold d·(1 + δ) so that a pair exactly at it is not lost to
#: rounding in the distance computation
THRESHOLD_RTOL = 1e-12
#: default standard deviation (degrees) of the circular Gaussian smoothing in histogram_peaks
DEFAULT_SMOOTH_DEG = 5.0
#: the paper's fit κ/κ0 = (a + b ln φ)⁻¹ (Fig. 8 caption)
PAPER_FIT_A = -0.21
PAPER_FIT_B = -1.01


# --------------------------------------------------------------------------------------------
# validation helpers
# --------------------------------------------------------------------------------------------


def _as_positions(positions: ArrayLike) -> NDArray[np.float64]:
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != 2:
        raise InputError(f"positions must have shape (N, 2); got {pos.shape}")
    require(bool(np.all(np.isfinite(pos))), "positions must be finite (found NaN or inf)")
    return pos


def _check_box(diameter: float, lx: float) -> None:
    require_range("diameter", float(diameter), 0.0, None, low_open=True, unit="m")
    require_range("lx", float(lx), 0.0, None, low_open=True, unit="m")


# --------------------------------------------------------------------------------------------
# touching pairs and their angles
# --------------------------------------------------------------------------------------------


def touching_pairs(
    positions: ArrayLike, diameter: float, lx: float, delta: float = DEFAULT_DELTA
) -> NDArray[np.intp]:
    """Pairs (i, j), i < j, of grains whose periodic centre distance is ≤ d·(1 + δ).

    ``positions`` (N, 2) in metres, ``diameter`` d and period ``lx`` in metres, ``delta`` the
    dimensionless tolerance δ ≥ 0. The x coordinate is periodic (minimum image), y is not.
    Each pair is listed once, also when it touches across the periodic boundary. The threshold
    carries a relative slack of :data:`THRESHOLD_RTOL` so that a pair exactly at d·(1 + δ) counts.

    Uses :class:`scipy.spatial.cKDTree` with ``boxsize = [lx, L]`` where L exceeds the y extent
    by more than twice the cut-off, so that no pair is found through a fictitious y image.
    Returns a (K, 2) integer array sorted lexicographically.
    """
    pos = _as_positions(positions)
    _check_box(diameter, lx)
    require_range("delta", float(delta), 0.0, 1.0)
    cutoff = diameter * (1.0 + delta) * (1.0 + THRESHOLD_RTOL)
    require(
        cutoff < 0.5 * lx,
        f"touching cut-off d·(1+δ) = {cutoff:g} m must be < lx/2 = {0.5 * lx:g} m "
        "(the periodic minimum image would be ambiguous)",
    )
    n = pos.shape[0]
    if n < 2:
        return np.empty((0, 2), dtype=np.intp)
    x = np.mod(pos[:, 0], lx)
    x[x >= lx] = 0.0  # np.mod(-tiny, lx) can round to lx itself
    y = pos[:, 1] - pos[:, 1].min()
    ly_box = 2.0 * (float(y.max()) + 2.0 * cutoff) + 1.0 * diameter
    tree = cKDTree(np.column_stack([x, y]), boxsize=[lx, ly_box])
    pairs = tree.query_pairs(cutoff, output_type="ndarray")
    if pairs.size == 0:
        return np.empty((0, 2), dtype=np.intp)
    pairs = np.sort(pairs.astype(np.intp), axis=1)
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    return pairs[order]


def pair_angles(positions: ArrayLike, pairs: ArrayLike, lx: float) -> NDArray[np.float64]:
    """Angle α (degrees, in [0, 180)) of each pair's centre line against the x axis.

    ``positions`` (N, 2) in metres, ``pairs`` (K, 2) grain indices, ``lx`` the x period (m).
    The x separation uses the periodic minimum image; α = 90° is a pair aligned with the flow.
    """
    pos = _as_positions(positions)
    require_range("lx", float(lx), 0.0, None, low_open=True, unit="m")
    pr = np.asarray(pairs)
    if pr.size == 0:
        return np.empty(0, dtype=np.float64)
    if pr.ndim != 2 or pr.shape[1] != 2:
        raise InputError(f"pairs must have shape (K, 2); got {pr.shape}")
    if not np.issubdtype(pr.dtype, np.integer):
        raise InputError(f"pairs must be integer grain indices; got dtype {pr.dtype}")
    if pr.min() < 0 or pr.max() >= pos.shape[0]:
        raise InputError(f"pair indices must lie in [0, {pos.shape[0] - 1}]")
    d = pos[pr[:, 1]] - pos[pr[:, 0]]
    dx = d[:, 0] - lx * np.round(d[:, 0] / lx)
    alpha = np.degrees(np.arctan2(d[:, 1], dx))
    alpha = np.mod(alpha, 180.0)
    alpha[alpha >= 180.0] = 0.0  # np.mod(-tiny, 180) rounds to 180
    return alpha


def contact_number(
    positions: ArrayLike, diameter: float, lx: float, delta: float = DEFAULT_DELTA
) -> float:
    """Mean number of touching neighbours per grain, 2K/N (dimensionless)."""
    pos = _as_positions(positions)
    if pos.shape[0] == 0:
        return 0.0
    return 2.0 * touching_pairs(pos, diameter, lx, delta).shape[0] / pos.shape[0]


def porosity(positions: ArrayLike, diameter: float, lx: float, ly: float) -> float:
    """Slab porosity φ = 1 − N·(πd³/6)/(Lx·Ly·d) of N grains in an Lx × Ly box (DESIGN §3.1).

    ``ly`` is the distance (m) between the inlet and the outlet line.
    """
    pos = _as_positions(positions)
    _check_box(diameter, lx)
    require_range("ly", float(ly), 0.0, None, low_open=True, unit="m")
    return slab_porosity(pos.shape[0], diameter, lx, ly)


def porosity_area_fraction(positions: ArrayLike, diameter: float, lx: float, ly: float) -> float:
    """2D void fraction 1 − N·πd²/4/(Lx·Ly), reported beside the slab porosity."""
    pos = _as_positions(positions)
    _check_box(diameter, lx)
    require_range("ly", float(ly), 0.0, None, low_open=True, unit="m")
    return 1.0 - area_fraction(pos.shape[0], diameter, lx, ly)


# --------------------------------------------------------------------------------------------
# histograms
# --------------------------------------------------------------------------------------------


def angle_bin_edges(bins: int | ArrayLike = 36, *, centred: bool = True) -> NDArray[np.float64]:
    """Bin edges (degrees) for angle histograms.

    An integer ``bins`` gives that many equal bins of width Δα = 180°/bins. With ``centred``
    (default) bin k is centred on k·Δα: the edges run from −Δα/2 to 180° − Δα/2 and the first bin
    wraps across 0° ≡ 180°, so the special directions 0° (across the flow) and 90° (along it,
    for an even number of bins) fall on bin centres instead of bin edges. Without ``centred`` the
    edges run from 0° to 180°. An array ``bins`` is used as the edges as it is.
    """
    if np.ndim(bins) == 0:
        nb = int(bins)  # type: ignore[arg-type]
        require(nb >= 1 and nb == bins, f"bins = {bins!r} must be a positive integer")
        edges = np.linspace(0.0, 180.0, nb + 1)
        if centred:
            edges -= 0.5 * 180.0 / nb
        return edges
    edges = np.asarray(bins, dtype=np.float64)
    require(
        edges.ndim == 1 and edges.size >= 2 and bool(np.all(np.diff(edges) > 0)),
        "bin edges must be a 1-D strictly increasing array of at least 2 values",
    )
    return edges


def _spans_period(edges: NDArray[np.float64]) -> bool:
    return abs(edges[-1] - edges[0] - 180.0) < 1e-9


def angle_histogram(
    angles: ArrayLike, bins: int | ArrayLike = 36, *, centred: bool = True
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Counts N(α) of ``angles`` (degrees) in ``bins``; returns ``(counts, edges)``.

    ``bins`` and ``centred`` as in :func:`angle_bin_edges`. When the edges span exactly one
    period (180°) the angles are first mapped periodically into [e_0, e_0 + 180°), so every
    angle is counted once; bins are half-open [e_k, e_{k+1}). Otherwise as
    :func:`numpy.histogram` (angles outside the edges are not counted).
    """
    edges = angle_bin_edges(bins, centred=centred)
    a = np.asarray(angles, dtype=np.float64).ravel()
    if _spans_period(edges):
        e0 = edges[0]
        a = e0 + np.mod(a - e0, 180.0)
        a = np.where(a >= e0 + 180.0, e0, a)
        ok = a < edges[-1]  # rounding: a value just below e0 + 180 that np.histogram would close
        a = np.where(ok, a, e0)
    counts, _ = np.histogram(a, bins=edges)
    return counts.astype(np.float64), edges


@dataclass(frozen=True)
class HistogramStats:
    """N(α) over R realizations (angles in degrees).

    ``mean[k]`` is the mean number of pairs per realization in bin k and ``std_error[k]`` its
    standard error (sample std with ddof = 1 over √R; NaN when R = 1).
    ``density_mean``/``density_std_error`` are the same for the probability density
    p(α) = N_k / (K·Δα_k) (1/degree, integrates to 1 over [0, 180) per realization); a
    realization without pairs has no density and is left out of those two.
    ``counts_per_realization`` is the (R, B) table, ``total_pairs`` the (R,) pair counts.
    """

    edges: NDArray[np.float64]
    centres: NDArray[np.float64]
    mean: NDArray[np.float64]
    std_error: NDArray[np.float64]
    counts_per_realization: NDArray[np.float64]
    density_mean: NDArray[np.float64]
    density_std_error: NDArray[np.float64]
    total_pairs: NDArray[np.float64]

    @property
    def n_realizations(self) -> int:
        return int(self.counts_per_realization.shape[0])

    @property
    def widths(self) -> NDArray[np.float64]:
        return np.diff(self.edges)


def standard_error(values: ArrayLike) -> float:
    """Standard error of the mean of ``values`` (e.g. one quantity over realizations): the
    sample standard deviation (ddof = 1) over √n; NaN for fewer than two values."""
    x = np.asarray(values, dtype=np.float64).ravel()
    if x.size < 2:
        return float("nan")
    return float(x.std(ddof=1) / math.sqrt(x.size))


def _mean_and_se(table: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    r = table.shape[0]
    if r == 0:
        nan = np.full(table.shape[1], np.nan)
        return nan, nan.copy()
    mean = table.mean(axis=0)
    if r == 1:
        return mean, np.full(table.shape[1], np.nan)
    return mean, table.std(axis=0, ddof=1) / math.sqrt(r)


def mean_histogram(
    angle_arrays: Sequence[ArrayLike], bins: int | ArrayLike = 36, *, centred: bool = True
) -> HistogramStats:
    """Average the angle histograms of several realizations (one array of degrees each).

    ``bins`` and ``centred`` as in :func:`angle_bin_edges` (default: 36 bins of 5° centred on
    multiples of 5°, the first wrapping across 0° ≡ 180°).
    """
    require(len(angle_arrays) >= 1, "mean_histogram needs at least one realization")
    edges = angle_bin_edges(bins, centred=centred)
    table = np.vstack([angle_histogram(a, edges)[0] for a in angle_arrays])
    return histogram_stats_from_counts(edges, table)


def histogram_stats_from_counts(edges: ArrayLike, counts: ArrayLike) -> HistogramStats:
    """:class:`HistogramStats` from an (R, B) table of counts per realization and B + 1 edges."""
    edges = np.asarray(edges, dtype=np.float64)
    table = np.atleast_2d(np.asarray(counts, dtype=np.float64))
    require(
        table.ndim == 2 and table.shape[1] == edges.size - 1 and table.shape[0] >= 1,
        f"counts must have shape (R >= 1, {edges.size - 1}); got {table.shape}",
    )
    totals = table.sum(axis=1)
    mean, se = _mean_and_se(table)
    has = totals > 0
    dens = table[has] / (totals[has, None] * np.diff(edges)[None, :])
    dmean, dse = _mean_and_se(dens)
    return HistogramStats(
        edges=edges,
        centres=0.5 * (edges[:-1] + edges[1:]),
        mean=mean,
        std_error=se,
        counts_per_realization=table,
        density_mean=dmean,
        density_std_error=dse,
        total_pairs=totals,
    )


@dataclass(frozen=True)
class HistogramPeaks:
    """Main maxima of an averaged N(α) profile, highest first (angles in degrees).

    ``angles`` are located to sub-bin precision by a parabola through the smoothed profile at
    the maximum bin and its two neighbours; ``heights`` and ``prominences`` are in the units of
    the profile used (counts per realization, or 1/degree for the density); with ``folded`` the
    angles lie in [0, 90] and represent the pair {α, 180° − α}.
    """

    angles: NDArray[np.float64]
    heights: NDArray[np.float64]
    prominences: NDArray[np.float64]
    folded: bool
    smooth_deg: float
    profile: NDArray[np.float64]
    centres: NDArray[np.float64]


def _circular_gaussian(values: NDArray[np.float64], sigma_bins: float) -> NDArray[np.float64]:
    if sigma_bins <= 0.0:
        return values.copy()
    nb = values.size
    half = min(int(math.ceil(4.0 * sigma_bins)), nb)
    k = np.arange(-half, half + 1)
    w = np.exp(-0.5 * (k / sigma_bins) ** 2)
    w /= w.sum()
    out = np.zeros_like(values)
    for kk, ww in zip(k, w, strict=True):
        out += ww * np.roll(values, kk)
    return out


def histogram_peaks(
    stats: HistogramStats,
    *,
    fold: bool = True,
    smooth_deg: float = DEFAULT_SMOOTH_DEG,
    min_prominence: float = 0.1,
    max_peaks: int | None = None,
    density: bool = False,
) -> HistogramPeaks:
    """Locations (degrees) of the main maxima of the averaged angle histogram.

    Method (documented in ``docs/analysis.md``):

    1. take the mean profile (counts per realization, or the density with ``density=True``);
       the bins must be equal and span one period (180°), e.g. :func:`angle_bin_edges`;
    2. smooth it with a circular Gaussian of standard deviation ``smooth_deg`` degrees (α is
       periodic with period 180°; ``smooth_deg = 0`` disables the smoothing);
    3. with ``fold`` symmetrise it, p(α) ← (p(α) + p(180° − α))/2, which needs bins whose
       mirror images are bins (true for both layouts of :func:`angle_bin_edges`);
    4. find the local maxima on the periodic profile whose prominence is at least
       ``min_prominence`` × the profile's maximum (scipy.signal.find_peaks on three periods);
    5. refine each to sub-bin precision with a parabola through its bin and the two neighbours;
       with ``fold`` report α ∈ [0, 90] (the mirror maxima are dropped).

    Returns at most ``max_peaks`` peaks, highest first.
    """
    edges = stats.edges
    widths = np.diff(edges)
    require(
        _spans_period(edges),
        f"histogram_peaks needs bins spanning one period (180 degrees); got "
        f"[{edges[0]:g}, {edges[-1]:g}]",
    )
    require(
        bool(np.allclose(widths, widths[0], rtol=1e-9, atol=0.0)),
        "histogram_peaks needs equal bins",
    )
    require_range("smooth_deg", float(smooth_deg), 0.0, 90.0, unit="deg")
    require_range("min_prominence", float(min_prominence), 0.0, 1.0)
    width = float(widths[0])
    nb = widths.size
    prof = np.array(stats.density_mean if density else stats.mean, dtype=np.float64)
    prof = np.where(np.isfinite(prof), prof, 0.0)
    prof = _circular_gaussian(prof, smooth_deg / width)
    if fold:
        # mirror α → 180° − α maps bin k onto bin (−k − 1 − 2·e0/Δα) mod nb
        shift = 2.0 * edges[0] / width
        require(
            abs(shift - round(shift)) < 1e-6,
            "fold needs bins symmetric about 90 degrees (2·e0/Δα must be an integer)",
        )
        mirror = np.mod(-np.arange(nb) - 1 - int(round(shift)), nb)
        prof = 0.5 * (prof + prof[mirror])
    centres = 0.5 * (edges[:-1] + edges[1:])
    empty = np.empty(0, dtype=np.float64)
    top = float(prof.max()) if nb else 0.0
    if nb < 3 or top <= 0.0 or float(np.ptp(prof)) <= 1e-12 * top:
        return HistogramPeaks(empty, empty, empty, fold, float(smooth_deg), prof, centres)
    tiled = np.concatenate([prof, prof, prof])
    idx, props = find_peaks(tiled, prominence=max(min_prominence * top, 1e-12 * top))
    keep = (idx >= nb) & (idx < 2 * nb)
    idx = idx[keep] - nb
    prom = props["prominences"][keep]
    locs = []
    for i in idx:
        y0, y1, y2 = prof[(i - 1) % nb], prof[i], prof[(i + 1) % nb]
        denom = y0 - 2.0 * y1 + y2
        off = 0.0 if denom >= 0.0 else 0.5 * (y0 - y2) / denom
        off = float(np.clip(off, -0.5, 0.5))
        locs.append(centres[i] + off * width)
    ang = np.mod(np.asarray(locs, dtype=np.float64), 180.0)
    ang[ang >= 180.0 - 1e-9] = 0.0
    heights = prof[idx]
    if fold:
        # represent each mirror pair {α, 180° − α} once, by the angle in [0, 90]
        ang = np.minimum(ang, 180.0 - ang)
        kept: list[int] = []
        for i in np.argsort(-heights, kind="stable"):
            if all(abs(ang[i] - ang[j]) > 1e-6 for j in kept):
                kept.append(int(i))
        sel = np.asarray(kept, dtype=np.intp)
        ang, heights, prom = ang[sel], heights[sel], prom[sel]
    order = np.argsort(-heights, kind="stable")
    if max_peaks is not None:
        order = order[: int(max_peaks)]
    return HistogramPeaks(
        angles=ang[order],
        heights=heights[order],
        prominences=prom[order],
        folded=fold,
        smooth_deg=float(smooth_deg),
        profile=prof,
        centres=centres,
    )


@dataclass(frozen=True)
class PeakUncertainty:
    """Bootstrap spread of the peaks of :func:`histogram_peaks` (degrees).

    ``angles`` are the peaks of the full data; ``rms[i]`` is the root-mean-square angular
    distance between peak i and the nearest peak of a bootstrap resample (resampling whole
    realizations with replacement), counted over the resamples where such a peak lies within
    ``match_window``; ``detection_rate[i]`` is the fraction of resamples where one did.
    """

    angles: NDArray[np.float64]
    rms: NDArray[np.float64]
    detection_rate: NDArray[np.float64]
    n_boot: int
    match_window: float


def _angle_distance(a: NDArray[np.float64], b: float, folded: bool) -> NDArray[np.float64]:
    d = np.abs(np.mod(a - b + 90.0, 180.0) - 90.0)  # circular distance, period 180°
    if folded:  # also the mirror images α → −α and α → 180° − α
        d = np.minimum(d, np.abs(np.mod(a + b + 90.0, 180.0) - 90.0))
    return d


def peak_uncertainty(
    stats: HistogramStats,
    *,
    n_boot: int = 400,
    seed: int = 0,
    match_window: float = 15.0,
    **peak_options: object,
) -> PeakUncertainty:
    """Bootstrap the realizations to estimate how well each histogram peak is located.

    ``peak_options`` are passed to :func:`histogram_peaks`. With R realizations there are only
    C(2R − 1, R) distinct resamples (126 for R = 5), so the spread is a rough guide; with R = 1
    it is NaN. ``seed`` seeds the :class:`numpy.random.Generator`.
    """
    require(n_boot >= 1, f"n_boot = {n_boot} is out of range: allowed [1, inf)")
    ref = histogram_peaks(stats, **peak_options)  # type: ignore[arg-type]
    r = stats.n_realizations
    k = ref.angles.size
    if r < 2 or k == 0:
        nan = np.full(k, np.nan)
        return PeakUncertainty(ref.angles, nan, nan.copy(), 0, float(match_window))
    rng = np.random.default_rng(seed)
    sq = np.zeros(k)
    hits = np.zeros(k)
    for _ in range(n_boot):
        rows = rng.integers(0, r, size=r)
        boot = histogram_stats_from_counts(stats.edges, stats.counts_per_realization[rows])
        found = histogram_peaks(boot, **peak_options).angles  # type: ignore[arg-type]
        if found.size == 0:
            continue
        for i, a in enumerate(ref.angles):
            d = float(_angle_distance(found, float(a), ref.folded).min())
            if d <= match_window:
                sq[i] += d * d
                hits[i] += 1
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.where(hits > 0, np.sqrt(sq / np.maximum(hits, 1)), np.nan)
    return PeakUncertainty(ref.angles, rms, hits / n_boot, int(n_boot), float(match_window))


@dataclass(frozen=True)
class RangeFlatness:
    """How uniform N(α) is over the bins whose centres lie in [lo, hi] (degrees).

    ``fraction`` is the mean fraction of a realization's pairs in those bins (± ``fraction_se``)
    and ``uniform_fraction`` the same for α uniform on [0°, 180°). ``spread`` is the standard
    deviation over the range's bins of the mean counts, relative to their mean;
    ``noise`` is the root-mean-square standard error of those bins relative to the same mean,
    the spread that scatter between realizations alone would give a flat profile.
    ``chi2_reduced`` (``dof`` = bins − 1) and ``p_value`` test the hypothesis that the mean
    counts are equal over the range, each bin weighted by its standard error; NaN with one
    realization. ``max_over_min`` is the ratio of the largest to the smallest bin mean.
    """

    lo: float
    hi: float
    bins: int
    fraction: float
    fraction_se: float
    uniform_fraction: float
    spread: float
    noise: float
    max_over_min: float
    chi2_reduced: float
    dof: int
    p_value: float


def range_flatness(stats: HistogramStats, lo: float, hi: float) -> RangeFlatness:
    """Test whether the averaged histogram is flat over [lo, hi] degrees (see
    :class:`RangeFlatness`); the paper describes N(α) at φ = 0.80 as flat from 50° to 130°."""
    from scipy.stats import chi2 as chi2_dist

    require_range("lo", float(lo), 0.0, 180.0, unit="deg")
    require_range("hi", float(hi), float(lo), 180.0, unit="deg")
    inside = (stats.centres >= lo) & (stats.centres <= hi)
    k = int(inside.sum())
    require(k >= 2, f"range [{lo:g}, {hi:g}] deg holds {k} bin centre(s); at least 2 needed")
    m = stats.mean[inside]
    se = stats.std_error[inside]
    level = float(m.mean())
    totals = stats.total_pairs
    frac_r = stats.counts_per_realization[:, inside].sum(axis=1)[totals > 0] / totals[totals > 0]
    frac, frac_se = _mean_and_se(frac_r[:, None])
    width = float(np.sum(stats.widths[inside]))
    nan = float("nan")
    if level <= 0.0:
        return RangeFlatness(
            float(lo), float(hi), k, 0.0, nan, width / 180.0, nan, nan, nan, nan, k - 1, nan
        )
    if np.all(np.isfinite(se)) and np.all(se > 0.0):
        w = 1.0 / se**2
        mw = float(np.sum(w * m) / np.sum(w))
        chi2 = float(np.sum(w * (m - mw) ** 2))
        chi2_red, p = chi2 / (k - 1), float(chi2_dist.sf(chi2, k - 1))
    else:
        chi2_red = p = nan
    return RangeFlatness(
        lo=float(lo),
        hi=float(hi),
        bins=k,
        fraction=float(frac[0]),
        fraction_se=float(frac_se[0]),
        uniform_fraction=width / 180.0,
        spread=float(m.std(ddof=1) / level),
        noise=float(np.sqrt(np.mean(se**2)) / level),
        max_over_min=float(m.max() / m.min()) if m.min() > 0 else float("inf"),
        chi2_reduced=chi2_red,
        dof=k - 1,
        p_value=p,
    )


# --------------------------------------------------------------------------------------------
# sensitivity to the touching tolerance
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DeltaRow:
    """One δ of :func:`delta_sensitivity` (pairs per realization, angles in degrees)."""

    delta: float
    mean_pairs: float
    std_error_pairs: float
    contact_number: float
    peak_angles: tuple[float, ...]
    peak_heights: tuple[float, ...]
    stats: HistogramStats


@dataclass(frozen=True)
class DeltaSensitivity:
    """Table of peak positions and pair counts against the touching tolerance δ."""

    rows: tuple[DeltaRow, ...]

    def to_markdown(self) -> str:
        """A Markdown table: δ, pairs per realization ± s.e., contact number, peaks (°)."""
        lines = [
            "| δ | pairs / realization | contact number 2K/N | peaks α (°) |",
            "| ---: | ---: | ---: | :--- |",
        ]
        for r in self.rows:
            se = "" if not np.isfinite(r.std_error_pairs) else f" ± {r.std_error_pairs:.1f}"
            peaks = ", ".join(f"{a:.1f}" for a in r.peak_angles) or "—"
            lines.append(
                f"| {r.delta:g} | {r.mean_pairs:.1f}{se} | {r.contact_number:.3f} | {peaks} |"
            )
        return "\n".join(lines)


def delta_sensitivity(
    positions_list: Sequence[ArrayLike],
    diameter: float,
    lx: float,
    deltas: Sequence[float],
    bins: int | ArrayLike = 36,
    *,
    fold: bool = True,
    smooth_deg: float = DEFAULT_SMOOTH_DEG,
    min_prominence: float = 0.1,
    max_peaks: int | None = 3,
) -> DeltaSensitivity:
    """Histogram peaks and pair counts for several touching tolerances δ.

    ``positions_list`` holds one (N, 2) array (m) per realization, all with the same ``diameter``
    and period ``lx`` (m). For each δ the angle histograms are averaged over the realizations
    (:func:`mean_histogram`) and their peaks located (:func:`histogram_peaks` with the given
    options).
    """
    require(len(positions_list) >= 1, "delta_sensitivity needs at least one realization")
    require(len(deltas) >= 1, "delta_sensitivity needs at least one delta")
    pos_list = [_as_positions(p) for p in positions_list]
    rows = []
    for delta in deltas:
        angle_arrays = []
        counts = []
        cn = []
        for pos in pos_list:
            pairs = touching_pairs(pos, diameter, lx, delta)
            angle_arrays.append(pair_angles(pos, pairs, lx))
            counts.append(pairs.shape[0])
            cn.append(2.0 * pairs.shape[0] / pos.shape[0] if pos.shape[0] else 0.0)
        stats = mean_histogram(angle_arrays, bins)
        peaks = histogram_peaks(
            stats,
            fold=fold,
            smooth_deg=smooth_deg,
            min_prominence=min_prominence,
            max_peaks=max_peaks,
        )
        c = np.asarray(counts, dtype=np.float64)
        se = standard_error(c)
        rows.append(
            DeltaRow(
                delta=float(delta),
                mean_pairs=float(c.mean()),
                std_error_pairs=se,
                contact_number=float(np.mean(cn)),
                peak_angles=tuple(float(a) for a in peaks.angles),
                peak_heights=tuple(float(h) for h in peaks.heights),
                stats=stats,
            )
        )
    return DeltaSensitivity(rows=tuple(rows))


# --------------------------------------------------------------------------------------------
# κ/κ0 = (a + b ln φ)^-1
# --------------------------------------------------------------------------------------------


def relative_drift(values: ArrayLike, fraction: float) -> float:
    """Relative change of a time series over its last ``fraction`` of samples: v[-1]/v[k] − 1.

    Tells a transient from a steady state (e.g. κ_macro/κ0 per step); NaN for fewer than
    two samples in that window.
    """
    v = np.asarray(values, dtype=np.float64).ravel()
    if not 0.0 < fraction <= 1.0:
        raise InputError(f"fraction = {fraction!r} is out of range: allowed (0, 1]")
    k = int(np.floor((1.0 - fraction) * v.size))
    if v.size - k < 2:
        return float("nan")
    return float(v[-1] / v[k] - 1.0)


def inverse_log_model(phi: ArrayLike, a: float, b: float) -> NDArray[np.float64]:
    """κ/κ0 = 1 / (a + b ln φ) (dimensionless), the paper's Fig. 8 form."""
    return 1.0 / (a + b * np.log(np.asarray(phi, dtype=np.float64)))


@dataclass(frozen=True)
class InverseLogFit:
    """Fit of κ/κ0 = (a + b ln φ)⁻¹.

    ``a_err``/``b_err`` are standard errors (square roots of the diagonal of ``cov``);
    ``residuals`` are κ/κ0 − model in κ space; ``phi_divergence`` = exp(−a/b) is the porosity
    where the model diverges, ``phi_divergence_err`` its first-order (delta-method) error.
    ``chi2_reduced`` is Σ(r/σ)²/(n − 2) with the σ used in the fit (σ = 1 when none was given).
    ``method`` is "linear" or "nonlinear", ``absolute_sigma`` tells whether ``cov`` was scaled.
    """

    a: float
    b: float
    a_err: float
    b_err: float
    cov: NDArray[np.float64]
    residuals: NDArray[np.float64]
    phi_divergence: float
    phi_divergence_err: float
    chi2_reduced: float
    method: str
    absolute_sigma: bool
    n: int

    def __call__(self, phi: ArrayLike) -> NDArray[np.float64]:
        """The fitted κ/κ0 at porosity ``phi``."""
        return inverse_log_model(phi, self.a, self.b)


def fit_inverse_log(
    phi: ArrayLike,
    kappa_ratio: ArrayLike,
    sigma: ArrayLike | None = None,
    *,
    method: Literal["linear", "nonlinear"] = "linear",
    absolute_sigma: bool | None = None,
) -> InverseLogFit:
    """Fit κ/κ0 = (a + b ln φ)⁻¹ to measured ``kappa_ratio`` at porosities ``phi``.

    ``sigma`` are the standard errors of ``kappa_ratio`` (same units, dimensionless).

    * ``method="linear"`` (default): weighted linear least squares on y = κ0/κ = a + b ln φ,
      with the errors propagated to first order, σ_y = σ/κ². Closed form; exact for noiseless
      data. Its weights are exact for small relative errors.
    * ``method="nonlinear"``: :func:`scipy.optimize.curve_fit` in κ space (Levenberg–Marquardt),
      started from the linear solution; preferable when the relative errors are large.

    The covariance is the inverse normal matrix. With ``absolute_sigma`` (default: True when
    ``sigma`` is given) it is used as it is: ``sigma`` are taken as true standard deviations.
    Otherwise (always when ``sigma`` is None) it is scaled by the reduced χ² of the residuals, as
    curve_fit does by default. Needs n ≥ 2 points (n ≥ 3 for a scaled covariance, else NaN).
    """
    p = np.asarray(phi, dtype=np.float64).ravel()
    k = np.asarray(kappa_ratio, dtype=np.float64).ravel()
    require(p.size == k.size, f"phi ({p.size}) and kappa_ratio ({k.size}) differ in length")
    require(p.size >= 2, f"fit_inverse_log needs at least 2 points; got {p.size}")
    require(bool(np.all(np.isfinite(p)) and np.all(np.isfinite(k))), "phi, kappa must be finite")
    bad = ~((p > 0) & (p < 1))
    require(not bad.any(), f"porosity {p[bad][:1]} is out of range: allowed (0, 1)")
    bad = ~(k > 0)
    require(not bad.any(), f"kappa_ratio {k[bad][:1]} is out of range: allowed (0, inf)")
    if sigma is None:
        s = None
        absolute = False
    else:
        s = np.broadcast_to(np.asarray(sigma, dtype=np.float64).ravel(), k.shape).copy()
        bad = ~(np.isfinite(s) & (s > 0))
        require(not bad.any(), f"sigma {s[bad][:1]} is out of range: allowed (0, inf)")
        absolute = True if absolute_sigma is None else bool(absolute_sigma)
    require(method in ("linear", "nonlinear"), f"method = {method!r}: allowed linear, nonlinear")
    n = p.size
    lnp = np.log(p)
    design = np.column_stack([np.ones(n), lnp])
    y = 1.0 / k
    sy = np.ones(n) if s is None else s / k**2
    aw = design / sy[:, None]
    coef, *_ = np.linalg.lstsq(aw, y / sy, rcond=None)
    a, b = float(coef[0]), float(coef[1])
    cov = np.linalg.inv(aw.T @ aw)
    if method == "linear":
        r_fit = (y - design @ coef) / sy
    else:
        popt, pcov = curve_fit(
            inverse_log_model,
            p,
            k,
            p0=[a, b],
            sigma=s,
            absolute_sigma=True,
            maxfev=10000,
        )
        a, b = float(popt[0]), float(popt[1])
        cov = np.asarray(pcov, dtype=np.float64)
        r_fit = (k - inverse_log_model(p, a, b)) / (1.0 if s is None else s)
    dof = n - 2
    chi2r = float(np.sum(r_fit**2) / dof) if dof > 0 else float("nan")
    if not absolute:
        cov = cov * chi2r if dof > 0 else np.full((2, 2), np.nan)
    a_err, b_err = (float(math.sqrt(v)) if v >= 0 else float("nan") for v in np.diag(cov))
    if b != 0.0:
        phid = math.exp(-a / b)
        grad = np.array([-1.0 / b, a / b**2]) * phid
        var = float(grad @ cov @ grad)
        phid_err = math.sqrt(var) if var >= 0 else float("nan")
    else:
        phid, phid_err = float("inf"), float("nan")
    return InverseLogFit(
        a=a,
        b=b,
        a_err=a_err,
        b_err=b_err,
        cov=cov,
        residuals=k - inverse_log_model(p, a, b),
        phi_divergence=phid,
        phi_divergence_err=phid_err,
        chi2_reduced=chi2r,
        method=method,
        absolute_sigma=absolute,
        n=n,
    )


@dataclass(frozen=True)
class InverseLogBootstrap:
    """Spread of the fit (a + b ln φ)⁻¹ over resampled realizations.

    ``replicates`` fits, each to the per-porosity means of realizations drawn with replacement
    (as many as there are at each porosity). ``*_std``: standard deviation over the replicates;
    ``*_interval``: their central 68 % (16th and 84th percentiles). ``phi_divergence`` is
    exp(−a/b) of each replicate; replicates with b = 0 are dropped (``dropped``)."""

    replicates: int
    a_std: float
    b_std: float
    phi_divergence_std: float
    a_interval: tuple[float, float]
    b_interval: tuple[float, float]
    phi_divergence_interval: tuple[float, float]
    dropped: int


def bootstrap_inverse_log(
    phi: ArrayLike,
    samples: Sequence[ArrayLike],
    sigma: ArrayLike | None = None,
    *,
    replicates: int = 2000,
    seed: int = 0,
) -> InverseLogBootstrap:
    """Bootstrap over realizations of the weighted linear fit of :func:`fit_inverse_log`.

    ``samples[i]``: the κ/κ0 of every realization at porosity ``phi[i]`` (at least two each).
    Each replicate draws, at every porosity independently, as many realizations as there are,
    with replacement, and fits their means with the weights ``sigma`` (default: the standard
    errors of the original means), kept fixed so that a replicate that drew one realization
    several times does not get an infinite weight. The spread says how much the fit moves
    with the realizations' scatter alone; unlike the χ²-scaled errors it does not grow when
    the form misfits the means. Deterministic for a given ``seed``."""
    p = np.asarray(phi, dtype=np.float64).ravel()
    require(len(samples) == p.size, f"{len(samples)} sample sets for {p.size} porosities")
    require(
        isinstance(replicates, int) and replicates >= 10,
        f"replicates = {replicates!r}: allowed integers >= 10",
    )
    ks = [np.asarray(k, dtype=np.float64).ravel() for k in samples]
    for ph, k in zip(p, ks, strict=True):
        require(k.size >= 2, f"porosity {ph:g} has {k.size} realization(s): at least 2 needed")
    if sigma is None:
        sig = np.array([standard_error(k) for k in ks])
    else:
        sig = np.broadcast_to(np.asarray(sigma, dtype=np.float64).ravel(), p.shape).copy()
    require(
        bool(np.all(np.isfinite(sig)) and np.all(sig > 0)),
        f"sigma {sig} is out of range: allowed (0, inf) at every porosity",
    )
    rng = np.random.default_rng(seed)
    draws = np.empty((replicates, p.size))
    for i, k in enumerate(ks):
        draws[:, i] = k[rng.integers(0, k.size, size=(replicates, k.size))].mean(axis=1)
    a = np.empty(replicates)
    b = np.empty(replicates)
    for r in range(replicates):
        f = fit_inverse_log(p, draws[r], sig, absolute_sigma=True)
        a[r], b[r] = f.a, f.b
    ok = b != 0.0
    phid = np.exp(-a[ok] / b[ok])

    def interval(x: np.ndarray) -> tuple[float, float]:
        lo, hi = np.percentile(x, [16.0, 84.0])
        return float(lo), float(hi)

    return InverseLogBootstrap(
        replicates=replicates,
        a_std=float(a.std(ddof=1)),
        b_std=float(b.std(ddof=1)),
        phi_divergence_std=float(phid.std(ddof=1)),
        a_interval=interval(a),
        b_interval=interval(b),
        phi_divergence_interval=interval(phid),
        dropped=int((~ok).sum()),
    )
