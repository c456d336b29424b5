"""The permeability curve file: loader validation, interpolant, extrapolation, quartic."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from porenet.curve import (
    KAPPA_EMPTY_OVER_D2,
    PermeabilityCurve,
    curve_to_dict,
    default_curve_path,
    lubrication_estimate,
    pchip_derivatives,
    provisional_curve_dict,
    write_curve,
)
from porenet.errors import InputError


@pytest.fixture(scope="module")
def curve() -> PermeabilityCurve:
    return PermeabilityCurve.load()


@pytest.fixture
def doc() -> dict:
    return json.loads(default_curve_path().read_text())


def _write(tmp_path, data, name="curve.json"):
    p = tmp_path / name
    p.write_text(json.dumps(data) if not isinstance(data, str) else data)
    return p


def test_shipped_file_loads_and_is_labelled(curve):
    assert curve.source.endswith("permeability_curve.json")
    assert curve.w_over_d.size >= 20
    lo, hi = curve.table_range
    assert lo <= 1.02 and hi >= 3.0
    if curve.provisional:
        assert "PROVISIONAL" in curve.description
    assert np.all(curve.rel_error > 0)
    w, k, e = curve.table_arrays()
    assert [r["w_over_d"] for r in curve.table] == w.tolist()


def test_provisional_file_is_the_documented_estimate(curve, doc):
    """The shipped provisional table is exactly the lubrication estimate (nothing tuned)."""
    if not doc["provisional"]:
        pytest.skip("the computed Stokes-cell curve has replaced the provisional one")
    fresh = provisional_curve_dict()
    numeric = ("table", "polynomial", "kappa0_over_d2", "polynomial_max_rel_residual")
    assert {k: v for k, v in fresh.items() if k not in numeric} == {
        k: v for k, v in doc.items() if k not in numeric
    }
    np.testing.assert_allclose(fresh["polynomial"], doc["polynomial"], rtol=1e-8)
    assert fresh["kappa0_over_d2"] == pytest.approx(doc["kappa0_over_d2"], rel=1e-10)
    assert fresh["polynomial_max_rel_residual"] == pytest.approx(
        doc["polynomial_max_rel_residual"], rel=1e-6
    )
    for a, b in zip(fresh["table"], doc["table"], strict=True):
        assert a["w_over_d"] == b["w_over_d"] and a["rel_error"] == b["rel_error"]
        assert a["kappa_over_d2"] == pytest.approx(b["kappa_over_d2"], rel=1e-12)
    x = curve.w_over_d[[0, 7, -1]]
    np.testing.assert_allclose(
        curve.table_kappa_over_d2[[0, 7, -1]], [lubrication_estimate(v) for v in x], rtol=1e-12
    )


def test_interpolant_passes_through_table_and_is_monotone(curve):
    np.testing.assert_allclose(
        curve.kappa_over_d2(curve.w_over_d), curve.table_kappa_over_d2, rtol=1e-13
    )
    x = np.linspace(1.0, 6.0, 50001)
    k = curve.kappa_over_d2(x)
    assert np.all(np.diff(k) >= 0)
    assert np.all(k > 0) and np.all(k <= KAPPA_EMPTY_OVER_D2)


def test_interpolant_matches_scipy_pchip(curve):
    from scipy.interpolate import PchipInterpolator

    ref = PchipInterpolator(curve.w_over_d, np.log(curve.table_kappa_over_d2))
    x = np.linspace(*curve.table_range, 3001)
    np.testing.assert_allclose(curve.kappa_over_d2(x), np.exp(ref(x)), rtol=1e-13)
    rng = np.random.default_rng(0)
    xs = np.sort(rng.uniform(0, 5, 12))
    ys = np.cumsum(rng.uniform(-1, 2, 12))
    np.testing.assert_allclose(
        pchip_derivatives(xs, ys),
        PchipInterpolator(xs, ys).derivative()(xs),
        rtol=1e-12,
        atol=1e-12,
    )


def test_extrapolation_rules(curve):
    x1, xn = curve.table_range
    k1 = curve.table_kappa_over_d2[0]
    slope = curve._slope[0]
    # below the table: log-linear with the end slope
    for x in (1.0, 0.5 * (1.0 + x1)):
        assert curve.kappa_over_d2(x) == pytest.approx(k1 * np.exp(slope * (x - x1)), rel=1e-13)
    assert curve.kappa_over_d2(1.0 - 5e-7) > 0  # round-off of touching grains is accepted
    # above: continuous, increasing, tends to the empty channel d²/3
    kn = curve.table_kappa_over_d2[-1]
    assert curve.kappa_over_d2(xn * (1 + 1e-12)) == pytest.approx(kn, rel=1e-9)
    assert curve.kappa_over_d2(1e6) == pytest.approx(KAPPA_EMPTY_OVER_D2, rel=1e-9)
    x = 2 * xn
    expected = KAPPA_EMPTY_OVER_D2 - (KAPPA_EMPTY_OVER_D2 - kn) / 4
    assert curve.kappa_over_d2(x) == pytest.approx(expected, rel=1e-13)
    assert curve.kappa_ratio(x) == pytest.approx(expected / curve.kappa0_over_d2, rel=1e-13)


def test_overlap_is_rejected(curve):
    with pytest.raises(InputError, match=r"w/d = 0\.9.*grains cannot overlap"):
        curve.kappa_over_d2(np.array([1.2, 0.9, 1.5]))
    with pytest.raises(InputError, match="nan"):
        curve.kappa_over_d2(np.array([1.2, np.nan]))


def test_polynomial_reproduces_table_within_stated_residual(curve):
    a, b = curve.polynomial_range
    inside = (curve.w_over_d >= a) & (curve.w_over_d <= b)
    assert inside.sum() >= 5
    fit = curve.polynomial_ratio(curve.w_over_d[inside]) * curve.kappa0_over_d2
    rel = np.abs(fit / curve.table_kappa_over_d2[inside] - 1)
    assert rel.max() <= curve.polynomial_max_rel_residual * (1 + 1e-9)
    assert curve.polynomial_ratio(1.05 if a <= 1.05 else a) > 0


def test_polynomial_is_never_extrapolated(curve):
    a, b = curve.polynomial_range
    with pytest.raises(InputError, match="outside the quartic's fit range"):
        curve.polynomial_ratio(np.array([a, b + 0.1]))
    with pytest.raises(InputError, match="fit range"):
        curve.polynomial_ratio(1.0)


def test_malformed_file(tmp_path):
    p = _write(tmp_path, "{not json", "bad.json")
    with pytest.raises(InputError, match=r"bad\.json.*not valid JSON"):
        PermeabilityCurve.load(p)
    with pytest.raises(InputError, match="does not exist"):
        PermeabilityCurve.load(tmp_path / "missing.json")
    with pytest.raises(InputError, match="top level must be a JSON object"):
        PermeabilityCurve.load(_write(tmp_path, "[1, 2]", "list.json"))


def test_wrong_schema_and_version(tmp_path, doc):
    d = copy.deepcopy(doc)
    d["schema_version"] = 2
    with pytest.raises(
        InputError, match=r"v2\.json.*schema_version = 2 is not supported.*version 1"
    ):
        PermeabilityCurve.load(_write(tmp_path, d, "v2.json"))
    d = copy.deepcopy(doc)
    d["schema"] = "something.else"
    with pytest.raises(InputError, match="schema = 'something.else'"):
        PermeabilityCurve.load(_write(tmp_path, d))


def test_missing_key(tmp_path, doc):
    del doc["kappa0_over_d2"]
    with pytest.raises(InputError, match=r"missing key\(s\) \['kappa0_over_d2'\]"):
        PermeabilityCurve.load(_write(tmp_path, doc))


@pytest.mark.parametrize(
    ("row", "key", "value", "match"),
    [
        (0, "w_over_d", 0.95, r"w_over_d = 0\.95 is below the physical limit 1"),
        (3, "kappa_over_d2", -0.01, r"kappa_over_d2 = -0\.01 is out of range"),
        (3, "kappa_over_d2", 0.5, r"kappa_over_d2 = 0\.5 is out of range"),
        (5, "kappa_over_d2", 1e-4, "must not decrease"),
        (5, "w_over_d", 1.0, "must increase strictly"),
        (2, "rel_error", -0.1, "rel_error"),
        (2, "rel_error", "big", "not a finite number"),
    ],
)
def test_bad_table(tmp_path, doc, row, key, value, match):
    doc["table"][row][key] = value
    with pytest.raises(InputError, match=match):
        PermeabilityCurve.load(_write(tmp_path, doc))


def test_lying_residual_and_unknown_rules(tmp_path, doc):
    d = copy.deepcopy(doc)
    d["polynomial_max_rel_residual"] = 1e-6
    with pytest.raises(InputError, match="more than the stated"):
        PermeabilityCurve.load(_write(tmp_path, d))
    d = copy.deepcopy(doc)
    d["extrapolation"]["above"] = "polynomial"
    with pytest.raises(InputError, match="extrapolation.above"):
        PermeabilityCurve.load(_write(tmp_path, d))
    d = copy.deepcopy(doc)
    d["interpolant"]["kind"] = "linear"
    with pytest.raises(InputError, match="pchip_log"):
        PermeabilityCurve.load(_write(tmp_path, d))


def test_write_curve_roundtrip_and_atomicity(tmp_path):
    rows = [
        {"w_over_d": x, "kappa_over_d2": lubrication_estimate(x), "rel_error": 0.01, "gci": 0.004}
        for x in np.linspace(1.02, 3.0, 21)
    ]
    data = curve_to_dict(
        rows,
        description="test sweep",
        provisional=False,
        cell={"gap_epsilon": 0.01, "l_cell_over_w": 1.0, "element": "P2-P1", "solver": "lu"},
        provenance={"commit": "abc"},
    )
    p = write_curve(tmp_path / "sub" / "curve.json", data)
    c = PermeabilityCurve.load(p)
    assert not c.provisional and c.data["table"][0]["gci"] == 0.004
    assert list(p.parent.iterdir()) == [p]  # no temp file left behind
    bad = copy.deepcopy(data)
    bad["table"][0]["w_over_d"] = 0.5
    bad["table"].sort(key=lambda r: r["w_over_d"])
    with pytest.raises(InputError, match="below the physical limit"):
        write_curve(p, bad)
    assert PermeabilityCurve.load(p).w_over_d[0] == pytest.approx(1.02)  # old file intact


def test_kappa_over_d2_is_fast(curve):
    import time

    w = np.random.default_rng(0).uniform(1.0, 2.6, 5000)
    curve.kappa_over_d2(w)
    t = time.perf_counter()
    for _ in range(50):
        curve.kappa_over_d2(w)
    assert (time.perf_counter() - t) / 50 < 5e-3  # generous bound; ~0.15 ms measured
