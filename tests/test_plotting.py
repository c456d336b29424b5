"""Plotting writes non-empty PNGs atomically (fast; Agg canvas, no display)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from matplotlib.figure import Figure

from porenet.analysis import fit_inverse_log, histogram_peaks, inverse_log_model, mean_histogram
from porenet.errors import InputError
from porenet.plotting import (
    fit_band,
    marked_peak_angles,
    plot_configuration,
    plot_histograms,
    plot_kappa_vs_porosity,
    plot_permeability_curve,
)

D = 30e-6
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def assert_png(path, folder):
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC and len(data) > 2000
    assert sorted(p.name for p in folder.iterdir()) == [path.name]  # no temporary files left


def grains(n=40, phi=0.71, seed=0):
    l0 = D * np.sqrt(np.pi / (6 * (1 - phi)))
    i, j = np.meshgrid(np.arange(n), np.arange(n))
    pos = (np.column_stack([i.ravel(), j.ravel()]) + 0.5) * l0
    pos += np.random.default_rng(seed).uniform(-1, 1, pos.shape) * 0.45 * (l0 - D)
    return pos, n * l0, (0.0, n * l0)


def test_plot_configuration_with_throats_1600_grains(tmp_path):
    pos, lx, yb = grains()
    # throats: right and up neighbours, the right one of the last column across the boundary
    n = 40
    idx = np.arange(n * n).reshape(n, n)
    right = np.column_stack([idx.ravel(), np.roll(idx, -1, axis=1).ravel()])
    a, b = pos[right[:, 0]], pos[right[:, 1]].copy()
    b[:, 0] += np.where(b[:, 0] < a[:, 0], lx, 0.0)  # second end at the periodic image
    seg = np.stack([a, b], axis=1)
    q = np.exp(np.random.default_rng(1).normal(-27, 2, seg.shape[0]))
    q[:5] = 0.0  # zero flow is drawn grey, not dropped by the log scale
    out = plot_configuration(tmp_path / "conf.png", pos, D, lx, yb, seg, q, title="φ = 0.71")
    assert out == tmp_path / "conf.png"
    assert_png(out, tmp_path)


def test_plot_configuration_grains_only_and_crossing_grain(tmp_path):
    pos = np.array([[-0.2 * D, 2 * D], [5 * D, 3 * D]])  # the first crosses x = 0
    out = plot_configuration(tmp_path / "sub" / "c.png", pos, D, 10 * D, (0, 6 * D))
    assert_png(out, tmp_path / "sub")
    with pytest.raises(InputError):
        plot_configuration(tmp_path / "x.png", np.zeros((3, 3)), D, 1.0, (0, 1))


def test_plot_histograms(tmp_path):
    rng = np.random.default_rng(2)
    stats = {}
    for phi, centres in ((0.57, [25, 90, 155]), (0.71, [60, 120]), (0.80, [90])):
        reals = [
            np.mod(np.concatenate([rng.normal(c, 8, 80) for c in centres]), 180) for _ in range(5)
        ]
        stats[phi] = mean_histogram(reals, 36)
    out = plot_histograms(tmp_path / "h.png", stats, paper_peaks={0.57: [25, 90, 155]})
    assert_png(out, tmp_path)
    out2 = plot_histograms(tmp_path / "h.png", {0.7: stats[0.71]}, density=True)
    assert_png(out2, tmp_path)  # overwrite in place
    (tmp_path / "two").mkdir()
    out3 = plot_histograms(
        tmp_path / "two" / "h.png", stats, interior=stats, paper_ranges={0.80: (50.0, 130.0)}
    )  # two sets of panels, and the paper's flat range shaded
    assert_png(out3, tmp_path / "two")
    with pytest.raises(InputError, match="interior histograms"):
        plot_histograms(tmp_path / "two" / "h3.png", stats, interior={0.57: stats[0.57]})
    assert_png(out3, tmp_path / "two")


def test_histogram_panels_mark_the_tables_folded_peaks_and_their_mirrors():
    # an asymmetric profile (35° strong, 130° weak): unfolded, its maxima are not mirror pairs
    rng = np.random.default_rng(4)
    reals = [np.concatenate([rng.normal(35, 8, 120), rng.normal(130, 8, 60)]) for _ in range(5)]
    st = mean_histogram([np.mod(r, 180) for r in reals], 36)
    folded = [float(a) for a in histogram_peaks(st).angles]  # what the report's tables give
    unfolded = sorted(float(a) for a in histogram_peaks(st, fold=False).angles)
    marks = marked_peak_angles(st)
    assert marks == pytest.approx(sorted(folded + [180.0 - a for a in folded]))
    assert marks == pytest.approx([180.0 - a for a in reversed(marks)])  # mirror pairs
    assert len(unfolded) == 2 and abs(unfolded[0] + unfolded[1] - 180.0) > 5.0
    assert marked_peak_angles(st, peak_kwargs={"fold": False}) == pytest.approx(unfolded)
    # a peak on the flow direction is one line, not two
    flow = mean_histogram([np.mod(rng.normal(90, 8, 150), 180) for _ in range(5)], 36)
    assert marked_peak_angles(flow) == pytest.approx([float(histogram_peaks(flow).angles[0])])


def test_plot_kappa_vs_porosity(tmp_path):
    phi = np.linspace(0.57, 0.80, 8)
    k = inverse_log_model(phi, -0.21, -1.01) * (1 + 0.02 * np.random.default_rng(3).random(8))
    fit = fit_inverse_log(phi, k, 0.02 * k)
    assert_png(plot_kappa_vs_porosity(tmp_path / "k.png", phi, k, 0.02 * k, fit), tmp_path)
    out = plot_kappa_vs_porosity(tmp_path / "k.png", phi, k, None, None, paper_fit=None, logy=True)
    assert_png(out, tmp_path)


def test_fit_band_is_the_one_sigma_interval_of_the_fitted_curve():
    """The band of the κ/κ0 plot: y = κ0/κ ± √(gᵀCg) by hand at one point, mapped to κ; the
    16th and 84th percentiles of the curve over (a, b) drawn from the fit's covariance; zero
    width for a zero covariance; +inf where the interval reaches the divergence; no band past
    the divergence or without a finite covariance."""
    phi = np.linspace(0.57, 0.80, 9)
    noise = 1 + 0.01 * np.random.default_rng(5).standard_normal(9)
    k = inverse_log_model(phi, -0.21, -1.01) * noise
    fit = fit_inverse_log(phi, k, 0.002 * k)
    xs, low, high = fit_band(fit, 0.55, 0.80)
    assert np.all(low < fit(xs)) and np.all(fit(xs) < high) and np.all(np.isfinite(high))
    i = 123
    g = np.array([1.0, np.log(xs[i])])
    y = fit.a + fit.b * np.log(xs[i])
    s = np.sqrt(g @ fit.cov @ g)
    assert (low[i], high[i]) == (
        pytest.approx(1 / (y + s), rel=1e-12),
        pytest.approx(1 / (y - s), rel=1e-12),
    )
    ab = np.random.default_rng(0).multivariate_normal([fit.a, fit.b], fit.cov, size=400000)
    at = 0.70
    samples = 1.0 / (ab[:, 0] + ab[:, 1] * np.log(at))
    _, lo2, hi2 = fit_band(fit, at, at + 1e-9, points=1)
    p16, p84 = np.percentile(samples, [15.865, 84.135])
    assert (lo2[0], hi2[0]) == (pytest.approx(p16, rel=2e-3), pytest.approx(p84, rel=2e-3))
    _, lo3, hi3 = fit_band(replace(fit, cov=np.zeros((2, 2))), 0.6, 0.7)
    np.testing.assert_array_equal(lo3, hi3)
    wide = replace(fit, cov=1e4 * fit.cov)
    assert np.isinf(fit_band(wide, 0.55, 0.9)[2][-1])  # the interval reaches the divergence
    assert fit_band(replace(fit, cov=np.full((2, 2), np.nan)), 0.6, 0.7) is None
    assert fit_band(fit, 0.83, 0.9) is None  # beyond the divergence


def test_plot_permeability_curve(tmp_path):
    w = np.linspace(1.02, 3.0, 12)
    k = 1 + 3 * (w - 1) ** 2
    poly = np.polynomial.Polynomial.fit(w[w < 1.9], k[w < 1.9], 4)
    out = plot_permeability_curve(
        tmp_path / "p.png",
        w,
        k,
        0.01 * np.ones_like(w),
        poly,
        (1.05, 1.9),
        lambda x: 1 + 3 * (x - 1) ** 2,
    )
    assert_png(out, tmp_path)
    with pytest.raises(InputError, match="callable"):
        plot_permeability_curve(tmp_path / "q.png", w, k, None, [1, 2, 3, 4, 5], (1, 2))


def test_failed_write_leaves_no_temp_and_keeps_old_file(tmp_path, monkeypatch):
    phi = np.array([0.6, 0.7, 0.75])
    k = inverse_log_model(phi, -0.21, -1.01)
    target = tmp_path / "k.png"
    target.write_bytes(b"old")

    def boom(self, *args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(Figure, "savefig", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        plot_kappa_vs_porosity(target, phi, k, None, None)
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["k.png"]
