"""Drag integrator, mean throat velocity, adaptive step and steady-state monitor."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from porenet.dynamics import (
    SteadyStateMonitor,
    adaptive_time_step,
    integrate_drag,
    mean_fluid_velocity,
    relaxation_factor,
    steady_state_measure,
    to_centre_of_mass_frame,
)
from porenet.errors import InputError

D = 30e-6
C = 18e-3 / (2750.0 * D**2)  # drag rate of the paper's grains, ~7.3e3 1/s


def _case(rng, n=50):
    v0 = rng.normal(size=(n, 2)) * 1e-3
    vb = rng.normal(size=(n, 2)) * 1e-3
    nt = rng.integers(0, 9, size=n)
    return v0, vb, nt


def test_mean_fluid_velocity_counts_each_throat_for_both_grains():
    vf = np.array([[1.0, 0.0], [0.0, 2.0], [3.0, 3.0]])
    grains = np.array([[0, 1], [1, 2], [0, 2]])
    vb, n = mean_fluid_velocity(vf, grains, 4)
    assert n.tolist() == [2, 2, 2, 0]
    np.testing.assert_allclose(vb[0], [2.0, 1.5])
    np.testing.assert_allclose(vb[1], [0.5, 1.0])
    np.testing.assert_allclose(vb[2], [1.5, 2.5])
    np.testing.assert_array_equal(vb[3], [0.0, 0.0])
    with pytest.raises(InputError):
        mean_fluid_velocity(vf, grains, 2)


@pytest.mark.parametrize("dt", [1e-6, 1e-4, 1e-3])
def test_integrator_matches_reference_ode(dt):
    rng = np.random.default_rng(1)
    v0, vb, nt = _case(rng, 12)
    dx, v = integrate_drag(v0, vb, nt, C, dt)
    for i in range(len(nt)):
        k = nt[i] * C

        def rhs(_t, y, i=i, k=k):
            return np.concatenate((y[2:], k * (vb[i] - y[2:])))

        sol = solve_ivp(
            rhs,
            (0.0, dt),
            np.concatenate(([0.0, 0.0], v0[i])),
            rtol=1e-12,
            atol=1e-20,
            method="DOP853",
        )
        scale = np.abs(v0[i]).max() + np.abs(vb[i]).max()
        np.testing.assert_allclose(dx[i], sol.y[:2, -1], rtol=0, atol=1e-10 * scale * dt)
        np.testing.assert_allclose(v[i], sol.y[2:, -1], rtol=0, atol=1e-9 * scale)


def test_zero_step_gives_zero_displacement_and_same_velocity():
    rng = np.random.default_rng(2)
    v0, vb, nt = _case(rng)
    dx, v = integrate_drag(v0, vb, nt, C, 0.0)
    assert np.array_equal(dx, np.zeros_like(dx))
    np.testing.assert_array_equal(v, v0)


def test_stiff_limit():
    rng = np.random.default_rng(3)
    v0, vb, _ = _case(rng)
    nt = np.full(len(v0), 6)
    dt = 1.0  # nCΔt ~ 4e4
    dx, v = integrate_drag(v0, vb, nt, C, dt)
    np.testing.assert_array_equal(v, vb)
    expect = vb * dt - (vb - v0) / (nt[:, None] * C)
    np.testing.assert_allclose(dx, expect, rtol=1e-14, atol=1e-18)
    dx_inf, v_inf = integrate_drag(v0, vb, nt, 1e300, 1.0)
    assert np.isfinite(dx_inf).all()
    np.testing.assert_allclose(dx_inf, vb, rtol=1e-14)


def test_small_rate_limit_is_accurate():
    rng = np.random.default_rng(4)
    v0, vb, _ = _case(rng)
    nt = np.full(len(v0), 6)
    for a in (1e-16, 1e-12, 1e-9, 1e-8, 1e-7, 1e-4):
        dt = a / (6 * C)
        dx, v = integrate_drag(v0, vb, nt, C, dt)
        # Taylor: Δx = v0 dt + (v̄ − v0) a dt / 2 − (v̄ − v0) a² dt / 6 + …
        expect = v0 * dt + (vb - v0) * dt * (a / 2 - a * a / 6 + a**3 / 24)
        scale = (np.abs(v0) + np.abs(vb)).max() * dt
        np.testing.assert_allclose(dx, expect, rtol=1e-13, atol=1e-15 * scale)
    # no throats: ballistic
    dx, v = integrate_drag(v0, vb, np.zeros(len(v0), int), C, 1e-3)
    np.testing.assert_allclose(dx, v0 * 1e-3, rtol=1e-15)
    np.testing.assert_array_equal(v, v0)


def test_relaxation_factor_continuous_across_switch():
    a = np.array([0.0, 1e-9, 9.999e-9, 1e-8, 1.0001e-8, 1e-3, 1.0, 50.0, 1e300])
    phi = relaxation_factor(a)
    ref = [1.0, 1 - 5e-10, 1 - 4.9995e-9, 1 - 5e-9, 1 - 5.0005e-9]
    np.testing.assert_allclose(phi[:5], ref, rtol=1e-15)
    np.testing.assert_allclose(phi[5:8], -np.expm1(-a[5:8]) / a[5:8], rtol=1e-15)
    assert phi[-1] == pytest.approx(1e-300)


def test_adaptive_step_respects_max_disp_and_is_tight_when_parallel():
    rng = np.random.default_rng(5)
    v0, vb, nt = _case(rng, 200)
    max_disp = 0.01 * D
    for scale in (1e-4, 1.0, 1e2):
        dt = adaptive_time_step(v0 * scale, vb * scale, nt, C, 1e-2, max_disp)
        assert 0 < dt <= 1e-2
        # the bound holds at every intermediate time, not only at the end
        for t in np.linspace(0, dt, 17)[1:]:
            dx, _ = integrate_drag(v0 * scale, vb * scale, nt, C, t)
            assert np.sqrt((dx**2).sum(axis=1)).max() <= max_disp * (1 + 1e-12)
    # grains at rest and relaxing towards v̄: the bound is |Δx|, so the step is the largest one
    v0 = np.zeros_like(vb)
    dt = adaptive_time_step(v0, vb, nt, C, 1e-2, max_disp)
    dx, _ = integrate_drag(v0, vb, nt, C, dt)
    assert np.sqrt((dx**2).sum(axis=1)).max() == pytest.approx(max_disp, rel=1e-8)
    dx, _ = integrate_drag(v0, vb, nt, C, dt * (1 + 1e-6))
    assert np.sqrt((dx**2).sum(axis=1)).max() > max_disp
    # slow grains: dt_max itself
    assert adaptive_time_step(v0, vb * 1e-9, nt, C, 1e-3, max_disp) == 1e-3


def test_com_frame_and_uniform_drift_has_no_relative_motion():
    """A perfect lattice with equal surroundings: uniform v̄ → zero COM-frame displacement."""
    n = 400
    vb = np.tile([2e-4, -7e-4], (n, 1))
    v0 = np.tile([1e-4, 3e-4], (n, 1))
    nt = np.full(n, 4)
    dx, _ = integrate_drag(v0, vb, nt, C, 1e-3)
    rel, mean = to_centre_of_mass_frame(dx)
    assert np.abs(rel).max() <= 1e-13 * np.abs(mean).max()
    mon = SteadyStateMonitor(window=5, tol=1e-12 * D)
    for _ in range(6):
        m = mon.update(dx)
    assert m <= 1e-15 * D and mon.is_steady


def test_monitor_sliding_window_and_wrapping_independence():
    rng = np.random.default_rng(6)
    steps = rng.normal(size=(30, 10, 2)) * 1e-7
    mon = SteadyStateMonitor(window=7, tol=1e-9)
    out = [mon.update(s) for s in steps]
    assert all(math.isinf(x) for x in out[:6])
    for t in range(6, 30):
        ref = steady_state_measure(steps[: t + 1], window=7)
        assert out[t] == pytest.approx(ref, rel=1e-12)
    # strided (memory-limited) window: measured span is between window and window+stride-1
    mon2 = SteadyStateMonitor(window=7, tol=1e-9, memory_limit=16 * 10 * 3)
    assert mon2.steps == 0
    vals = [mon2.update(s) for s in steps]
    assert mon2.stride > 1 and math.isfinite(vals[-1])
    state = mon.state()
    clone = SteadyStateMonitor.from_state(state)
    other = SteadyStateMonitor(window=3, tol=1.0)
    other.load_state_array(mon.state_array())
    expect = mon.update(steps[0])
    assert clone.update(steps[0]) == expect
    assert other.update(steps[0]) == expect and other.window == 7
    fresh = SteadyStateMonitor(window=4, tol=1.0)
    again = SteadyStateMonitor(window=9, tol=2.0)
    again.load_state_array(fresh.state_array())
    assert again.window == 4 and math.isinf(again.update(steps[0]))
    with pytest.raises(InputError):
        again.load_state_array(np.zeros(3))


def test_bad_input_raises_input_error():
    with pytest.raises(InputError):
        integrate_drag(np.zeros((3, 2)), np.zeros((2, 2)), np.ones(3), C, 1e-3)
    with pytest.raises(InputError):
        integrate_drag(np.zeros((3, 2)), np.zeros((3, 2)), np.ones(3), C, -1.0)
    with pytest.raises(InputError):
        adaptive_time_step(np.zeros((3, 2)), np.zeros((3, 2)), np.ones(3), C, 1e-3, 0.0)
    with pytest.raises(InputError):
        SteadyStateMonitor(window=0, tol=1.0)


def test_compiled_drag_step_matches_the_numpy_reference():
    from porenet.dynamics import drag_step

    rng = np.random.default_rng(7)
    n_grains, n_throats = 300, 900
    grains = rng.integers(0, n_grains - 5, size=(n_throats, 2))  # the last 5 grains: no throat
    vf = rng.normal(size=(n_throats, 2)) * 1e-5
    v0 = rng.normal(size=(n_grains, 2)) * 1e-5
    v0[:10] = 0.0
    rate = 18e-3 / (2750.0 * (30e-6) ** 2)
    for max_disp in (0.3e-6, 1e-12, None):
        dt, dx, v, n = drag_step(vf, grains, v0, rate, 1.0, max_disp)
        v_bar, n_ref = mean_fluid_velocity(vf, grains, n_grains)
        dt_ref = (
            1.0 if max_disp is None else adaptive_time_step(v0, v_bar, n_ref, rate, 1.0, max_disp)
        )
        dx_ref, v_ref = integrate_drag(v0, v_bar, n_ref, rate, dt_ref)
        np.testing.assert_array_equal(n, n_ref)
        assert dt == pytest.approx(dt_ref, rel=1e-9)
        np.testing.assert_allclose(dx, dx_ref, rtol=1e-9, atol=1e-12 * np.abs(dx_ref).max())
        np.testing.assert_allclose(v, v_ref, rtol=1e-9, atol=1e-12 * np.abs(v_ref).max())
        if max_disp is not None:
            assert np.sqrt((dx**2).sum(axis=1)).max() <= max_disp * (1 + 1e-12)
    np.testing.assert_array_equal(drag_step(vf, grains, v0, rate, 1.0, None)[1][-5:], v0[-5:])


def test_monitor_kernels_reproduce_their_numpy_statements_bit_for_bit():
    """The steady-state monitor's compiled update (S += dx − ⟨dx⟩) and measure (the largest
    |S_i − S_i(then)|), and the mean speed, against the numpy expressions they replaced."""
    from porenet.dynamics import _accumulate, _largest_distance, mean_speed

    rng = np.random.default_rng(11)
    for n in (1, 7, 1600):
        cum = rng.normal(size=(n, 2)) * 1e-6
        dx = rng.normal(size=(n, 2)) * 1e-9
        mean = dx.mean(axis=0)
        expected = cum + (dx - mean)
        _accumulate(cum, dx, mean)
        assert np.array_equal(cum, expected)
        ref = rng.normal(size=(n, 2)) * 1e-6
        d = cum - ref
        assert _largest_distance(cum, ref) == float(np.sqrt((d * d).sum(axis=1)).max())
        v = rng.normal(size=(n, 2)) * rng.lognormal(size=(n, 1))
        assert mean_speed(v) == float(np.sqrt((v**2).sum(axis=1)).mean())
    ref[3, 1] = np.nan
    assert math.isnan(_largest_distance(cum, ref))  # as numpy's max: NaN propagates
    assert math.isnan(mean_speed(np.zeros((0, 2))))
    with pytest.raises(InputError, match="velocities has shape"):
        mean_speed(np.zeros((4, 3)))


def test_mean_displacement_is_numpys_column_mean_bit_for_bit():
    from porenet.dynamics import mean_displacement

    rng = np.random.default_rng(12)
    for _ in range(200):
        n = int(rng.integers(1, 3000))
        dx = rng.normal(size=(n, 2)) * rng.lognormal(0.0, 5.0, size=(n, 1))  # cancellations
        assert np.array_equal(mean_displacement(dx), dx.mean(axis=0))
        f = np.asfortranarray(dx)  # numpy sums a contiguous column pairwise: so must we
        assert np.array_equal(mean_displacement(f), f.mean(axis=0))
        assert np.array_equal(mean_displacement(dx[::-1]), dx[::-1].mean(axis=0))
    assert np.array_equal(mean_displacement(np.zeros((0, 2))), np.zeros(2))
    with pytest.raises(InputError, match="dx has shape"):
        mean_displacement(np.zeros(5))
