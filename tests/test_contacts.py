"""Frictionless hard-disk contacts: no overlap, no wall crossing, free sliding."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from porenet.contacts.slide import (
    NeighbourList,
    candidate_pairs,
    overlaps,
    remove_approach_velocity,
    resolve_contacts,
)
from porenet.dynamics import integrate_drag, to_centre_of_mass_frame
from porenet.errors import InputError

D = 30e-6
TOL = 1e-9


def _rsa(rng, n, lx, ly, d=D, tries=20000):
    """Random sequential addition of n disks, periodic in x, inside walls in y."""
    pts = []
    for _ in range(tries):
        if len(pts) == n:
            break
        p = np.array([rng.uniform(0, lx), rng.uniform(d / 2, ly - d / 2)])
        if pts:
            q = np.array(pts)
            dxs = q[:, 0] - p[0]
            dxs -= lx * np.round(dxs / lx)
            if (dxs**2 + (q[:, 1] - p[1]) ** 2).min() < d * d:
                continue
        pts.append(p)
    return np.array(pts)


def _hex(nx, ny, gap, d=D):
    """Hexagonal lattice with nearest-neighbour distance d(1+gap), rows touching both walls."""
    s = d * (1 + gap)
    h = s * np.sqrt(3) / 2
    pts = [((i + 0.5 * (j % 2)) * s, d / 2 + j * h) for j in range(ny) for i in range(nx)]
    pos = np.array(pts)
    lx = nx * s
    ly = d + (ny - 1) * h
    return pos, lx, ly


@st.composite
def configurations(draw):
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    kind = draw(st.sampled_from(["rsa", "hex", "square", "boundary"]))
    if kind == "rsa":
        n = draw(st.integers(2, 60))
        lx = draw(st.floats(8.0, 14.0)) * D
        ly = draw(st.floats(3.0, 10.0)) * D
        pos = _rsa(rng, n, lx, ly)
    elif kind == "hex":
        nx, ny = draw(st.integers(6, 10)), draw(st.integers(2, 7))
        gap = draw(st.sampled_from([0.0, 1e-12, 1e-6, 0.01, 0.1]))
        pos, lx, ly = _hex(nx, ny, gap)
    elif kind == "square":
        nx, ny = draw(st.integers(6, 10)), draw(st.integers(2, 7))
        s = D * (1 + draw(st.sampled_from([0.0, 1e-9, 0.02, 0.3])))
        xx, yy = np.meshgrid((np.arange(nx) + 0.5) * s, D / 2 + np.arange(ny) * s)
        pos = np.column_stack((xx.ravel(), yy.ravel()))
        lx, ly = nx * s, D + (ny - 1) * s
    else:  # pairs touching across the periodic boundary
        lx, ly = 6.0 * D, 4.0 * D
        y = rng.uniform(D / 2, ly - D / 2 - 1.01 * D)
        pos = np.array([[0.3 * D, y], [lx - 0.7 * D, y], [2.5 * D, y + D], [lx - 1e-15, y + D]])
        pos[:, 0] %= lx
    amp = draw(st.sampled_from([0.0, 0.01, 0.1, 0.3, 0.5]))
    mode = draw(st.sampled_from(["random", "down", "converge"]))
    dx = rng.normal(size=pos.shape) * amp * D / 2
    if mode == "down":
        dx[:, 1] = -np.abs(dx[:, 1]) - amp * D / 2
    elif mode == "converge":  # everything pushed towards the middle of the box
        dx += amp * D * 0.5 * np.sign(np.array([lx / 2, ly / 2]) - pos)
    norms = np.sqrt((dx**2).sum(axis=1))
    dx *= np.minimum(1.0, 0.5 * D / np.maximum(norms, 1e-300))[:, None]
    return pos, dx, lx, (0.0, ly)


def _check_admissible(pos, dx, lx, y_bounds):
    end = pos + dx
    assert overlaps(end, D, lx) <= TOL * D
    ylo, yhi = y_bounds[0] + D / 2, y_bounds[1] - D / 2
    slack = 1e-12 * D
    assert end[:, 1].min() >= ylo - slack and end[:, 1].max() <= yhi + slack


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(configurations())
def test_never_overlap_never_cross_a_wall(case):
    pos, dx, lx, yb = case
    assert overlaps(pos, D, lx) <= TOL * D  # the generator's start is admissible
    res = resolve_contacts(pos, dx, D, lx, yb)
    _check_admissible(pos, res.dx, lx, yb)
    assert res.max_overlap <= TOL


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(configurations())
def test_fallback_alone_is_safe(case):
    """With no projection sweeps at all the scale-back fallback must still give admissibility."""
    pos, dx, lx, yb = case
    res = resolve_contacts(pos, dx, D, lx, yb, max_iterations=0)
    _check_admissible(pos, res.dx, lx, yb)
    assert np.all(np.sqrt((res.dx**2).sum(1)) <= np.sqrt((dx**2).sum(1)) * (1 + 1e-12) + 1e-12 * D)


def test_no_contact_leaves_dx_unchanged_bit_for_bit():
    rng = np.random.default_rng(0)
    pos, lx, ly = _hex(10, 8, 0.2)
    dx = rng.normal(size=pos.shape) * 0.01 * D
    dx[pos[:, 1] < 0.6 * D, 1] = np.abs(dx[pos[:, 1] < 0.6 * D, 1])  # away from the walls
    dx[pos[:, 1] > ly - 0.6 * D, 1] = -np.abs(dx[pos[:, 1] > ly - 0.6 * D, 1])
    res = resolve_contacts(pos, dx, D, lx, (0.0, ly))
    assert np.array_equal(res.dx, dx)
    assert res.n_iterations == 0 and res.converged and len(res.pairs) == 0


def test_grain_driven_obliquely_into_pinned_grain_slides_along_it():
    lx = 20 * D
    fixed = np.array([5 * D, 3 * D])
    theta = np.deg2rad(60.0)
    normal = np.array([np.cos(theta), np.sin(theta)])  # from the fixed grain to the mover
    tangent = np.array([-normal[1], normal[0]])
    pos = np.array([fixed, fixed + D * normal])
    step = 0.02 * D * tangent - 0.03 * D * normal
    dx = np.array([[0.0, 0.0], step])
    res = resolve_contacts(pos, dx, D, lx, (0.0, 10 * D), pinned=np.array([True, False]))
    assert np.array_equal(res.dx[0], [0.0, 0.0])
    q = pos[1] + step
    expect = fixed + D * (q - fixed) / np.linalg.norm(q - fixed)  # radial projection
    np.testing.assert_allclose(pos[1] + res.dx[1], expect, rtol=0, atol=2e-9 * D)
    # tangential motion kept (up to the radial projection), normal motion removed
    assert res.dx[1] @ tangent == pytest.approx(step @ tangent, rel=0.05)
    assert abs(res.dx[1] @ normal) < 1e-3 * D
    assert res.pairs.tolist() == [[0, 1]]


def test_equal_mass_grain_slides_over_a_line_resting_on_the_wall():
    """A tight periodic line of grains on the outlet wall; a grain on top is driven obliquely."""
    m = 12
    lx = m * D
    line = np.column_stack(((np.arange(m) + 0.5) * D, np.full(m, D / 2)))
    top = line[3] + [0.0, D]
    pos = np.vstack((line, top))
    step = np.array([0.04 * D, -0.04 * D])
    dx = np.zeros_like(pos)
    dx[-1] = step
    res = resolve_contacts(pos, dx, D, lx, (0.0, 8 * D))
    _check_admissible(pos, res.dx, lx, (0.0, 8 * D))
    # the line cannot go through the wall, so the mover loses its normal motion and slides
    assert np.abs(res.dx[:m, 1]).max() <= 1e-12 * D
    mover = res.dx[-1]
    n_end = (pos[-1] + mover) - (line[3] + res.dx[3])
    n_end /= np.linalg.norm(n_end)
    t_end = np.array([n_end[1], -n_end[0]])
    assert mover @ t_end == pytest.approx(step @ t_end, rel=2e-2)
    assert np.linalg.norm(pos[-1] + mover - (line[3] + res.dx[3])) == pytest.approx(D, rel=1e-6)


def test_pair_across_periodic_boundary_is_resolved():
    lx, ly = 10 * D, 4 * D
    pos = np.array([[0.2 * D, 2 * D], [lx - 0.85 * D, 2 * D]])  # 1.05 d apart through x = 0
    dx = np.array([[-0.1 * D, 0.0], [0.1 * D, 0.0]])
    res = resolve_contacts(pos, dx, D, lx, (0.0, ly))
    _check_admissible(pos, res.dx, lx, (0.0, ly))
    np.testing.assert_allclose(res.dx[:, 0], [-0.025 * D, 0.025 * D], rtol=1e-6)
    assert len(res.pairs) == 1
    np.testing.assert_allclose(np.abs(res.normals[0]), [1.0, 0.0], atol=1e-12)


def test_walls_take_the_correction_alone():
    pos = np.array([[2 * D, 0.5 * D + 0.01 * D]])
    res = resolve_contacts(pos, np.array([[0.03 * D, -0.05 * D]]), D, 10 * D, (0.0, 4 * D))
    np.testing.assert_allclose(res.dx[0], [0.03 * D, -0.01 * D], rtol=1e-12)
    assert res.wall_low.tolist() == [0] and res.wall_high.size == 0


def test_overlapping_start_is_an_input_error():
    pos = np.array([[2 * D, 2 * D], [2.9 * D, 2 * D]])
    with pytest.raises(InputError, match="overlaps"):
        resolve_contacts(pos, np.zeros_like(pos), D, 10 * D, (0.0, 4 * D))


def test_neighbour_list_reuse_matches_fresh_search():
    rng = np.random.default_rng(3)
    pos, lx, ly = _hex(12, 10, 0.02)
    nl = NeighbourList(D, lx, skin=0.3)
    sweeps = 0
    for _ in range(30):
        dx = rng.normal(size=pos.shape) * 0.04 * D
        # a fresh list with the same solver routes and interior point starts (the only other
        # state a list carries)
        fresh = NeighbourList(D, lx)
        fresh._routes = copy.deepcopy(nl._routes)
        fresh._warm = copy.deepcopy(nl._warm)
        a = resolve_contacts(pos, dx, D, lx, (0.0, ly), neighbours=nl)
        b = resolve_contacts(pos, dx, D, lx, (0.0, ly), neighbours=fresh)
        assert np.array_equal(a.dx, b.dx)  # bit-identical (resume identity)
        assert np.array_equal(a.pairs, b.pairs)
        sweeps += a.n_iterations
        pos = pos + a.dx
        pos[:, 0] %= lx
    assert nl.n_builds < 30 and sweeps > 0


def test_candidate_pairs_periodic_and_complete():
    rng = np.random.default_rng(4)
    lx, ly = 12 * D, 6 * D
    pos = _rsa(rng, 50, lx, ly)
    i, j, shift = candidate_pairs(pos, 1.7 * D, lx)
    found = {(a, b) for a, b in zip(i.tolist(), j.tolist(), strict=True)}
    for a in range(len(pos)):
        for b in range(a + 1, len(pos)):
            sx = pos[a, 0] - pos[b, 0]
            sx -= lx * np.round(sx / lx)
            if np.hypot(sx, pos[a, 1] - pos[b, 1]) < 1.7 * D:
                assert (a, b) in found


def test_remove_approach_velocity_single_pair_and_tangential():
    pos = np.array([[0.0, 0.0], [D, 0.0]])
    v = np.array([[0.0, 1.0], [-2.0, 0.5]])  # grain 1 approaches grain 0 along x
    out = remove_approach_velocity(v, pos, np.array([[1, 0]]), np.array([[1.0, 0.0]]))
    np.testing.assert_allclose(out, [[-1.0, 1.0], [-1.0, 0.5]])  # tangential (y) untouched
    # separating pairs are left alone
    out = remove_approach_velocity(-v, pos, np.array([[1, 0]]), np.array([[1.0, 0.0]]))
    np.testing.assert_array_equal(out, -v)
    # a pair naming a grain that is not there is refused (not wrapped round to the last one)
    for bad in ([[1, -1]], [[0, 2]]):
        with pytest.raises(InputError, match=r"grain indices in \[.*allowed \[0, 1\]"):
            remove_approach_velocity(v, pos, np.array(bad), np.array([[1.0, 0.0]]))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(configurations(), st.integers(0, 2**32 - 1))
def test_no_contact_approaches_after_velocity_projection(case, seed):
    pos, dx, lx, yb = case
    res = resolve_contacts(pos, dx, D, lx, yb)
    end = pos + res.dx
    v = np.random.default_rng(seed).normal(size=pos.shape)
    out = remove_approach_velocity(v, end, res.pairs, res.normals, diameter=D, y_bounds=yb)
    if len(res.pairs):
        i, j = res.pairs.T
        u = ((out[i] - out[j]) * res.normals).sum(axis=1)
        assert u.min() >= -1e-10 * np.abs(v).max() * 2
    assert (out[res.wall_low, 1] >= 0).all() and (out[res.wall_high, 1] <= 0).all()


def test_perfect_lattice_with_uniform_drag_stays_still_in_com_frame():
    pos, lx, ly = _hex(10, 10, 0.0)  # touching everywhere
    n = len(pos)
    v_bar = np.tile([3e-4, -1e-3], (n, 1))
    dx, _ = integrate_drag(np.zeros((n, 2)), v_bar, np.full(n, 6), 7.3e3, 1e-3)
    rel, mean = to_centre_of_mass_frame(dx)
    assert np.abs(rel).max() <= 1e-13 * np.abs(mean).max()
    res = resolve_contacts(pos, rel, D, lx, (0.0, ly))
    assert np.abs(res.dx).max() <= 1e-13 * np.abs(mean).max()
    assert res.converged and res.n_scaled_back == 0


def _pile(seed=5, nx=10, ny=6):
    """A touching hexagonal pile on the outlet wall, pushed down and sideways at random.

    The box is wider than the pile (a row that closes on itself around x cannot be pushed
    apart: the fallback would freeze it)."""
    pos, lx, _ = _hex(nx, ny, 0.0)
    lx += 1.5 * D
    ly = pos[:, 1].max() + 4 * D
    rng = np.random.default_rng(seed)
    dx = rng.normal(size=pos.shape) * 0.004 * D
    dx[:, 1] -= 0.01 * D
    return pos, dx, lx, (0.0, ly)


def test_projection_of_a_loaded_pile_is_exact_and_frictionless():
    """Dense, redundant contacts (a touching hexagonal pile on a wall): admissible, corrections
    along the normals only, and no pair pushed apart that needed no push (complementarity)."""
    pos, dx, lx, yb = _pile()
    res = resolve_contacts(pos, dx, D, lx, yb)
    assert res.converged and res.n_scaled_back == 0 and res.n_newton >= 1
    _check_admissible(pos, res.dx, lx, yb)
    end = pos + res.dx
    # one projection round: the constraints are linearised at the (wall-clamped) proposal
    prop = pos + dx
    prop[:, 1] = np.maximum(prop[:, 1], D / 2)
    i, j, shift = candidate_pairs(prop, 1.05 * D, lx)
    sep = prop[i] - prop[j]
    sep[:, 0] -= shift
    nrm = sep / np.sqrt((sep**2).sum(1))[:, None]
    # the correction is Aᵀλ with λ ≥ 0 over the contacts and walls (non-negative least squares)
    from scipy.optimize import nnls

    n = len(pos)
    cols = []
    for a, b, nv in zip(i, j, nrm, strict=True):
        col = np.zeros(2 * n)
        col[2 * a : 2 * a + 2] = nv
        col[2 * b : 2 * b + 2] = -nv
        cols.append(col)
    for g in res.wall_low:
        col = np.zeros(2 * n)
        col[2 * g + 1] = 1.0
        cols.append(col)
    amat = np.array(cols).T
    corr = (end - prop).ravel() / D
    lam, resid = nnls(amat, corr)
    assert resid <= 1e-6 * np.abs(corr).max()
    # and it is the nearest point of the linearised constraint set (a reference QP solver)
    from scipy.optimize import minimize

    gap = np.concatenate((D * (1 + TOL) - (sep * nrm).sum(1), np.full(len(res.wall_low), 0.0)))
    gap[: len(i)] = np.where(
        np.sqrt((sep**2).sum(1)) >= D * (1 - TOL / 2), np.minimum(gap[: len(i)], 0.0), gap[: len(i)]
    )
    gap[len(i) :] = D / 2 - prop[res.wall_low, 1]
    ref = minimize(
        lambda x: 0.5 * (x**2).sum(),
        np.zeros(2 * n),
        jac=lambda x: x,
        constraints=[{"type": "ineq", "fun": lambda x: amat.T @ x - gap / D}],
        method="SLSQP",
        options={"ftol": 1e-15, "maxiter": 1000},
    )
    assert ref.success
    np.testing.assert_allclose(corr, ref.x, rtol=0, atol=1e-6 * np.abs(corr).max())


def test_velocity_projection_matches_a_reference_qp():
    from scipy.optimize import minimize

    pos, dx, lx, yb = _pile(seed=2, nx=6, ny=3)
    res = resolve_contacts(pos, dx, D, lx, yb)
    end = pos + res.dx
    v = np.random.default_rng(1).normal(size=pos.shape)
    out = remove_approach_velocity(v, end, res.pairs, res.normals, diameter=D, y_bounds=yb)
    i, j = res.pairs.T
    nm = res.normals

    def cons(x):
        u = x.reshape(-1, 2)
        return np.concatenate((((u[i] - u[j]) * nm).sum(1), u[res.wall_low, 1]))

    ref = minimize(
        lambda x: 0.5 * ((x - v.ravel()) ** 2).sum(),
        v.ravel(),
        jac=lambda x: x - v.ravel(),
        constraints=[{"type": "ineq", "fun": cons}],
        method="SLSQP",
        options={"ftol": 1e-14, "maxiter": 500},
    )
    assert ref.success
    np.testing.assert_allclose(out.ravel(), ref.x, atol=1e-6 * np.abs(v).max())


def test_warm_start_agrees_with_cold_and_reset_restores_the_cold_bits():
    pos, dx, lx, yb = _pile(seed=7)
    warm = NeighbourList(D, lx, warm_start=True)
    cold_nl = NeighbourList(D, lx)
    rng = np.random.default_rng(8)
    v = rng.normal(size=pos.shape)
    for _ in range(6):
        a = resolve_contacts(pos, dx, D, lx, yb, neighbours=warm)
        b = resolve_contacts(pos, dx, D, lx, yb, neighbours=cold_nl)
        assert a.converged and b.converged
        np.testing.assert_allclose(a.dx, b.dx, rtol=0, atol=1e-9 * D)
        end = pos + a.dx
        va = remove_approach_velocity(
            v, end, a.pairs, a.normals, diameter=D, y_bounds=yb, neighbours=warm
        )
        vb = remove_approach_velocity(v, end, a.pairs, a.normals, diameter=D, y_bounds=yb)
        np.testing.assert_allclose(va, vb, rtol=0, atol=1e-8 * np.abs(v).max())
        pos = end
        pos[:, 0] %= lx
        dx = rng.normal(size=pos.shape) * 0.004 * D
        dx[:, 1] -= 0.01 * D
    warm.reset()
    a = resolve_contacts(pos, dx, D, lx, yb, neighbours=warm)
    b = resolve_contacts(pos, dx, D, lx, yb, neighbours=NeighbourList(D, lx, warm_start=True))
    assert np.array_equal(a.dx, b.dx)


def test_gram_block_is_the_principal_block_of_a_a_transpose():
    from porenet.contacts.slide import _Rows

    rng = np.random.default_rng(3)
    ng, kp = 30, 50
    pa = rng.integers(0, ng, kp)
    pb = (pa + rng.integers(1, ng, kp)) % ng
    nrm = rng.normal(size=(kp, 2))
    nrm /= np.sqrt((nrm**2).sum(1))[:, None]
    mob = rng.random(ng) > 0.2
    mob[pa] = True  # every pair row has a mobile grain
    walls = np.array([1, 4, 7])
    rows = _Rows(ng, pa, pb, nrm, mob, walls, np.array([1.0, -1.0, 1.0]))
    a = np.zeros((rows.nc, 2 * ng))
    np.add.at(a, (np.repeat(np.arange(kp), 4), rows.pcols.ravel()), rows.pvals.ravel())
    a[kp + np.arange(walls.size), rows.wcols] = rows.wvals
    m = a @ a.T
    sel = np.sort(rng.choice(rows.nc, 25, replace=False))
    block = rows.gram_block(sel, 0.5).toarray()
    np.testing.assert_allclose(block, m[np.ix_(sel, sel)] + 0.5 * np.eye(sel.size), atol=1e-14)
    np.testing.assert_allclose(rows.gram().toarray(), m, atol=1e-14)


def test_velocity_guess_changes_the_cost_not_the_answer():
    """``ContactResult.loaded`` as the first active set of the velocity QP: same velocities."""
    pos, dx, lx, yb = _pile(seed=4, nx=12, ny=8)
    res = resolve_contacts(pos, dx, D, lx, yb)
    assert res.loaded.shape == (len(res.pairs),) and res.loaded.any()
    end = pos + res.dx
    v = dx / 0.01 + np.random.default_rng(2).normal(size=pos.shape) * 1e-4
    kw = {"diameter": D, "y_bounds": yb}
    cold = remove_approach_velocity(v, end, res.pairs, res.normals, **kw)
    guessed = remove_approach_velocity(v, end, res.pairs, res.normals, guess=res.loaded, **kw)
    np.testing.assert_allclose(guessed, cold, rtol=0, atol=1e-9 * np.abs(v).max())
    with pytest.raises(InputError, match="guess has shape"):
        remove_approach_velocity(v, end, res.pairs, res.normals, guess=res.loaded[:-1], **kw)


def test_jammed_route_goes_to_the_interior_point_method_with_the_same_answer(monkeypatch):
    """When the active-set solver fails (here forced by a zero budget), the run's route sends
    the next projections to the interior point method first; the answers agree with the
    cold path to the solver tolerance, and reset() clears the route."""
    import porenet.contacts.slide as contacts

    pos, dx, lx, yb = _pile(seed=4, nx=12, ny=8)
    cold = resolve_contacts(pos, dx, D, lx, yb)
    nl = NeighbourList(D, lx)
    monkeypatch.setattr(contacts, "_BUDGET", 1)
    monkeypatch.setattr(contacts, "_POLISH", 1)
    first = resolve_contacts(pos, dx, D, lx, yb, neighbours=nl)
    assert nl.route("x").ipm_first
    again = resolve_contacts(pos, dx, D, lx, yb, neighbours=nl)
    for res in (first, again):
        assert res.converged and res.n_scaled_back == 0
        _check_admissible(pos, res.dx, lx, yb)
        np.testing.assert_allclose(res.dx, cold.dx, rtol=0, atol=1e-6 * D)
    nl.reset()
    assert not nl.route("x").ipm_first


def test_stop_rule_input_check_finds_the_reach_and_refuses_non_finite_values():
    """The compiled check of the stop rule's inputs: the largest step as numpy's einsum gives
    it, and a clear error for a NaN or infinite position or displacement."""
    from porenet.contacts.stop import _check

    rng = np.random.default_rng(8)
    p = rng.uniform(0.0, 1.0, (300, 2))
    u = rng.normal(size=(300, 2)) * 1e-3
    _, _, reach = _check(p, u, 0.01, 1.0)
    assert reach == math.sqrt(float(np.einsum("ij,ij->i", u, u).max()))
    for bad_p, bad_u in ((np.nan, 0.0), (np.inf, 0.0), (0.0, np.nan), (0.0, np.inf)):
        p2, u2 = p.copy(), u.copy()
        p2[17, 1] += bad_p
        u2[42, 0] += bad_u
        with pytest.raises(InputError, match="must be finite"):
            _check(p2, u2, 0.01, 1.0)
    assert _check(np.zeros((0, 2)), np.zeros((0, 2)), 0.01, 1.0)[2] == 0.0


def test_centrality_correctors_save_interior_point_iterations_not_accuracy(monkeypatch):
    """The interior point QPs of a loaded pile (the route forced there), solved with
    Gondzio's correctors and without: the same minimiser to the solver tolerance, feasible,
    in fewer iterations in total; a corrector never shortens the step to the boundary."""
    import porenet.contacts.slide as slide

    qps = []
    real = slide._solve_qp_ipm

    def capture(rows, g, *, tol, max_iter=60, lam0=None):
        qps.append((rows, g.copy(), tol))
        return real(rows, g, tol=tol, max_iter=max_iter)  # (cold: the correctors alone)

    monkeypatch.setattr(slide, "_solve_qp_ipm", capture)
    monkeypatch.setattr(slide, "_BUDGET", 1)
    monkeypatch.setattr(slide, "_POLISH", 1)
    pos, dx, lx, yb = _pile(seed=4, nx=12, ny=8)
    resolve_contacts(pos, dx, D, lx, yb, neighbours=NeighbourList(D, lx))
    monkeypatch.setattr(slide, "_solve_qp_ipm", real)
    assert qps and max(rows.nc for rows, _, _ in qps) > 100
    its = {}
    for k in (0, slide._CORRECTORS):
        monkeypatch.setattr(slide, "_CORRECTORS", k)
        its[k], sols = 0, []
        for rows, g, tol in qps:
            c, lam, n = real(rows, g, tol=tol)
            assert c is not None and float((g - rows.a(c)).max()) <= 10 * tol
            its[k] += n
            sols.append(c)
        if k == 0:
            plain = sols
    for a, b in zip(plain, sols, strict=True):
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-6)
    assert its[slide._CORRECTORS] < its[0], its
    # the corrections actually made (one corrector per iteration, recorded on the largest
    # QP) solve the Newton system with r_p = 0 and the corrector's right-hand side: A Aᵀ Δλ_c
    # = Δs_c and s Δλ_c + λ Δs_c = corr, and never shorten the step
    monkeypatch.setattr(slide, "_CORRECTORS", 1)
    calls = []
    real_corr = slide._centrality_correctors

    def record(lam, s, dl, ds, mu_target, solve):
        out = real_corr(lam, s, dl, ds, mu_target, solve)
        calls.append((lam, s, dl, ds, mu_target, out))
        return out

    monkeypatch.setattr(slide, "_centrality_correctors", record)
    rows, g, tol = max(qps, key=lambda q: q[0].nc)
    assert real(rows, g, tol=tol)[0] is not None
    gram = rows.gram()
    made = 0
    for lam, s, dl, ds, mu_t, (dl2, ds2, alpha2) in calls:
        alpha = min(slide._max_step(lam, dl), slide._max_step(s, ds))
        assert alpha2 >= alpha
        if alpha2 == alpha and np.array_equal(dl2, dl):
            continue  # refused (or not tried)
        made += 1
        assert alpha2 >= 1.01 * alpha
        trial = min(1.0, 1.5 * alpha + 0.1)
        v = (lam + trial * dl) * (s + trial * ds)
        corr = np.maximum(np.clip(v, 0.1 * mu_t, 10.0 * mu_t) - v, -10.0 * mu_t)
        dlc, dsc = dl2 - dl, ds2 - ds
        scale = float(np.abs(dsc).max())
        assert float(np.abs(gram @ dlc - dsc).max()) <= 1e-8 * scale
        np.testing.assert_allclose(
            s * dlc + lam * dsc, corr, rtol=0, atol=1e-8 * np.abs(corr).max()
        )
    assert made >= 3, (made, len(calls))


def test_interior_point_warm_start_saves_iterations_not_accuracy(monkeypatch):
    """A pile stepped with one NeighbourList (the route forced to the interior point method):
    from the second step on, each projection's interior point method starts from the last
    multipliers of the same rows. The displacements and velocities are those of cold starts
    (a fresh list per step) to the solver tolerance, in fewer iterations; a warm start that
    fails is retried cold; reset() restores the cold start's bits."""
    import porenet.contacts.slide as slide

    monkeypatch.setattr(slide, "_BUDGET", 1)
    monkeypatch.setattr(slide, "_POLISH", 1)
    its = {"warm": [], "cold": []}
    real = slide._interior_point

    def counted(rows, g, tol, max_iter, lam0):
        out = real(rows, g, tol, max_iter, lam0)
        its[which].append((lam0 is not None, out[2]))
        return out

    monkeypatch.setattr(slide, "_interior_point", counted)
    pos, dx, lx, yb = _pile(seed=4, nx=12, ny=8)
    rng = np.random.default_rng(2)
    v = v0 = rng.normal(size=pos.shape)
    dx0 = dx
    run = NeighbourList(D, lx)
    for _ in range(5):
        out = {}
        for which in ("warm", "cold"):
            nl = run if which == "warm" else NeighbourList(D, lx)
            res = resolve_contacts(pos, dx, D, lx, yb, neighbours=nl)
            assert res.converged
            vel = remove_approach_velocity(
                v, pos + res.dx, res.pairs, res.normals, diameter=D, y_bounds=yb,
                neighbours=nl,
            )  # fmt: skip
            out[which] = (res, vel)
        np.testing.assert_allclose(out["warm"][0].dx, out["cold"][0].dx, rtol=0, atol=1e-8 * D)
        np.testing.assert_allclose(out["warm"][1], out["cold"][1], rtol=0, atol=1e-8)
        # the next step's problem is close to this one's, as in a run: the pile settles by
        # this step's correction, the drag proposes nearly the same moves and velocities
        pos = pos + out["cold"][0].dx
        pos[:, 0] %= lx
        dx = dx0 + rng.normal(size=pos.shape) * 1e-4 * D
        v = v0 + rng.normal(size=pos.shape) * 1e-2
    warm_starts = [n for started, n in its["warm"] if started]
    assert len(warm_starts) >= 6 and not any(started for started, _ in its["cold"])
    assert sum(n for _, n in its["warm"]) < sum(n for _, n in its["cold"]), its
    # a failing warm start falls back to the cold one
    monkeypatch.setattr(
        slide, "_interior_point",
        lambda rows, g, tol, max_iter, lam0: (None, g, max_iter) if lam0 is not None
        else real(rows, g, tol, max_iter, lam0),
    )  # fmt: skip
    fresh = NeighbourList(D, lx)
    fresh._routes = copy.deepcopy(run._routes)  # (the same route, polish included)
    failing = resolve_contacts(pos, dx, D, lx, yb, neighbours=run)
    cold = resolve_contacts(pos, dx, D, lx, yb, neighbours=fresh)
    assert failing.converged and np.array_equal(failing.dx, cold.dx)
    monkeypatch.setattr(slide, "_interior_point", real)
    run.reset()
    a = resolve_contacts(pos, dx, D, lx, yb, neighbours=run)
    b = resolve_contacts(pos, dx, D, lx, yb, neighbours=NeighbourList(D, lx))
    assert np.array_equal(a.dx, b.dx)


def test_the_projections_reuse_analysed_patterns_with_the_same_bits():
    """The ``project`` push-back on the late φ = 0.80 state of the benchmarks: reusing the
    run's last analysed Gram pattern (the default) against analysing every one afresh."""
    from stored_states import stored_state_simulation

    from porenet.cholesky import PatternCache

    def run(patterns):
        sim = stored_state_simulation("late_40x40_phi080.npz", push="project")
        sim.step()  # (step 0 resets the neighbour list, and its cache)
        if patterns is not None:
            sim.neighbours.patterns = patterns
        for _ in range(12):
            sim.step()
        return sim

    reused, afresh = run(None), run(PatternCache(reuse=False))
    assert reused.neighbours.patterns.hits > 0 and afresh.neighbours.patterns.hits == 0
    assert np.array_equal(reused.state.positions, afresh.state.positions)
    assert np.array_equal(reused.state.velocities, afresh.state.velocities)
