"""OpenPNM-style export: keys, conventions, and an independent scipy re-solve."""

from __future__ import annotations

import numpy as np
import pytest
from test_flow import MU, D, lattice_box, random_lattice_conductances, square_lattice

from porenet.errors import InputError
from porenet.export import export_openpnm, resolve_export
from porenet.flow import solve_flow


@pytest.mark.parametrize("backend", ["scipy", "petsc"])
def test_export_resolves_to_same_kappa(tmp_path, backend):
    if backend == "petsc":
        pytest.importorskip("petsc4py")
    nc, nr = 14, 11
    net, n = square_lattice(nc, nr)
    g = random_lattice_conductances(net, 7)
    lx, ly = lattice_box(nc, nr)
    sol = solve_flow(net, g, n, 3.0, 1.0, lx, ly, D, MU, backend=backend)
    grains = np.random.default_rng(0).uniform(0, lx, (nc * nr, 2))
    path = export_openpnm(
        tmp_path / "net.npz", net, grains, g, sol, 3.0, 1.0, lx=lx, ly=ly, d=D, mu=MU
    )
    assert resolve_export(path) == pytest.approx(sol.kappa_macro, rel=1e-10)
    f = np.load(path)
    p = n + 2
    assert f["pore.coords"].shape == (p, 3) and np.all(f["pore.coords"][:, 2] == 0)
    assert f["pore.inlet"].dtype == bool and np.flatnonzero(f["pore.inlet"]).tolist() == [n]
    assert np.flatnonzero(f["pore.outlet"]).tolist() == [n + 1]
    bc = f["pore.pressure_bc"]
    assert np.isnan(bc[:n]).all() and bc[n] == 3.0 and bc[n + 1] == 1.0
    np.testing.assert_array_equal(f["pore.pressure"][:n], sol.pressure)
    conns = f["throat.conns"]
    assert conns.shape == (net.pores.shape[0], 2) and np.all(conns[:, 0] < conns[:, 1])
    assert conns.max() == n + 1
    np.testing.assert_array_equal(f["throat.hydraulic_conductance"], g[f["throat.project_index"]])
    # the stored flow is oriented along conns and matches the stored pressures
    pr = f["pore.pressure"]
    q = f["throat.hydraulic_conductance"] * (pr[conns[:, 0]] - pr[conns[:, 1]])
    np.testing.assert_allclose(f["throat.flow"], q, rtol=1e-12, atol=1e-12 * np.abs(q).max())
    for key in ("lx", "ly", "d", "mu", "delta_p", "kappa_macro"):
        assert f[f"network.{key}"].shape == ()
    assert float(f["network.delta_p"]) == 2.0
    assert f["network.grain_coords"].shape == (nc * nr, 2)
    # the inlet reservoir is drawn above the grains' centre of mass, the outlet below
    assert f["pore.coords"][n, 1] > f["pore.coords"][n + 1, 1]
    assert [q.name for q in tmp_path.iterdir()] == ["net.npz"]


def test_self_loop_reservoir_throat_is_dropped(tmp_path):
    from dataclasses import replace

    from porenet.flow import INLET

    nc, nr = 5, 4
    net, n = square_lattice(nc, nr)
    pores = np.concatenate([net.pores, [[INLET, INLET]]])
    e = pores.shape[0]
    net2 = replace(
        net,
        pores=pores,
        width=np.full(e, net.width[0]),
        length=np.full(e, net.length[0]),
        direction=np.concatenate([net.direction, [[0.0, 1.0]]]),
        grains=np.zeros((e, 2), dtype=np.int64),
    )
    g = np.full(e, 1e-15)
    lx, ly = lattice_box(nc, nr)
    sol = solve_flow(net2, g, n, 1.0, 0.0, lx, ly, D, MU, backend="scipy")
    assert sol.throat_flow[-1] == 0.0
    path = export_openpnm(
        tmp_path / "x.npz", net2, None, g, sol, 1.0, 0.0, lx=lx, ly=ly, d=D, mu=MU
    )
    f = np.load(path)
    assert f["throat.conns"].shape[0] == e - 1 and e - 1 not in f["throat.project_index"]
    assert resolve_export(path) == pytest.approx(sol.kappa_macro, rel=1e-10)


def test_resolve_export_errors(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        resolve_export(tmp_path / "nope.npz")
    np.savez(tmp_path / "bad.npz", x=np.zeros(3))
    with pytest.raises(InputError, match="lacks key"):
        resolve_export(tmp_path / "bad.npz")
