"""Navier–Stokes (Newton) in the channel cell and the Darcy check."""

from __future__ import annotations

import pytest

from porenet.errors import SolverError
from stokes_cell.geometry import CellParams, MeshParams
from stokes_cell.navier_stokes import (
    NavierStokesCell,
    darcy_study,
    dp_for_reynolds,
    reynolds_study,
)

CELL = CellParams(w_over_d=1.5, gap=0.04, symmetry=True)
MESH = MeshParams(h=0.6)


@pytest.fixture(scope="module")
def ns():
    s = NavierStokesCell(CELL, MESH)
    yield s
    s.destroy()


def test_newton_at_vanishing_re_recovers_stokes(ns):
    k_s = ns.stokes(CELL.dp)
    dp = dp_for_reynolds(1e-7, k_s, CELL, ns.rho)
    ns.scale_state(dp / CELL.dp)
    info = ns.newton(dp)
    r = ns.result(dp, info)
    assert r.Re == pytest.approx(1e-7, rel=1e-6)
    assert abs(r.ratio - 1.0) < 1e-8
    assert info.iterations <= 3 and info.corrections[-1] < 1e-11


def test_inertia_lowers_apparent_permeability(ns):
    k_s = ns.stokes(CELL.dp)
    dp = dp_for_reynolds(5.0, k_s, CELL, ns.rho)
    ns.scale_state(dp / CELL.dp)
    r = ns.result(dp, ns.newton(dp))
    assert 1.0 < r.Re < 5.0 and r.ratio < 0.99


def test_newton_non_convergence_is_an_error(ns):
    k_s = ns.stokes(CELL.dp)
    dp = dp_for_reynolds(20.0, k_s, CELL, ns.rho)
    with pytest.raises(SolverError, match="Newton did not converge"):
        ns.newton(dp, max_it=1)


def test_darcy_line():
    d = darcy_study(CELL, (1e-2, 1.0, 100.0), MESH)
    assert d["r2"] == pytest.approx(1.0, abs=1e-12)
    assert abs(d["intercept_over_U_max"]) < 1e-10
    assert d["max_rel_spread"] < 1e-10


def test_reynolds_study_small():
    out = reynolds_study(CELL, (1e-3, 3.0, 8.0), MESH, log=lambda m: None)
    ratios = [r["ratio"] for r in out["rows"]]
    assert abs(ratios[0] - 1) < 1e-5 and ratios[2] < ratios[1] < 1.0
    f = out["forchheimer"]
    assert f["kappa_F_over_d2"] == pytest.approx(out["kappa_stokes_over_d2"], rel=0.05)
    assert f["beta_m_inv"] > 0
