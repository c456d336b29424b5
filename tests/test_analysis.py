"""Analysis on synthetic configurations with known answers (fast)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from porenet.analysis import (
    PAPER_FIT_A,
    PAPER_FIT_B,
    angle_bin_edges,
    angle_histogram,
    bootstrap_inverse_log,
    contact_number,
    delta_sensitivity,
    fit_inverse_log,
    histogram_peaks,
    inverse_log_model,
    mean_histogram,
    pair_angles,
    peak_uncertainty,
    porosity,
    range_flatness,
    standard_error,
    touching_pairs,
)
from porenet.errors import InputError

D = 30e-6
BIG_LX = 1.0  # a period much larger than the lattices: no periodic effects
HALF_BIN = 2.5  # 36 bins of 5 degrees


def rotate(p: np.ndarray, theta_deg: float) -> np.ndarray:
    t = math.radians(theta_deg)
    r = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
    return p @ r.T


def square_lattice(n: int, spacing: float = D) -> np.ndarray:
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    return np.column_stack([i.ravel(), j.ravel()]).astype(float) * spacing


def triangular_lattice(n: int, spacing: float = D) -> np.ndarray:
    return np.array(
        [
            ((i + 0.5 * (j % 2)) * spacing, j * spacing * math.sqrt(3) / 2)
            for j in range(n)
            for i in range(n)
        ]
    )


def circ_dist(a: float, b: float, period: float = 180.0) -> float:
    x = (a - b) % period
    return min(x, period - x)


def assert_peak_set(found, expected, tol=HALF_BIN + 1e-9, period=180.0):
    found = list(found)
    assert len(found) == len(expected), (found, expected)
    for e in expected:
        assert min(circ_dist(f, e, period) for f in found) <= tol, (found, expected)


def lattice_peaks(pos, delta=0.01, **kw):
    pairs = touching_pairs(pos, D, BIG_LX, delta)
    ang = pair_angles(pos, pairs, BIG_LX)
    return pairs, histogram_peaks(mean_histogram([ang], 36), **kw)


# ------------------------------------------------------------------ lattices with known angles


@pytest.mark.parametrize("theta", [0.0, 20.0, 37.0, 70.0, 100.0, 160.0])
def test_rotated_square_lattice_unfolded(theta):
    pairs, peaks = lattice_peaks(rotate(square_lattice(10), theta), fold=False)
    assert pairs.shape == (2 * 10 * 9, 2)  # nearest neighbours only, diagonals (√2 d) excluded
    assert_peak_set(peaks.angles, [theta % 180, (theta + 90) % 180])


@pytest.mark.parametrize(("theta", "expected"), [(20.0, [20, 70]), (0.0, [0, 90]), (45.0, [45])])
def test_rotated_square_lattice_folded(theta, expected):
    _, peaks = lattice_peaks(rotate(square_lattice(10), theta))
    assert peaks.folded
    assert np.all((peaks.angles >= 0) & (peaks.angles <= 90))
    assert_peak_set(peaks.angles, expected)


@settings(max_examples=40, deadline=None)
@given(st.floats(0.0, 180.0, exclude_max=True))
def test_rotated_square_lattice_any_angle(theta):
    _, peaks = lattice_peaks(rotate(square_lattice(6), theta), fold=False)
    assert_peak_set(peaks.angles, [theta % 180, (theta + 90) % 180])


@pytest.mark.parametrize("theta", [0.0, 10.0, 33.0])
def test_rotated_triangular_lattice(theta):
    pairs, peaks = lattice_peaks(rotate(triangular_lattice(10), theta), fold=False)
    assert_peak_set(peaks.angles, [theta, theta + 60, theta + 120])
    n = 10
    assert pairs.shape[0] == (n - 1) * n + 2 * (n - 1) * n - (n - 1)  # rows + zig-zag bonds


def test_triangular_lattice_folded_0_60():
    _, peaks = lattice_peaks(triangular_lattice(10))
    assert_peak_set(peaks.angles, [0, 60])  # 120 folds onto 60


def test_centred_bins_put_0_and_90_on_bin_centres():
    edges = angle_bin_edges(36)
    assert edges[0] == pytest.approx(-2.5) and edges[-1] == pytest.approx(177.5)
    counts, _ = angle_histogram([0.0, 179.99, 90.0, 1e-15, 180.0 - 1e-13], 36)
    assert counts.sum() == 5
    assert counts[0] == 4 and counts[18] == 1
    counts, edges = angle_histogram([0.0, 90.0, 179.9], 36, centred=False)
    assert edges[0] == 0 and edges[-1] == 180 and counts.sum() == 3


# ------------------------------------------------------------------ touching pairs


def brute_pairs(pos, d, lx, delta):
    out = []
    cut = d * (1 + delta)
    for i in range(len(pos)):
        for j in range(i + 1, len(pos)):
            dx = pos[j, 0] - pos[i, 0]
            dx -= lx * round(dx / lx)
            if math.hypot(dx, pos[j, 1] - pos[i, 1]) <= cut:
                out.append((i, j))
    return np.array(out, dtype=int).reshape(-1, 2)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.integers(2, 60), st.floats(0.0, 0.2))
def test_touching_pairs_matches_brute_force(seed, n, delta):
    rng = np.random.default_rng(seed)
    lx = 8 * D
    pos = np.column_stack([rng.uniform(-lx, 2 * lx, n), rng.uniform(0, 5 * D, n)])
    got = touching_pairs(pos, D, lx, delta)
    ref = brute_pairs(pos, D, lx, delta)
    # pairs within rounding of the threshold may differ; there are none in random data
    np.testing.assert_array_equal(got, ref)


def test_periodic_wrap_pair_counted_once_with_right_angle():
    lx = 10 * D
    pos = np.array([[0.2 * D, 0.0], [lx - 0.8 * D, 0.0]])
    pairs = touching_pairs(pos, D, lx, 0.0)
    np.testing.assert_array_equal(pairs, [[0, 1]])
    assert pair_angles(pos, pairs, lx)[0] == pytest.approx(0.0, abs=1e-9)
    # a pair at 120° across the boundary (j up and to the left of i, left image wraps)
    c, s = math.cos(math.radians(120)), math.sin(math.radians(120))
    pos = np.array([[0.1 * D, 0.0], [(0.1 * D + c * D) % lx, s * D]])
    pairs = touching_pairs(pos, D, lx, 1e-6)
    assert pairs.shape == (1, 2)
    assert pair_angles(pos, pairs, lx)[0] == pytest.approx(120.0, abs=1e-9)


def test_periodic_square_lattice_pairs_once_and_contact_number():
    n = 5
    pos = square_lattice(n)
    lx = n * D
    pairs = touching_pairs(pos, D, lx, 0.01)
    assert pairs.shape[0] == n * n + n * (n - 1)  # x bonds incl. the wrap, y bonds
    assert len({tuple(p) for p in pairs}) == pairs.shape[0]
    assert np.all(pairs[:, 0] < pairs[:, 1])
    # shifting every grain in x (and wrapping) gives the same pairs
    shifted = pos + np.array([0.37 * D, 0.0])
    np.testing.assert_array_equal(touching_pairs(shifted, D, lx, 0.01), pairs)
    ang = pair_angles(pos, pairs, lx)
    assert set(np.round(ang, 9)) == {0.0, 90.0}
    assert contact_number(pos, D, lx * 7, 0.01) == pytest.approx(2 * 2 * n * (n - 1) / n**2)


@pytest.mark.parametrize("direction", [(1.0, 0.0), (0.0, 1.0), (0.6, 0.8)])
def test_delta_threshold(direction):
    delta = 0.05
    u = np.array(direction)
    for factor, expected in ((1.0, 1), (1 - 1e-9, 1), (1 + 1e-9, 0)):
        r = D * (1 + delta) * factor
        pos = np.array([[1e-4, 1e-4], [1e-4, 1e-4]]) + np.array([[0, 0], r * u])
        assert touching_pairs(pos, D, BIG_LX, delta).shape[0] == expected, factor


def test_touching_pairs_errors():
    pos = square_lattice(2)
    with pytest.raises(InputError, match="lx/2"):
        touching_pairs(pos, D, 2 * D, 0.01)
    with pytest.raises(InputError, match="delta"):
        touching_pairs(pos, D, BIG_LX, -0.1)
    with pytest.raises(InputError, match="shape"):
        touching_pairs(np.zeros((3, 3)), D, BIG_LX)
    with pytest.raises(InputError):
        pair_angles(pos, [[0, 9]], BIG_LX)
    assert touching_pairs(pos[:1], D, BIG_LX).shape == (0, 2)
    assert pair_angles(pos, np.empty((0, 2), int), BIG_LX).shape == (0,)


def test_pair_angles_symmetric_in_order_and_in_range():
    rng = np.random.default_rng(3)
    pos = rng.uniform(0, 20 * D, size=(40, 2))
    pairs = np.array([(i, j) for i in range(40) for j in range(i + 1, 40)])
    a = pair_angles(pos, pairs, 20 * D)
    b = pair_angles(pos, pairs[:, ::-1], 20 * D)
    assert np.all((a >= 0) & (a < 180))
    d = np.abs(a - b)
    assert np.all(np.minimum(d, 180 - d) < 1e-9)


def test_porosity_formula():
    lx, ly = 40 * 1.1 * D, 40 * 1.1 * D
    pos = np.zeros((1600, 2))
    expected = 1 - 1600 * (math.pi * D**3 / 6) / (lx * ly * D)
    assert porosity(pos, D, lx, ly) == pytest.approx(expected)


# ------------------------------------------------------------------ statistics and peaks


def test_mean_histogram_statistics():
    a1 = [10.0, 10.0, 50.0]
    a2 = [10.0, 50.0, 50.0, 50.0, 50.0]
    s = mean_histogram([a1, a2], 18)  # 10° bins centred on 0, 10, ...
    k10, k50 = 1, 5
    assert s.mean[k10] == pytest.approx(1.5) and s.mean[k50] == pytest.approx(2.5)
    assert s.std_error[k10] == pytest.approx(np.std([2, 1], ddof=1) / math.sqrt(2))
    np.testing.assert_array_equal(s.total_pairs, [3, 5])
    assert s.counts_per_realization.shape == (2, 18)
    np.testing.assert_allclose((s.density_mean * s.widths).sum(), 1.0)
    assert s.density_mean[k50] == pytest.approx(0.5 * (1 / 3 + 4 / 5) / 10)
    one = mean_histogram([a1], 18)
    assert np.all(np.isnan(one.std_error)) and one.n_realizations == 1


def test_peaks_robust_to_noise():
    rng = np.random.default_rng(7)
    reals = []
    for _ in range(5):
        peaks = np.concatenate([rng.normal(60, 8, 150), rng.normal(120, 8, 150)])
        reals.append(np.mod(np.concatenate([peaks, rng.uniform(0, 180, 200)]), 180))
    s = mean_histogram(reals, 36)
    p = histogram_peaks(s, max_peaks=2)
    assert abs(p.angles[0] - 60) < 3
    pu = histogram_peaks(s, fold=False, max_peaks=2)
    assert_peak_set(pu.angles, [60, 120], tol=3)
    # no spurious peaks from the noise above 10 % prominence
    assert histogram_peaks(s, fold=False).angles.size == 2
    # density gives the same location
    assert abs(histogram_peaks(s, density=True).angles[0] - 60) < 3


def test_peak_bootstrap_uncertainty():
    rng = np.random.default_rng(8)
    reals = [
        np.mod(np.concatenate([rng.normal(60, 8, 100), rng.normal(120, 8, 100)]), 180)
        for _ in range(5)
    ]
    s = mean_histogram(reals, 36)
    u = peak_uncertainty(s, n_boot=100, seed=1, max_peaks=1)
    assert u.angles.shape == (1,) and abs(u.angles[0] - 60) < 3
    assert 0 < u.rms[0] < 3 and u.detection_rate[0] == 1.0
    u1 = peak_uncertainty(mean_histogram(reals[:1], 36))
    assert np.all(np.isnan(u1.rms))


def test_uncentred_bins_in_mean_histogram():
    s = mean_histogram([[10.0, 20.0]], 18, centred=False)
    assert s.edges[0] == 0 and s.edges[-1] == 180 and s.mean[1] == 1 and s.mean[2] == 1


def test_flat_histogram_has_no_peaks_and_bad_bins_rejected():
    s = mean_histogram([np.arange(0, 180, 1.0)], 36)
    assert histogram_peaks(s).angles.size == 0
    with pytest.raises(InputError, match="period"):
        histogram_peaks(mean_histogram([[10.0]], np.linspace(0, 90, 10)))
    with pytest.raises(InputError, match="equal"):
        histogram_peaks(mean_histogram([[10.0]], [0, 10, 30, 180]))


def test_delta_sensitivity_table():
    pos = rotate(square_lattice(8, spacing=1.02 * D), 20.0)
    table = delta_sensitivity([pos, pos + 1e-5], D, BIG_LX, [0.01, 0.03, 0.5], 36)
    r0, r1, r2 = table.rows
    assert r0.mean_pairs == 0 and r0.peak_angles == ()
    assert r1.mean_pairs == 2 * 8 * 7 and r1.std_error_pairs == 0
    assert_peak_set(r1.peak_angles, [20, 70])
    assert r2.mean_pairs == 2 * 8 * 7 + 2 * 7 * 7  # diagonals (√2·1.02 d < 1.5 d) now touch
    md = table.to_markdown()
    assert md.count("\n") == 4 and "| 0.03 |" in md


# ------------------------------------------------------------------ κ/κ0 = (a + b ln φ)^-1

PHI = np.array([0.57, 0.60, 0.63, 0.66, 0.69, 0.71, 0.74, 0.77, 0.80])


@pytest.mark.parametrize("method", ["linear", "nonlinear"])
def test_fit_exact_on_noiseless_data(method):
    k = inverse_log_model(PHI, PAPER_FIT_A, PAPER_FIT_B)
    f = fit_inverse_log(PHI, k, method=method)
    assert f.a == pytest.approx(PAPER_FIT_A, abs=1e-9)
    assert f.b == pytest.approx(PAPER_FIT_B, abs=1e-9)
    assert f.a_err < 1e-8 and f.b_err < 1e-8
    assert np.max(np.abs(f.residuals)) < 1e-9
    assert f.phi_divergence == pytest.approx(math.exp(-PAPER_FIT_A / PAPER_FIT_B))
    assert f.phi_divergence == pytest.approx(0.8123, abs=1e-4)
    np.testing.assert_allclose(f(PHI), k)


@pytest.mark.parametrize("method", ["linear", "nonlinear"])
def test_fit_uncertainties_cover_truth(method):
    a, b = -0.15, -1.0  # diverges at exp(-0.15) = 0.86 > max(PHI)
    rng = np.random.default_rng(11)
    truth = inverse_log_model(PHI, a, b)
    sigma = 0.03 * truth
    inside_a = inside_b = 0
    trials = 300
    for _ in range(trials):
        k = truth + sigma * rng.standard_normal(PHI.size)
        f = fit_inverse_log(PHI, k, sigma, method=method)
        assert abs(f.a - a) < 5 * f.a_err and abs(f.b - b) < 5 * f.b_err
        inside_a += abs(f.a - a) <= f.a_err
        inside_b += abs(f.b - b) <= f.b_err
    # 1σ intervals should hold the truth ~68 % of the time
    assert 0.58 < inside_a / trials < 0.78
    assert 0.58 < inside_b / trials < 0.78


def test_fit_unweighted_scales_covariance_and_divergence_error():
    rng = np.random.default_rng(5)
    k = inverse_log_model(PHI, -0.21, -1.01) * (1 + 0.02 * rng.standard_normal(PHI.size))
    f = fit_inverse_log(PHI, k)
    assert not f.absolute_sigma and f.n == PHI.size
    assert abs(f.a + 0.21) < 4 * f.a_err and abs(f.b + 1.01) < 4 * f.b_err
    assert 0 < f.phi_divergence_err < 0.05
    assert f.cov.shape == (2, 2) and f.cov[0, 1] == pytest.approx(f.cov[1, 0])


def test_fit_errors():
    with pytest.raises(InputError, match="porosity"):
        fit_inverse_log([0.5, 1.2], [1.0, 2.0])
    with pytest.raises(InputError, match="kappa_ratio"):
        fit_inverse_log([0.5, 0.6], [1.0, -2.0])
    with pytest.raises(InputError, match="at least 2"):
        fit_inverse_log([0.5], [1.0])
    with pytest.raises(InputError, match="sigma"):
        fit_inverse_log([0.5, 0.6], [1.0, 2.0], [0.1, 0.0])
    two = fit_inverse_log([0.5, 0.6], [1.0, 2.0])
    assert math.isnan(two.a_err)  # no degrees of freedom for a scaled covariance


def test_standard_error_of_the_mean():
    x = [1.0, 2.0, 4.0, 7.0]
    assert standard_error(x) == pytest.approx(np.std(x, ddof=1) / 2.0, rel=1e-15)
    assert standard_error(np.array([[1.0, 3.0]])) == pytest.approx(np.sqrt(2.0) / np.sqrt(2.0))
    assert math.isnan(standard_error([5.0])) and math.isnan(standard_error([]))
    assert standard_error([2.5, 2.5, 2.5]) == 0.0


def test_bootstrap_of_identical_realizations_has_no_spread():
    k = inverse_log_model(PHI, PAPER_FIT_A, PAPER_FIT_B)
    boot = bootstrap_inverse_log(PHI, [np.full(5, v) for v in k], sigma=0.01 * k, replicates=50)
    assert boot.a_std < 1e-9 and boot.b_std < 1e-9 and boot.phi_divergence_std < 1e-9
    lo, hi = boot.phi_divergence_interval
    assert lo == pytest.approx(math.exp(-PAPER_FIT_A / PAPER_FIT_B)) == pytest.approx(hi)
    assert boot.dropped == 0 and boot.replicates == 50


def test_bootstrap_spread_matches_the_fit_error_of_the_means():
    # five realizations per porosity scattered about the model: the bootstrap's spread of a,
    # b and the divergence porosity is the fit's own error of the means, up to the bootstrap's
    # (n-1)/n bias in the variance and the sampling noise of five realizations
    a, b = -0.15, -1.0
    truth = inverse_log_model(PHI, a, b)
    rng = np.random.default_rng(3)
    ratios = []
    for _ in range(4):
        samples = [t * (1.0 + 0.05 * rng.standard_normal(5)) for t in truth]
        means = np.array([x.mean() for x in samples])
        se = np.array([x.std(ddof=1) / np.sqrt(5) for x in samples])
        fit = fit_inverse_log(PHI, means, se)
        boot = bootstrap_inverse_log(PHI, samples, replicates=400, seed=1)
        ratios.append(
            [
                boot.a_std / fit.a_err,
                boot.b_std / fit.b_err,
                boot.phi_divergence_std / fit.phi_divergence_err,
            ]
        )
        lo, hi = boot.phi_divergence_interval
        assert lo < fit.phi_divergence < hi
    r = np.mean(ratios, axis=0)
    assert np.all((0.6 < r) & (r < 1.2)), r


def test_bootstrap_is_deterministic_and_checks_its_input():
    k = inverse_log_model(PHI, -0.15, -1.0)
    samples = [v * np.array([0.97, 1.0, 1.04]) for v in k]
    one = bootstrap_inverse_log(PHI, samples, replicates=20, seed=4)
    assert one == bootstrap_inverse_log(PHI, samples, replicates=20, seed=4)
    with pytest.raises(InputError, match="at least 2"):
        bootstrap_inverse_log(PHI[:2], [[1.0], [2.0, 2.1]])
    with pytest.raises(InputError, match="sample sets"):
        bootstrap_inverse_log(PHI, samples[:-1])
    with pytest.raises(InputError, match="replicates"):
        bootstrap_inverse_log(PHI, samples, replicates=5)
    with pytest.raises(InputError, match="sigma"):
        bootstrap_inverse_log(PHI[:1], [[1.0, 1.0]])


# --------------------------------------------------------------------------------------------
# flatness of N(α) over a range (the paper's φ = 0.80 statement)


def test_range_flatness_of_uniform_angles_is_consistent_with_noise():
    rng = np.random.default_rng(3)
    stats = mean_histogram([rng.uniform(0.0, 180.0, 4000) for _ in range(5)], bins=36)
    fl = range_flatness(stats, 50.0, 130.0)
    assert fl.bins == 17  # centres 50, 55, ..., 130
    assert fl.uniform_fraction == pytest.approx(85.0 / 180.0)
    assert fl.fraction == pytest.approx(fl.uniform_fraction, abs=4 * fl.fraction_se + 1e-3)
    assert fl.p_value > 1e-3
    assert 0.3 < fl.spread / fl.noise < 3.0


def test_range_flatness_detects_a_peak_inside_the_range():
    rng = np.random.default_rng(4)
    arrays = [np.mod(rng.normal(90.0, 15.0, 4000), 180.0) for _ in range(5)]
    fl = range_flatness(mean_histogram(arrays, bins=36), 50.0, 130.0)
    assert fl.p_value < 1e-6
    assert fl.spread > 5 * fl.noise
    assert fl.max_over_min > 3.0
    assert fl.fraction > 2 * fl.uniform_fraction


def test_range_flatness_with_one_realization_has_no_test():
    stats = mean_histogram([np.linspace(0.0, 179.0, 360)], bins=36)
    fl = range_flatness(stats, 50.0, 130.0)
    assert np.isnan(fl.p_value) and np.isnan(fl.noise)
    assert fl.spread == pytest.approx(0.0, abs=0.2)


@pytest.mark.parametrize("lo, hi", [(-1.0, 90.0), (100.0, 90.0), (50.0, 181.0), (51.0, 54.0)])
def test_range_flatness_refuses_bad_ranges(lo, hi):
    stats = mean_histogram([np.linspace(0.0, 179.0, 360)] * 2, bins=36)
    with pytest.raises(InputError):
        range_flatness(stats, lo, hi)
