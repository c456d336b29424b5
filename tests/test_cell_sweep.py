"""The permeability sweep: Richardson/GCI, ε extrapolation, resumable sweep, shipped curve."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from porenet.curve import PermeabilityCurve, default_curve_path
from porenet.errors import InputError
from stokes_cell.sweep import (
    GCI_FS,
    GCI_FS_UNRELIABLE,
    EpsModel,
    StudyConfig,
    eps_extrapolate,
    observed_order,
    richardson,
    run_sweep,
    sweep_points,
)


@pytest.mark.parametrize("p", [1.0, 1.5, 2.0, 3.0])
@pytest.mark.parametrize("r", [math.sqrt(2.0), 2.0])
def test_richardson_recovers_known_order(p, r):
    f0, c, h0 = 0.0231, 0.7, 0.2
    hs = [h0 / r**k for k in range(3)]
    vals = [f0 + c * h**p for h in hs]
    rich = richardson(vals, r)
    assert rich.order == pytest.approx(p, rel=1e-9)
    assert rich.extrapolated == pytest.approx(f0, rel=1e-12)
    assert rich.monotone and rich.fs == GCI_FS
    # Roache: GCI_fine = Fs |f3 - f2| / (r^p - 1) / |f0| = Fs |f3 - f0| / |f0| here
    assert rich.gci_fine == pytest.approx(GCI_FS * c * hs[-1] ** p / f0, rel=1e-9)


def test_richardson_non_monotone_uses_formal_order_and_fs3():
    rich = richardson([1.0, 0.9, 0.95], 2.0)
    assert not rich.monotone and math.isnan(rich.order)
    assert rich.order_used == 2.0 and rich.fs == GCI_FS_UNRELIABLE
    assert rich.extrapolated == pytest.approx(0.95 + 0.05 / 3)
    assert math.isnan(observed_order(1.0, 1.0, 1.0, 2.0))
    with pytest.raises(InputError):
        richardson([1.0, 2.0], 2.0)
    with pytest.raises(InputError):
        richardson([1.0, 2.0, 3.0], 1.0)


def test_eps_extrapolation_is_exact_for_polynomials():
    gaps = [0.04, 0.02, 0.01]
    k = [0.021 + 0.3 * g - 2.0 * g * g for g in gaps]
    assert eps_extrapolate(gaps, k) == pytest.approx(0.021, rel=1e-12)
    assert eps_extrapolate(gaps[1:], k[1:]) == pytest.approx(2 * k[2] - k[1], rel=1e-12)
    assert eps_extrapolate([0.05], [3.0]) == 3.0


def test_sweep_points_dense_near_contact():
    xs = sweep_points(1.02, 3.0, 22)
    assert len(xs) == 22 and xs[0] == 1.02 and xs[-1] == 3.0
    assert np.all(np.diff(xs) > 0) and np.all(np.diff(np.diff(xs)) > 0)
    with pytest.raises(InputError, match="allowed 1 < lo < hi"):
        sweep_points(1.0, 3.0, 5)


def test_config_mesh_sequence():
    cfg = StudyConfig(h0=0.18, ratio=math.sqrt(2), levels=3, h0_width_scaling=1.5)
    assert cfg.hs(2.0) == pytest.approx([0.18, 0.18 / math.sqrt(2), 0.09], rel=1e-5)
    assert cfg.hs(1.05)[0] == pytest.approx(0.18 * 1.05 / 1.5, rel=1e-5)
    with pytest.raises(InputError, match="levels"):
        StudyConfig(levels=2).validate()


def _tiny_cfg():
    return StudyConfig(h0=0.6, ratio=1.5, levels=3, rtol=1e-9, h0_width_scaling=None)


def test_small_sweep_end_to_end_and_resume(tmp_path, monkeypatch):
    ws = [1.3, 2.0]
    eps = EpsModel(next_term_ratio=0.1)
    recs = run_sweep(tmp_path, ws, (0.08, 0.04), _tiny_cfg(), eps, log=lambda m: None)
    assert [r["w_over_d"] for r in recs] == ws
    for r in recs:
        assert 0 < r["kappa_over_d2"] < 1 / 3
        assert r["rel_error"] >= max(r["rel_error_mesh"], r["rel_error_eps"])
        assert len(r["kappa_levels_eps0"]) == 3
        k1 = r["per_gap"]["0.08"]["richardson"]["extrapolated"]
        k2 = r["per_gap"]["0.04"]["richardson"]["extrapolated"]
        assert k2 < k1  # a larger sphere (smaller gap) blocks more
        assert r["kappa_over_d2"] < k2
    assert recs[0]["kappa_over_d2"] < recs[1]["kappa_over_d2"]
    files = sorted(p.name for p in (tmp_path / "points").iterdir())
    assert len(files) == 2 and all(f.endswith(".json") for f in files)
    assert len(list((tmp_path / "solves").iterdir())) == 12
    assert not list(tmp_path.rglob("*.tmp"))

    # rerun: every point is skipped, no solve happens
    import stokes_cell.permeability as perm

    def boom(*a, **k):
        raise AssertionError("a finished point was solved again")

    monkeypatch.setattr(perm, "solve_cell", boom)
    lines = []
    again = run_sweep(tmp_path, ws, (0.08, 0.04), _tiny_cfg(), eps, log=lines.append)
    assert [r["kappa_over_d2"] for r in again] == [r["kappa_over_d2"] for r in recs]
    assert all("skip" in line for line in lines)
    # a lost point file is rebuilt from the solve cache, still without solving
    (tmp_path / "points" / files[0]).unlink()
    third = run_sweep(tmp_path, ws, (0.08, 0.04), _tiny_cfg(), eps, log=lambda m: None)
    assert third[0]["kappa_over_d2"] == pytest.approx(recs[0]["kappa_over_d2"], rel=1e-14)


def test_cli_sweep_and_bad_input(tmp_path, capsys):
    from stokes_cell.cli import main

    args = ["--out", str(tmp_path), "--h0", "0.6", "--ratio", "1.5", "--gap", "0.08"]
    assert main(["sweep", "--w-over-d", "1.5", *args]) == 0
    text = capsys.readouterr().out
    assert "[1/1] w/d=1.5000" in text  # progress line
    out = json.loads(text[text.index("\n{") + 1 :])
    assert out["points"] == 1 and out["max_rel_error"] > 0
    assert main(["sweep", "--w-over-d", "0.9:2", *args]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and "Traceback" not in err
    assert main(["sweep", "--w-over-d", "1.5", "--levels", "2", *args]) == 2
    # two gaps need the gap study's eps model: a missing file is a user error
    assert main(["sweep", "--w-over-d", "1.5", *args[:-1], "0.08", "0.04"]) == 2
    assert "gap study file" in capsys.readouterr().err


def test_shipped_curve_is_the_computed_one():
    c = PermeabilityCurve.load()
    doc = json.loads(default_curve_path().read_text())
    assert c.provisional is False and "PROVISIONAL" not in c.description
    assert c.w_over_d.size >= 20 and c.table_range[0] <= 1.02 and c.table_range[1] >= 3.0
    for key in ("dolfinx", "petsc", "gmsh", "commit", "date"):
        assert key in doc["provenance"]
    assert doc["cell"]["gap_epsilon"] == 0.0 and doc["cell"]["l_cell_over_w"] == 1.0
    for row in doc["table"]:
        assert row["rel_error"] == pytest.approx(
            math.hypot(row["rel_error_mesh"], row["rel_error_eps"]), rel=1e-12
        )
    # κ0 from the quartic lies below the first table point (κ grows with w/d)
    assert 0 < c.kappa0_over_d2 < c.table_kappa_over_d2[0] * 1.05


def test_adaptive_sweep_adds_levels(tmp_path):
    from dataclasses import replace

    cfg = replace(_tiny_cfg(), target_error=1e-12, max_levels=4)
    (rec,) = run_sweep(tmp_path, [1.5], (0.08,), cfg, None, log=lambda m: None)
    assert rec["levels_used"] == 4 and len(rec["per_gap"]["0.08"]["kappa_over_d2"]) == 4
    cfg = replace(_tiny_cfg(), target_error=0.5, max_levels=4)  # already met with 3
    (rec,) = run_sweep(tmp_path / "b", [1.5], (0.08,), cfg, None, log=lambda m: None)
    assert rec["levels_used"] == 3


def test_gap_study_small(tmp_path):
    from stokes_cell.sweep import gap_study

    doc = gap_study(
        tmp_path,
        _tiny_cfg(),
        ws=(1.5,),
        gaps=(0.16, 0.08, 0.04, 0.02),
        sweep_gaps=(0.08, 0.04, 0.02),
        log=lambda m: None,
    )
    (row,) = doc["rows"]
    k = [p["kappa_over_d2"] for p in row["per_gap"]]
    assert all(a > b for a, b in zip(k, k[1:], strict=False))  # kappa falls as eps -> 0
    assert len(row["orders_eps"]) == 2 and all(0.5 < o < 2.5 for o in row["orders_eps"])
    assert row["kappa0"] < k[-1]
    em = doc["eps_model"]
    assert em["source"] == "gap_study" and em["w_over_d"] == [1.5] and em["ratios"][0] >= 0
    assert (tmp_path / "gap_study.json").is_file()
    with pytest.raises(InputError, match="geometric"):
        gap_study(tmp_path, _tiny_cfg(), ws=(1.5,), gaps=(0.1, 0.05, 0.01), log=lambda m: None)
