"""Verification of the Taylor–Hood channel-cell solver (fast, default run, both routes)."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("gmsh")
dx = pytest.importorskip("stokes_cell._dolfinx")

from stokes_cell.geometry import (  # noqa: E402
    ArrayParams,
    CellParams,
    MeshParams,
)
from stokes_cell.permeability import (  # noqa: E402
    darcy_check,
    hasimoto_K,
    make_cell_solver,
    manufactured_errors,
    solve_array,
    solve_cell,
)
from stokes_cell.solvers import SolverParams  # noqa: E402

ufl = dx.ufl
DIRECT = SolverParams(method="direct")


def test_empty_channel_half_poiseuille_exact():
    """No sphere: no-slip bottom, free-slip top, symmetric sides, pressure in/out.
    kappa = d^2/3 and u_z = G/(2 mu) y (2d - y): P2 contains the solution exactly."""
    cell = CellParams(w_over_d=1.5, sphere=False, dp=2.0, mu=1e-3)
    cm, cs = make_cell_solver(cell, MeshParams(h=0.5), DIRECT)
    try:
        info = cs.solve({"inlet": cell.dp, "outlet": 0.0})
        from stokes_cell.permeability import cell_result

        r = cell_result(cell, cs, info, cell.dp)
        assert abs(r.kappa_over_d2 * 3.0 - 1.0) < 1e-8
        assert r.mass_defect < 1e-8
        # profile in scaled coordinates (y in units of d, same mu and dp)
        x = ufl.SpatialCoordinate(cm.mesh)
        G = cell.dp / cm.length
        ue = ufl.as_vector((0.0, 0.0, G / (2 * cell.mu) * x[1] * (2.0 - x[1])))
        e = cs.pb.u - ue
        comm = cm.mesh.comm
        err = dx.assemble_scalar(dx.form(ufl.inner(e, e) * ufl.dx), comm)
        ref = dx.assemble_scalar(dx.form(ufl.inner(ue, ue) * ufl.dx), comm)
        assert math.sqrt(err / ref) < 1e-8
        pe = cell.dp * (1.0 - x[2] / cm.length)
        ep = cs.pb.p - pe
        perr = dx.assemble_scalar(dx.form(ep * ep * ufl.dx), comm)
        pref = dx.assemble_scalar(dx.form(pe * pe * ufl.dx), comm)
        assert math.sqrt(perr / pref) < 1e-8
    finally:
        cs.destroy()


def test_manufactured_solution_rates():
    """Observed rates over three refinements: 3 (u, L2), 2 (u, H1), 2 (p, L2)."""
    ns = [4, 8, 16]
    errs = [manufactured_errors(n) for n in ns]
    for key, expected in (("u_L2", 3.0), ("u_H1", 2.0), ("p_L2", 2.0)):
        rates = [
            math.log(errs[i][key] / errs[i + 1][key]) / math.log(ns[i + 1] / ns[i])
            for i in range(len(ns) - 1)
        ]
        print(key, [e[key] for e in errs], rates)
        assert abs(rates[-1] - expected) < 0.3, (key, rates)


def test_simple_cubic_array_matches_hasimoto():
    """K = F/(6 pi mu a U) within 1 % of Hasimoto's dilute series at c = 0.01 (where the
    series' next terms are ~1e-5)."""
    c = 0.01
    r = solve_array(ArrayParams(solid_fraction=c), MeshParams(h=0.4), SolverParams(rtol=1e-9))
    assert abs(r.K / hasimoto_K(c) - 1.0) < 0.01, (r.K, hasimoto_K(c))
    assert r.mass_defect < 1e-6


def test_darcy_kappa_independent_of_dp():
    """kappa independent of dp to 1e-8 over four decades; U linear in dp through 0."""
    chk = darcy_check(
        CellParams(w_over_d=1.5), (1e-2, 1e-1, 1.0, 1e1, 1e2), MeshParams(h=0.45), DIRECT
    )
    assert chk.max_rel_spread < 1e-8
    assert chk.r2 > 1.0 - 1e-12
    assert abs(chk.intercept) < 1e-8 * abs(chk.slope) * 100.0


def test_symmetry_half_cell_matches_full_cell():
    """The plane x = w/2 through the sphere centre is a mirror plane: the half cell gives the
    full cell's kappa within the discretization error (meshes differ, same h)."""
    mp = MeshParams(h=0.3)
    full = solve_cell(CellParams(w_over_d=1.5), mp, DIRECT)
    half = solve_cell(CellParams(w_over_d=1.5, symmetry=True), mp, DIRECT)
    assert abs(half.kappa / full.kappa - 1.0) < 5e-3, (half.kappa, full.kappa)


def test_direct_and_iterative_agree():
    cell = CellParams(w_over_d=1.5)
    mp = MeshParams(h=0.4)
    rd = solve_cell(cell, mp, DIRECT)
    ri = solve_cell(cell, mp, SolverParams(method="iterative", rtol=1e-10))
    assert abs(ri.kappa / rd.kappa - 1.0) < 1e-6
    assert ri.iterations > 1
    assert ri.residual < 1e-6


def test_gamg_velocity_preconditioner_agrees():
    """GAMG (block size 3, translation near-null space) exists on both routes."""
    cell = CellParams(w_over_d=2.0, gap=0.1)
    mp = MeshParams(h=0.5)
    rd = solve_cell(cell, mp, DIRECT)
    rg = solve_cell(cell, mp, SolverParams(method="iterative", amg="gamg", rtol=1e-10))
    assert abs(rg.kappa / rd.kappa - 1.0) < 1e-6


def test_solver_failure_raises():
    from porenet.errors import SolverError

    with pytest.raises(SolverError, match="did not converge"):
        solve_cell(CellParams(), MeshParams(h=0.5), SolverParams(max_it=3))


def test_parameters_validated():
    from porenet.errors import InputError

    for kw, name in (
        ({"w_over_d": 1.0}, "w_over_d"),
        ({"gap": 0.0}, "gap"),
        ({"gap": 0.21}, "gap"),
        ({"length_over_width": -1.0}, "length_over_width"),
    ):
        with pytest.raises(InputError, match=name):
            CellParams(**kw).validate()
    with pytest.raises(InputError, match="mesh_size"):
        MeshParams(h=0.0).validate()
    with pytest.raises(InputError, match="solid_fraction"):
        ArrayParams(solid_fraction=0.6).validate()
    assert np.isfinite(hasimoto_K(0.01))


def test_p3_p2_available():
    """P3/P2 Taylor–Hood (for checks) reproduces the empty channel as well."""
    r = solve_cell(CellParams(w_over_d=1.2, sphere=False), MeshParams(h=0.8, degree=3), DIRECT)
    assert abs(r.kappa_over_d2 * 3.0 - 1.0) < 1e-8


@pytest.mark.slow
def test_default_mesh_within_one_percent():
    """Mesh study at w/d = 1.5: the default h is within 1 % of the Richardson limit."""
    from stokes_cell.geometry import DEFAULT_H

    r = math.sqrt(2.0)
    hs = [DEFAULT_H, DEFAULT_H / r, DEFAULT_H / r**2]
    k = [solve_cell(CellParams(), MeshParams(h=h), SolverParams()).kappa_over_d2 for h in hs]
    p = math.log((k[0] - k[1]) / (k[1] - k[2])) / math.log(r)
    k_inf = k[2] - (k[1] - k[2]) / (r**p - 1.0)
    print("kappa/d2", k, "order", p, "limit", k_inf)
    assert 1.0 < p < 3.0
    assert abs(k[0] / k_inf - 1.0) < 0.01


def test_array_octant_matches_full_cell():
    """The octant (mirror planes x, y = L/2; mean pressure dp/2 on the mid-plane z = L/2)
    gives the full cell's K, and its surface drag with the mid-plane pressure subtracted,
    within the discretization tolerance (the meshes differ, same h)."""
    c, mp, sp = 0.343, MeshParams(h=0.3), SolverParams(rtol=1e-10)
    full = solve_array(ArrayParams(solid_fraction=c), mp, sp)
    octant = solve_array(ArrayParams(solid_fraction=c, symmetry=True), mp, sp)
    assert octant.dofs < full.dofs / 4
    assert abs(octant.K / full.K - 1.0) < 2e-3, (octant.K, full.K)
    # the surface drag is the less accurate functional: the two cells differ by less than
    # its own discretization error (its distance from the force-balance K)
    assert abs(octant.K_surface - full.K_surface) < abs(full.K_surface - full.K)
    assert octant.mass_defect < 1e-6


def test_converged_array_coarse_series_within_its_error():
    """A coarse converged series (h0 = 0.4) at c = 0.216: K within its stated error (GCI)
    plus the table's rounding of Zick & Homsy's 7.442."""
    from stokes_cell.converged import ArraySeries, converged_array
    from stokes_cell.permeability import published_K

    out = converged_array(ArrayParams(solid_fraction=0.216), ArraySeries(h0=0.4))
    ref = published_K(0.216)
    assert ref["source"].startswith("Zick & Homsy") and ref["K"] == 7.442
    assert out["rel_error"] == out["richardson"]["gci_fine"] > 0
    assert out["K"] == out["richardson"]["extrapolated"]
    assert abs(out["K"] / ref["K"] - 1.0) <= out["rel_error"] + ref["rounding"], out["K"]


def test_meshing_leaves_ctrl_c_to_python():
    """gmsh ≥ 4.9 sets SIGINT to its default action and 4.15 does not restore Python's
    handler: after a cell is meshed Ctrl-C must still raise KeyboardInterrupt."""
    import signal

    from stokes_cell.geometry import create_cell_mesh

    before = signal.getsignal(signal.SIGINT)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        create_cell_mesh(CellParams(w_over_d=1.5, sphere=False), MeshParams(h=0.5))
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, before)
