"""Flow on hand-built networks: analytic lattice permeability, conservation, backends, reuse."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from porenet.errors import InputError, SolverError
from porenet.flow import (
    INLET,
    OUTLET,
    FlowSolution,
    PressureSolver,
    pore_mass_balance,
    solve_flow,
    throat_conductance,
)

try:
    import petsc4py  # noqa: F401

    HAVE_PETSC = True
except ImportError:  # pragma: no cover
    HAVE_PETSC = False
requires_petsc = pytest.mark.skipif(not HAVE_PETSC, reason="petsc4py is not installed")
BACKENDS = [pytest.param("petsc", marks=requires_petsc), "scipy"]

MU = 1e-3
D = 30e-6


@dataclass(frozen=True)
class Net:
    """Same fields as porenet.throats.Throats (built by hand here)."""

    grains: np.ndarray
    pores: np.ndarray
    width: np.ndarray
    length: np.ndarray
    direction: np.ndarray
    barycentres: np.ndarray


def square_lattice(nc: int, nr: int, a: float = 40e-6, flip_some: bool = True) -> tuple[Net, int]:
    """nc columns × nr rows of pores at spacing a, periodic in x; row 0 tied to the inlet
    (top), row nr−1 to the outlet (bottom). Some reservoir throats are written reservoir-first
    to exercise both orientations."""
    pid = np.arange(nc * nr).reshape(nr, nc)
    pores, dirs = [], []
    # horizontal (periodic), direction +x
    pores.append(np.stack([pid.ravel(), np.roll(pid, -1, axis=1).ravel()], axis=1))
    dirs.append(np.tile([1.0, 0.0], (nc * nr, 1)))
    # vertical, downwards
    pores.append(np.stack([pid[:-1].ravel(), pid[1:].ravel()], axis=1))
    dirs.append(np.tile([0.0, -1.0], ((nr - 1) * nc, 1)))
    # inlet: (pore, INLET) towards the line (up); every other one as (INLET, pore), downwards
    inl = np.stack([pid[0], np.full(nc, INLET)], axis=1)
    dinl = np.tile([0.0, 1.0], (nc, 1))
    if flip_some:
        inl[::2] = inl[::2, ::-1]
        dinl[::2] = -dinl[::2]
    pores.append(inl)
    dirs.append(dinl)
    # outlet: (pore, OUTLET) towards the line (down)
    pores.append(np.stack([pid[-1], np.full(nc, OUTLET)], axis=1))
    dirs.append(np.tile([0.0, -1.0], (nc, 1)))
    pores_arr = np.concatenate(pores).astype(np.int64)
    e = pores_arr.shape[0]
    yy, xx = np.meshgrid(np.arange(nr), np.arange(nc), indexing="ij")
    bary = np.stack([xx.ravel() * a, -yy.ravel() * a], axis=1)
    net = Net(
        grains=np.zeros((e, 2), dtype=np.int64),
        pores=pores_arr,
        width=np.full(e, a),
        length=np.full(e, a),
        direction=np.concatenate(dirs),
        barycentres=bary,
    )
    return net, nc * nr


def lattice_box(nc: int, nr: int, a: float = 40e-6) -> tuple[float, float]:
    return nc * a, (nr + 1) * a


def _solve(net, g, n, backend="petsc", **kw):
    nc_lx, ly = kw.pop("box")
    return solve_flow(net, g, n, 2.0, 0.5, nc_lx, ly, D, MU, backend=backend, **kw)


@pytest.mark.parametrize("backend", BACKENDS)
def test_uniform_square_lattice_analytic_kappa(backend):
    nc, nr = 12, 9
    net, n = square_lattice(nc, nr)
    g0 = 3.7e-15
    g = np.full(net.pores.shape[0], g0)
    lx, ly = lattice_box(nc, nr)
    sol = _solve(net, g, n, backend, box=(lx, ly))
    # each column: nr + 1 equal conductances in series; horizontals carry nothing
    q_total = nc * g0 * 1.5 / (nr + 1)
    kappa = MU * q_total * ly / (lx * D * 1.5)
    assert sol.kappa_macro == pytest.approx(kappa, rel=1e-12)
    assert sol.kappa_macro == pytest.approx(MU * g0 / D, rel=1e-12)  # w = l: κ_macro = μ g / d
    assert sol.inlet_flow == pytest.approx(q_total, rel=1e-12)
    assert sol.outlet_flow == pytest.approx(q_total, rel=1e-12)
    rows = np.asarray(sol.pressure).reshape(nr, nc)
    expected = 2.0 - 1.5 * (np.arange(1, nr + 1) / (nr + 1))
    np.testing.assert_allclose(rows, np.repeat(expected[:, None], nc, axis=1), rtol=1e-11)
    # velocity: vertical throats point down with |Q|/(w d)
    vert = net.direction[:, 1] != 0
    speed = np.abs(sol.throat_flow[vert]) / (net.width[vert] * D)
    np.testing.assert_allclose(np.hypot(*sol.throat_velocity[vert].T), speed, rtol=1e-12)
    assert np.all(sol.throat_velocity[vert, 1] < 0)  # flow goes down from inlet to outlet


@pytest.mark.parametrize("backend", BACKENDS)
def test_layered_lattice_series_conductances(backend):
    """Row-dependent vertical conductances (uniform along x): columns are series circuits."""
    nc, nr = 7, 6
    net, n = square_lattice(nc, nr)
    rng = np.random.default_rng(3)
    layer_g = rng.uniform(0.2, 5.0, nr + 1) * 1e-15  # inlet layer, nr−1 inner layers, outlet
    g = np.empty(net.pores.shape[0])
    a, b = net.pores[:, 0], net.pores[:, 1]
    horiz = net.direction[:, 0] != 0
    g[horiz] = rng.uniform(0.1, 10.0) * 1e-15
    inner_v = (~horiz) & (a >= 0) & (b >= 0)
    g[inner_v] = layer_g[1 + np.minimum(a, b)[inner_v] // nc]
    g[(a == INLET) | (b == INLET)] = layer_g[0]
    g[(a == OUTLET) | (b == OUTLET)] = layer_g[-1]
    lx, ly = lattice_box(nc, nr)
    sol = _solve(net, g, n, backend, box=(lx, ly))
    q_col = 1.5 / np.sum(1.0 / layer_g)
    assert sol.inlet_flow == pytest.approx(nc * q_col, rel=1e-12)
    assert np.max(np.abs(sol.throat_flow[horiz])) <= 1e-12 * q_col


def random_lattice_conductances(net: Net, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.exp(rng.uniform(-3.0, 3.0, net.pores.shape[0])) * 1e-15


@pytest.mark.parametrize("backend", BACKENDS)
def test_mass_conservation_every_pore(backend):
    nc, nr = 20, 15
    net, n = square_lattice(nc, nr)
    g = random_lattice_conductances(net)
    sol = _solve(net, g, n, backend, box=lattice_box(nc, nr))
    imbalance = pore_mass_balance(net, sol, n)
    # relative to the total flow: a stagnant pore's own throughput can be arbitrarily small,
    # below the round-off of the pressure differences that define its throat flows
    assert np.max(np.abs(imbalance)) <= 1e-12 * sol.inlet_flow
    # lagged-preconditioner reuse path: still conservative after the values change
    if backend == "petsc":
        solver = PressureSolver("petsc")
        solver.solve(net, g, n, 2.0, 0.5, *lattice_box(nc, nr), D, MU)
        g2 = g * np.exp(0.01 * np.random.default_rng(1).standard_normal(g.size))
        again = solver.solve(net, g2, n, 2.0, 0.5, *lattice_box(nc, nr), D, MU)
        assert not again.refreshed
        assert np.max(np.abs(pore_mass_balance(net, again, n))) <= 1e-12 * again.inlet_flow
    assert abs(sol.inlet_flow - sol.outlet_flow) <= 1e-12 * sol.inlet_flow


@requires_petsc
def test_petsc_and_scipy_agree():
    nc, nr = 25, 18
    net, n = square_lattice(nc, nr)
    g = random_lattice_conductances(net, 1)
    box = lattice_box(nc, nr)
    a = _solve(net, g, n, "petsc", box=box)
    b = _solve(net, g, n, "scipy", box=box)
    assert a.backend == "petsc" and b.backend == "scipy"
    np.testing.assert_allclose(a.pressure, b.pressure, rtol=1e-10, atol=1e-10 * 1.5)
    qs = np.max(np.abs(b.throat_flow))
    np.testing.assert_allclose(a.throat_flow, b.throat_flow, rtol=0, atol=1e-10 * qs)
    assert a.kappa_macro == pytest.approx(b.kappa_macro, rel=1e-10)


@requires_petsc
@pytest.mark.parametrize("pc", ["cholesky", "icc", "gamg"])
def test_reuse_matches_fresh_after_value_change(pc):
    nc, nr = 16, 12
    net, n = square_lattice(nc, nr)
    box = lattice_box(nc, nr)
    solver = PressureSolver("petsc", rtol=1e-12, pc=pc)
    g = random_lattice_conductances(net, 2)
    rng = np.random.default_rng(5)
    first = solver.solve(net, g, n, 2.0, 0.5, *box, D, MU)
    assert first.refreshed
    for _ in range(6):
        g = g * np.exp(0.05 * rng.standard_normal(g.size))
        reused = solver.solve(net, g, n, 2.0, 0.5, *box, D, MU)
        fresh = _solve(net, g, n, "scipy", box=box)
        np.testing.assert_allclose(reused.pressure, fresh.pressure, rtol=0, atol=1e-10 * 2.0)
        assert reused.kappa_macro == pytest.approx(fresh.kappa_macro, rel=1e-10)
    assert solver.stats["topology_builds"] == 1
    # a large change: the lagged preconditioner is rebuilt if needed, the answer stays exact
    g = random_lattice_conductances(net, 9)
    big = solver.solve(net, g, n, 2.0, 0.5, *box, D, MU)
    assert big.kappa_macro == pytest.approx(
        _solve(net, g, n, "scipy", box=box).kappa_macro, rel=1e-10
    )
    solver.close()
    again = solver.solve(net, g, n, 2.0, 0.5, *box, D, MU)  # usable after close()
    assert again.kappa_macro == pytest.approx(big.kappa_macro, rel=1e-10)


@requires_petsc
def test_reuse_across_topology_change():
    nc, nr = 10, 8
    net, n = square_lattice(nc, nr)
    box = lattice_box(nc, nr)
    solver = PressureSolver("petsc")
    g = random_lattice_conductances(net, 4)
    solver.solve(net, g, n, 1.0, 0.0, *box, D, MU)
    # "flip": rewire one horizontal throat to a diagonal (same counts)
    pores = net.pores.copy()
    pores[0] = [0, nc + 1]
    net2 = replace(net, pores=pores)
    sol = solver.solve(net2, g, n, 1.0, 0.0, *box, D, MU)
    ref = solve_flow(net2, g, n, 1.0, 0.0, *box, D, MU, backend="scipy")
    assert solver.stats["topology_builds"] == 2
    assert sol.kappa_macro == pytest.approx(ref.kappa_macro, rel=1e-10)
    np.testing.assert_allclose(sol.pressure, ref.pressure, atol=1e-10)
    # a different number of pores: everything is rebuilt
    net3, n3 = square_lattice(nc + 3, nr + 2)
    g3 = random_lattice_conductances(net3, 5)
    box3 = lattice_box(nc + 3, nr + 2)
    sol3 = solver.solve(net3, g3, n3, 1.0, 0.0, *box3, D, MU)
    ref3 = solve_flow(net3, g3, n3, 1.0, 0.0, *box3, D, MU, backend="scipy")
    assert sol3.kappa_macro == pytest.approx(ref3.kappa_macro, rel=1e-10)
    back = solver.solve(net2, g, n, 1.0, 0.0, *box, D, MU)
    assert back.kappa_macro == pytest.approx(ref.kappa_macro, rel=1e-10)


@pytest.mark.parametrize("backend", BACKENDS)
def test_disconnected_pores_are_a_solver_error(backend):
    nc, nr = 6, 5
    net, n = square_lattice(nc, nr)
    # two extra pores joined to each other only
    pores = np.concatenate([net.pores, [[n, n + 1]]])
    e = pores.shape[0]
    net2 = Net(
        net.grains[:1].repeat(e, 0),
        pores,
        np.full(e, net.width[0]),
        np.full(e, net.length[0]),
        np.concatenate([net.direction, [[1.0, 0.0]]]),
        net.barycentres,
    )
    with pytest.raises(SolverError, match="connected to neither the inlet nor the outlet"):
        solve_flow(net2, np.full(e, 1e-15), n + 2, 1.0, 0.0, 1.0, 1.0, D, MU, backend=backend)


@requires_petsc
def test_petsc_nonconvergence_is_a_solver_error():
    nc, nr = 20, 20
    net, n = square_lattice(nc, nr)
    solver = PressureSolver("petsc", pc="icc", max_iterations=2)
    with pytest.raises(SolverError, match="did not converge"):
        solver.solve(net, random_lattice_conductances(net), n, 1.0, 0.0, 1.0, 1.0, D, MU)


def test_bad_input_is_input_error():
    net, n = square_lattice(4, 4)
    g = np.full(net.pores.shape[0], 1e-15)
    with pytest.raises(InputError, match="p_in - p_out"):
        solve_flow(net, g, n, 0.0, 0.0, 1.0, 1.0, D, MU)
    bad = g.copy()
    bad[3] = 0.0
    with pytest.raises(InputError, match="throat 3"):
        solve_flow(net, bad, n, 1.0, 0.0, 1.0, 1.0, D, MU)
    with pytest.raises(InputError, match="throats.pores values"):
        solve_flow(replace(net, pores=net.pores - 5), g, n, 1.0, 0.0, 1.0, 1.0, D, MU)
    with pytest.raises(InputError, match="backend"):
        PressureSolver("cupy")


def test_throat_conductance_formula():
    from porenet.curve import PermeabilityCurve

    curve = PermeabilityCurve.load()
    w = np.array([1.0, 1.3, 2.0, 3.5]) * D
    ln = np.array([20e-6, 30e-6, 25e-6, 40e-6])
    g = throat_conductance(w, ln, D, MU, curve)
    expected = w * D * curve.kappa_over_d2(w / D) * D**2 / (MU * ln)
    np.testing.assert_allclose(g, expected, rtol=1e-14)
    with pytest.raises(InputError, match="w/d"):
        throat_conductance(np.array([0.9 * D]), np.array([1e-5]), D, MU, curve)
    with pytest.raises(InputError, match="length"):
        throat_conductance(w, np.array([1e-5, 0.0, 1e-5, 1e-5]), D, MU, curve)


@requires_petsc
def test_solution_is_frozen():
    net, n = square_lattice(4, 4)
    sol = solve_flow(net, np.full(net.pores.shape[0], 1e-15), n, 1.0, 0.0, 1.0, 1.0, D, MU)
    assert isinstance(sol, FlowSolution)
    with pytest.raises(ValueError):
        sol.pressure[0] = 3.0


@requires_petsc
@settings(max_examples=25, deadline=None)
@given(
    n=st.integers(min_value=1, max_value=40),
    extra=st.integers(min_value=0, max_value=60),
    seed=st.integers(min_value=0, max_value=2**32 - 1),
)
def test_random_graphs_conserve_mass_and_backends_agree(n, extra, seed):
    """Random connected pore graphs (a random tree plus extra edges, random reservoir ties)."""
    rng = np.random.default_rng(seed)
    parent = [rng.integers(0, i) for i in range(1, n)]
    edges = [[i, int(p)] for i, p in zip(range(1, n), parent, strict=True)]
    edges += rng.integers(0, n, (extra, 2)).tolist()
    k_in = rng.integers(1, n + 1)
    edges += [[int(i), INLET] for i in rng.integers(0, n, k_in)]
    edges += [[OUTLET, int(i)] for i in rng.integers(0, n, rng.integers(1, n + 1))]
    pores = np.array(edges, dtype=np.int64)
    e = pores.shape[0]
    ang = rng.uniform(0, 2 * np.pi, e)
    net = Net(
        np.zeros((e, 2), dtype=np.int64),
        pores,
        np.full(e, 40e-6),
        np.full(e, 40e-6),
        np.stack([np.cos(ang), np.sin(ang)], axis=1),
        np.zeros((n, 2)),
    )
    g = np.exp(rng.uniform(-4, 4, e)) * 1e-15
    a = solve_flow(net, g, n, 1.0, 0.0, 1e-3, 1e-3, D, MU, backend="petsc")
    b = solve_flow(net, g, n, 1.0, 0.0, 1e-3, 1e-3, D, MU, backend="scipy")
    np.testing.assert_allclose(a.pressure, b.pressure, rtol=0, atol=1e-10)
    assert a.kappa_macro == pytest.approx(b.kappa_macro, rel=1e-10, abs=1e-30)
    for sol in (a, b):
        imbalance = pore_mass_balance(net, sol, n)
        # random graphs with conductances over e^8: the direct solve's round-off floor is
        # ~1e-12·Q_total, so allow 1e-11 here (the lattice tests hold 1e-12)
        assert np.max(np.abs(imbalance)) <= 1e-11 * max(sol.inlet_flow, 1e-300) + 1e-40
        assert sol.inlet_flow == pytest.approx(sol.outlet_flow, rel=1e-11, abs=1e-30)


def test_conductance_cache_equals_a_fresh_evaluation_bitwise():
    """Recomputing only the changed throats gives bitwise the full evaluation: unchanged,
    few changed (the cached path), many changed, a new size, and a throat that moved to
    another position with the same (w, l)."""
    from porenet.curve import PermeabilityCurve
    from porenet.flow import ConductanceCache, throat_conductance

    curve = PermeabilityCurve.load()
    d, mu = 30e-6, 1e-3
    rng = np.random.default_rng(5)
    w = d * rng.uniform(1.0, 3.0, 400)
    ln = d * rng.uniform(0.3, 2.0, 400)
    cache = ConductanceCache(d, mu, curve)
    few = w.copy()
    few[[3, 77]] *= 1.0 + 1e-15
    many = w * (1.0 + rng.normal(0, 1e-3, w.size))
    swapped = w.copy()
    swapped[[10, 11]] = swapped[[11, 10]]
    for wi, li in ((w, ln), (w, ln), (few, ln), (many, ln), (w[:300], ln[:300]), (swapped, ln)):
        got = cache(wi, li)
        np.testing.assert_array_equal(got, throat_conductance(wi, li, d, mu, curve))
    cache(swapped, ln)
    bad = swapped.copy()
    bad[123] = 0.5 * d  # overlapping grains, on the cached (few changed) path
    with pytest.raises(InputError, match="w/d = 0.5 "):
        cache(bad, ln)
    short = ln.copy()
    short[123] = 0.0  # the error names the throat by its index in the whole array
    with pytest.raises(InputError, match="throat 123 has length"):
        cache(swapped, short)
