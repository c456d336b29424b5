"""PNG figures of configurations and results, in the style of the paper's Figs. 5–8.

Every function takes data and an output path, draws on its own
:class:`matplotlib.figure.Figure` with the Agg canvas (no pyplot, no global state, safe in
worker processes and without a display), writes the PNG atomically (a temporary file in the
same directory, then :func:`os.replace`) and returns the path. Inputs are SI: positions and
diameters in metres (axes are labelled in µm), angles in degrees.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import EllipseCollection, LineCollection
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure
from numpy.typing import ArrayLike

from porenet.analysis import (
    PAPER_FIT_A,
    PAPER_FIT_B,
    HistogramStats,
    InverseLogFit,
    histogram_peaks,
)
from porenet.errors import InputError, require
from porenet.io import atomic_open

__all__ = [
    "draw_grains",
    "draw_lines",
    "fit_band",
    "marked_peak_angles",
    "plot_configuration",
    "plot_histograms",
    "plot_kappa_vs_porosity",
    "plot_permeability_curve",
    "save_figure_atomic",
]

_UM = 1e6  # metres → micrometres for axis labels


def _new_figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_figure_atomic(fig: Figure, path: str | os.PathLike[str], dpi: float = 150) -> Path:
    """Write ``fig`` as PNG to ``path`` via a temporary file and a rename; return the path.

    The parent directory is created if needed. On failure the temporary file is removed and the
    previous content of ``path`` (if any) is left untouched.
    """
    with atomic_open(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=dpi)
    return Path(path)


# --------------------------------------------------------------------------------------------
# Fig. 6: a configuration
# --------------------------------------------------------------------------------------------


def _periodic_copies(x: np.ndarray, reach: float, lx: float) -> list[float]:
    """Shifts (0, ±lx) under which something spanning x ± reach is visible in [0, lx]."""
    shifts = [0.0]
    if np.any(x - reach < 0.0):
        shifts.append(lx)
    if np.any(x + reach > lx):
        shifts.append(-lx)
    return shifts


def draw_grains(ax, positions: np.ndarray, diameter: float, lx: float) -> list:
    """Grains (N, 2 positions in m, x in [0, lx)) as circles to scale on ``ax`` (axes in µm);
    those crossing x = 0 or x = lx are drawn again at their periodic image. Returns the
    collections added (one per periodic copy)."""
    x, y = positions[:, 0], positions[:, 1]
    r = 0.5 * diameter
    added = []
    for s in _periodic_copies(x, r, lx):
        off = np.column_stack([x + s, y])
        # keep only grains that are (partly) visible in this copy
        vis = (off[:, 0] + r > 0.0) & (off[:, 0] - r < lx)
        if not np.any(vis):
            continue
        ec = EllipseCollection(
            widths=diameter * _UM,
            heights=diameter * _UM,
            angles=0.0,
            units="xy",
            offsets=off[vis] * _UM,
            offset_transform=ax.transData,
            facecolors="#c8a165",
            edgecolors="#5a4320",
            linewidths=0.3,
            alpha=0.85,
            zorder=2,
        )
        ax.add_collection(ec)
        added.append(ec)
    return added


def draw_lines(ax, y_bounds: tuple[float, float], lx: float) -> None:
    """The outlet and inlet lines (y in m, either order) dashed across [0, lx], labelled."""
    y0, y1 = sorted(float(v) for v in y_bounds)
    for yy, lab in ((y1, "inlet"), (y0, "outlet")):
        ax.axhline(yy * _UM, color="tab:blue", ls="--", lw=0.8, zorder=4)
        ax.text(lx * _UM, yy * _UM, f" {lab}", va="center", ha="left", fontsize=7)


def plot_configuration(
    path: str | os.PathLike[str],
    positions: ArrayLike,
    diameter: float,
    lx: float,
    ly_bounds: tuple[float, float],
    throat_segments: ArrayLike | None = None,
    throat_values: ArrayLike | None = None,
    title: str | None = None,
    *,
    value_label: str = "|Q| (m³/s)",
    cmap: str = "viridis",
    dpi: float = 150,
    width_in: float = 7.0,
) -> Path:
    """Grains as circles to scale, optional throats coloured by |value| on a log scale.

    ``positions`` (N, 2) and ``diameter`` in metres; x is periodic with period ``lx`` (grains
    are wrapped into [0, lx) and those crossing x = 0 or x = lx are drawn a second time at their
    periodic image; the view is clipped to [0, lx]). ``ly_bounds`` are the y of the
    outlet and inlet lines (m, either order), drawn dashed. ``throat_segments`` is (E, 2, 2)
    segment end points (m), ``throat_values`` an (E,) array (e.g. Q in m³/s); segments that
    leave [0, lx] are also drawn shifted by ±lx. Throats are drawn above the grains so the flow
    stays visible in dense packings; zero (or non-finite) values are drawn grey.
    """
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != 2:
        raise InputError(f"positions must have shape (N, 2); got {pos.shape}")
    require(diameter > 0 and lx > 0, "diameter and lx must be > 0")
    y0, y1 = sorted(float(v) for v in ly_bounds)
    x = np.mod(pos[:, 0], lx)
    y = pos[:, 1]
    r = 0.5 * diameter
    pad = 0.6 * diameter
    ylo = min(y0, float(y.min(initial=y0)) - r) - pad
    yhi = max(y1, float(y.max(initial=y1)) + r) + pad
    aspect = (yhi - ylo) / lx
    has_bar = throat_segments is not None and throat_values is not None
    ax_w = width_in - (1.5 if has_bar else 0.6)  # room for the colour bar and the labels
    fig = _new_figure(width_in, max(2.5, min(3.0 * width_in, ax_w * aspect + 0.9)))
    ax = fig.add_subplot()
    if throat_segments is not None:
        seg = np.asarray(throat_segments, dtype=np.float64)
        if seg.ndim != 3 or seg.shape[1:] != (2, 2):
            raise InputError(f"throat_segments must have shape (E, 2, 2); got {seg.shape}")
        vals = None
        if throat_values is not None:
            vals = np.abs(np.asarray(throat_values, dtype=np.float64).ravel())
            require(vals.size == seg.shape[0], "throat_values must have one value per segment")
        all_seg, all_val = [], []
        sx = seg[:, :, 0]
        for shift in (0.0, lx, -lx):
            sel = (
                np.ones(seg.shape[0], dtype=bool)
                if shift == 0.0
                else ((sx + shift).max(axis=1) > 0.0) & ((sx + shift).min(axis=1) < lx)
            )
            if shift != 0.0:
                sel &= (sx.min(axis=1) < 0.0) | (sx.max(axis=1) > lx)
            if np.any(sel):
                s = seg[sel].copy()
                s[:, :, 0] += shift
                all_seg.append(s)
                if vals is not None:
                    all_val.append(vals[sel])
        segs = np.concatenate(all_seg) if all_seg else np.empty((0, 2, 2))
        if vals is None:
            lc = LineCollection(segs * _UM, colors="0.3", linewidths=0.6, zorder=3)
            ax.add_collection(lc)
        else:
            v = np.concatenate(all_val) if all_val else np.empty(0)
            pos_v = v[np.isfinite(v) & (v > 0)]
            zero = ~(np.isfinite(v) & (v > 0))
            if np.any(zero):
                ax.add_collection(
                    LineCollection(segs[zero] * _UM, colors="0.6", linewidths=0.5, zorder=3)
                )
            if pos_v.size:
                vmin, vmax = float(pos_v.min()), float(pos_v.max())
                if vmax <= vmin:
                    vmin, vmax = vmin / 2.0, vmax * 2.0
                lc = LineCollection(
                    segs[~zero] * _UM,
                    cmap=cmap,
                    norm=LogNorm(vmin=vmin, vmax=vmax),
                    linewidths=1.0,
                    zorder=3,
                )
                lc.set_array(v[~zero])
                ax.add_collection(lc)
                fig.colorbar(lc, ax=ax, label=value_label, shrink=0.8)
    draw_grains(ax, np.column_stack([x, y]), diameter, lx)
    draw_lines(ax, (y0, y1), lx)
    ax.set_xlim(0.0, lx * _UM)
    ax.set_ylim(ylo * _UM, yhi * _UM)
    ax.set_aspect("equal")
    ax.set_xlabel("x (µm), periodic")
    ax.set_ylabel("y (µm), flow ↓")
    if title:
        ax.set_title(title)
    return save_figure_atomic(fig, path, dpi)


# --------------------------------------------------------------------------------------------
# Fig. 7: angle histograms
# --------------------------------------------------------------------------------------------


def plot_histograms(
    path: str | os.PathLike[str],
    stats_by_porosity: Mapping[float, HistogramStats],
    paper_peaks: Mapping[float, Sequence[float]] | None = None,
    *,
    interior: Mapping[float, HistogramStats] | None = None,
    paper_ranges: Mapping[float, tuple[float, float]] | None = None,
    density: bool = False,
    show_peaks: bool = True,
    peak_kwargs: Mapping[str, object] | None = None,
    dpi: float = 150,
) -> Path:
    """One panel per porosity: mean N(α) per realization with standard-error bars.

    ``stats_by_porosity`` maps φ to :class:`~porenet.analysis.HistogramStats`; with
    ``density`` the probability density (1/degree) is drawn instead of counts. The maxima found
    by :func:`~porenet.analysis.histogram_peaks` (options ``peak_kwargs``; folded, as the
    report's tables, and marked at α and 180° − α: :func:`marked_peak_angles`) are drawn as
    red dotted lines; ``paper_peaks`` maps φ to the
    angles the paper reports (e.g. ``{0.57: [25, 90, 155], 0.71: [60, 120]}``), drawn as grey
    dashed lines, and ``paper_ranges`` maps φ to a range (lo, hi) in degrees it describes (e.g.
    the flat 50°–130° at φ = 0.80), shaded grey. ``interior`` (same porosities) adds a second
    set of panels below, for the pairs away from the inlet and outlet lines.
    """
    require(len(stats_by_porosity) >= 1, "plot_histograms needs at least one porosity")
    phis = sorted(stats_by_porosity)
    if interior is not None:
        require(
            sorted(interior) == phis,
            f"interior histograms are for porosities {sorted(interior)}; expected {phis}",
        )
    sets = [(stats_by_porosity, "")] + (
        [(interior, "pairs > 2d from the lines")] if interior is not None else []
    )
    n = len(phis)
    cols, rows = min(n, 3), (n + 2) // 3
    fig = _new_figure(4.2 * cols, 3.2 * rows * len(sets))
    axes = fig.subplots(rows * len(sets), cols, squeeze=False)
    letters = iter("abcdefghijklmnopqrstuvwxyz")
    for s_i, (stats, note) in enumerate(sets):
        block = axes[s_i * rows : (s_i + 1) * rows].ravel()
        for ax in block[n:]:
            ax.set_visible(False)
        for ax, phi in zip(block, phis, strict=False):
            title = f"({next(letters)}) φ = {phi:.2f}, R = {stats[phi].n_realizations}"
            _histogram_panel(
                ax,
                stats[phi],
                title + (f"\n{note}" if note else ""),
                (paper_peaks or {}).get(phi),
                (paper_ranges or {}).get(phi),
                density=density,
                show_peaks=show_peaks,
                peak_kwargs=peak_kwargs,
            )
    return save_figure_atomic(fig, path, dpi)


def marked_peak_angles(
    st: HistogramStats, *, density: bool = False, peak_kwargs: Mapping[str, object] | None = None
) -> list[float]:
    """The angles (degrees, in [0, 180]) at which a histogram panel marks our peaks: those of
    :func:`~porenet.analysis.histogram_peaks` with ``peak_kwargs`` (by default folded, as the
    report's tables give them) and, for folded peaks, their mirrors 180° − α, so that the
    figure shows the tables' peaks on the whole axis (a peak at 0° or 90° is one line, or
    both ends of the axis)."""
    pk = dict(peak_kwargs or {})
    angles = [float(a) for a in histogram_peaks(st, density=density, **pk).angles]  # type: ignore[arg-type]
    if pk.get("fold", True):
        angles += [180.0 - a for a in angles]
    return sorted({round(a, 9) for a in angles})


def _histogram_panel(
    ax: Axes,
    st: HistogramStats,
    title: str,
    paper_peaks: Sequence[float] | None,
    paper_range: tuple[float, float] | None,
    *,
    density: bool,
    show_peaks: bool,
    peak_kwargs: Mapping[str, object] | None,
) -> None:
    mean = st.density_mean if density else st.mean
    err = st.density_std_error if density else st.std_error
    err = np.where(np.isfinite(err), err, 0.0)
    centres, widths = st.centres, np.diff(st.edges)
    if st.edges[0] < 0.0 and abs(st.edges[-1] - st.edges[0] - 180.0) < 1e-9:
        # the bin centred on 0° wraps across 0° ≡ 180°: draw it at both ends
        centres = np.append(centres, centres[0] + 180.0)
        widths = np.append(widths, widths[0])
        mean = np.append(mean, mean[0])
        err = np.append(err, err[0])
    ax.bar(
        centres,
        mean,
        width=widths * 0.9,
        color="#7aa6c2",
        edgecolor="#2b5d7d",
        linewidth=0.5,
        yerr=err,
        error_kw={"elinewidth": 0.8, "capsize": 1.5, "ecolor": "k"},
    )
    if show_peaks:
        try:
            marks = marked_peak_angles(st, density=density, peak_kwargs=peak_kwargs)
        except InputError:
            marks = []
        for i, a in enumerate(marks):
            ax.axvline(a, color="tab:red", ls=":", lw=1.2, label="our peaks" if i == 0 else None)
    for i, a in enumerate(paper_peaks or ()):
        ax.axvline(a, color="0.4", ls="--", lw=1.0, label="paper" if i == 0 else None)
    if paper_range is not None:
        ax.axvspan(*paper_range, color="0.5", alpha=0.15, lw=0, label="paper: flat")
    ax.set_xlim(0, 180)
    ax.set_xticks(np.arange(0, 181, 30))
    ax.set_xlabel("α (degrees)")
    ax.set_ylabel("p(α) (1/degree)" if density else "N(α) per realization")
    ax.set_title(title, fontsize=9)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="upper right")


# --------------------------------------------------------------------------------------------
# Fig. 8: κ/κ0 against φ
# --------------------------------------------------------------------------------------------


def _fit_grid(a: float, b: float, lo: float, hi: float, points: int = 400) -> np.ndarray | None:
    """φ from ``lo`` to ``hi``, or to just below the divergence exp(−a/b) of
    (a + b ln φ)⁻¹ where that comes first; None when nothing is left."""
    top = hi
    if b < 0:  # the model diverges at exp(-a/b) from below
        top = min(hi, float(np.exp(-a / b)) - 1e-3)
    if top <= lo:
        return None
    return np.linspace(lo, top, points)


def fit_band(
    fit: InverseLogFit, lo: float, hi: float, points: int = 400
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(φ, lower, upper) of the fitted κ/κ0 = (a + b ln φ)⁻¹ on [lo, hi] up to just below its
    divergence: the ± 1 s.e. interval of y = κ0/κ = a + b ln φ, whose standard error
    s = √(gᵀ C g), g = (1, ln φ), follows exactly from the fit's covariance C of (a, b) (y is
    linear in them), mapped through the monotone κ = 1/y: lower = 1/(y + s), upper = 1/(y − s),
    +inf where y ≤ s (the band reaches the divergence). With Gaussian errors of a, b these are
    the 16th and 84th percentiles of κ. None without a finite covariance or where the curve
    has no positive part."""
    cov = np.asarray(fit.cov, dtype=np.float64)
    if cov.shape != (2, 2) or not np.all(np.isfinite(cov)):
        return None
    xs = _fit_grid(fit.a, fit.b, lo, hi, points)
    if xs is None:
        return None
    g = np.column_stack([np.ones_like(xs), np.log(xs)])
    y = g @ np.array([fit.a, fit.b])
    keep = y > 0
    if not keep.any():
        return None
    xs, g, y = xs[keep], g[keep], y[keep]
    s = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", g, cov, g), 0.0))
    upper = np.where(y > s, 1.0 / np.where(y > s, y - s, 1.0), np.inf)  # (no division by 0)
    return xs, 1.0 / (y + s), upper


def plot_kappa_vs_porosity(
    path: str | os.PathLike[str],
    phi: ArrayLike,
    kappa_ratio: ArrayLike,
    err: ArrayLike | None,
    fit: InverseLogFit | None,
    *,
    paper_fit: tuple[float, float] | None = (PAPER_FIT_A, PAPER_FIT_B),
    logy: bool = False,
    dpi: float = 150,
) -> Path:
    """κ/κ0 (dimensionless) against porosity with error bars and the fitted (a + b ln φ)⁻¹
    with its ± 1 s.e. band (:func:`fit_band`).

    ``err`` are standard errors of ``kappa_ratio`` (or None). ``paper_fit`` = (a, b) draws the
    paper's curve (dashed) for comparison; None omits it. Curves are drawn up to just below
    their divergence exp(−a/b).
    """
    p = np.asarray(phi, dtype=np.float64).ravel()
    k = np.asarray(kappa_ratio, dtype=np.float64).ravel()
    require(p.size == k.size and p.size >= 1, "phi and kappa_ratio must have the same length ≥ 1")
    e = None if err is None else np.asarray(err, dtype=np.float64).ravel()
    fig = _new_figure(5.0, 3.8)
    ax = fig.add_subplot()
    ax.errorbar(p, k, yerr=e, fmt="o", color="k", ms=4, capsize=2, label="network model")
    lo = float(p.min()) - 0.02
    hi = float(p.max()) + 0.02

    def curve(a: float, b: float, **kw: object) -> None:
        xs = _fit_grid(a, b, lo, hi)
        if xs is None:
            return
        ys = 1.0 / (a + b * np.log(xs))
        ys[ys <= 0] = np.nan
        ax.plot(xs, ys, **kw)  # type: ignore[arg-type]

    if fit is not None:
        curve(
            fit.a,
            fit.b,
            color="tab:red",
            lw=1.5,
            label=(
                f"fit a = {fit.a:.3f} ± {fit.a_err:.3f}, b = {fit.b:.3f} ± {fit.b_err:.3f}"
                f"\nφ_div = {fit.phi_divergence:.3f}"
            ),
        )
        band = fit_band(fit, lo, hi)
        if band is not None:
            xs, low, high = band
            high = np.minimum(high, 1e6 * float(np.nanmax(k)))  # (+inf: up to the divergence)
            ax.fill_between(xs, low, high, color="tab:red", alpha=0.2, lw=0, label="fit ± 1 s.e.")
        if np.isfinite(fit.phi_divergence) and lo < fit.phi_divergence < hi:
            ax.axvline(fit.phi_divergence, color="tab:red", ls=":", lw=0.8)
    if paper_fit is not None:
        curve(
            paper_fit[0],
            paper_fit[1],
            color="0.4",
            ls="--",
            lw=1.2,
            label=f"paper a = {paper_fit[0]:g}, b = {paper_fit[1]:g}",
        )
    if logy:
        ax.set_yscale("log")
    else:
        finite = k[np.isfinite(k)]
        if finite.size:
            top = float(np.max(finite + (0 if e is None else np.nan_to_num(e))))
            ax.set_ylim(0.0, 1.3 * top if top > 0 else 1.0)
    ax.set_xlim(lo, hi)
    ax.set_xlabel("porosity φ")
    ax.set_ylabel("κ / κ0")
    ax.legend(fontsize=7, loc="upper left")
    return save_figure_atomic(fig, path, dpi)


# --------------------------------------------------------------------------------------------
# Fig. 5: the cell permeability curve
# --------------------------------------------------------------------------------------------


def plot_permeability_curve(
    path: str | os.PathLike[str],
    table_w_over_d: ArrayLike,
    kappa_ratio: ArrayLike,
    rel_error: ArrayLike | None,
    polynomial: Callable[[np.ndarray], np.ndarray],
    poly_range: tuple[float, float],
    interpolant: Callable[[np.ndarray], np.ndarray] | None = None,
    *,
    logy: bool = False,
    dpi: float = 150,
) -> Path:
    """κ/κ0 against w/d from the cell study, the quartic fit and an optional interpolant.

    ``rel_error`` are relative error estimates of ``kappa_ratio`` (drawn as ±rel·κ bars).
    ``polynomial`` must be callable (e.g. ``numpy.polynomial.Polynomial`` or ``numpy.poly1d``;
    bare coefficient lists are refused because their order is ambiguous); it is drawn solid on
    ``poly_range`` (where it was fitted) and dotted outside it over the table's range, to show
    where it would be an extrapolation. ``interpolant`` (callable) is drawn dashed.
    """
    w = np.asarray(table_w_over_d, dtype=np.float64).ravel()
    k = np.asarray(kappa_ratio, dtype=np.float64).ravel()
    require(w.size == k.size and w.size >= 1, "w/d and kappa_ratio must have the same length")
    if not callable(polynomial):
        raise InputError(
            "polynomial must be callable (numpy.polynomial.Polynomial or numpy.poly1d); "
            "a coefficient list is ambiguous about its order"
        )
    require(interpolant is None or callable(interpolant), "interpolant must be callable or None")
    plo, phi_ = sorted(float(v) for v in poly_range)
    fig = _new_figure(5.0, 3.8)
    ax = fig.add_subplot()
    yerr = None if rel_error is None else np.abs(np.asarray(rel_error, dtype=np.float64)) * k
    ax.errorbar(w, k, yerr=yerr, fmt="o", ms=4, color="k", capsize=2, label="cell (FEM)")
    lo = min(float(w.min()), plo)
    hi = max(float(w.max()), phi_)
    xs = np.linspace(plo, phi_, 300)
    ax.plot(xs, polynomial(xs), color="tab:red", lw=1.5, label="quartic fit")
    ext_label: str | None = "quartic, extrapolated"
    for a, b in ((lo, plo), (phi_, hi)):
        if b > a:
            xo = np.linspace(a, b, 100)
            ax.plot(xo, polynomial(xo), color="tab:red", lw=1.0, ls=":", label=ext_label)
            ext_label = None
    if interpolant is not None:
        xi = np.linspace(float(w.min()), float(w.max()), 300)
        ax.plot(xi, interpolant(xi), color="tab:blue", lw=1.2, ls="--", label="interpolant")
    ax.axvspan(plo, phi_, color="tab:red", alpha=0.05, lw=0, label="quartic fit range")
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel("w / d")
    ax.set_ylabel("κ / κ0")
    ax.legend(fontsize=8, loc="upper left")
    return save_figure_atomic(fig, path, dpi)
