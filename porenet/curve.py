"""The permeability curve κ(w/d) of one channel cell, read from a versioned data file.

This module is the network's only contact with the Stokes cell study (DESIGN §1): the cell
sweep (``stokes_cell``) writes ``permeability_curve.json`` with :func:`write_curve`, and the
network reads it with :meth:`PermeabilityCurve.load` — without importing dolfinx.

Quantities (all dimensionless; SI enters only through the grain diameter d):

* ``w/d``  — channel width over grain diameter; the physical lower limit is 1 (grains touch);
* ``κ/d²`` — cell permeability over d², κ = μ·U·l_cell/Δp with U the superficial velocity;
* ``κ/κ0`` — permeability over κ0 = κ(w/d = 1) taken from the quartic fit, as in the paper.

Evaluation of κ/d² (:meth:`PermeabilityCurve.kappa_over_d2`), the rules the file must state
under ``"extrapolation"``:

* table range ``[x_1, x_n]``: monotone piecewise-cubic Hermite (PCHIP, Fritsch–Butland
  derivatives, identical to :class:`scipy.interpolate.PchipInterpolator`) of ln(κ/d²) in w/d.
  It passes through every table point and is monotone wherever the table is.
* ``1 ≤ w/d < x_1`` (``"below": "log_linear_end_slope"``): ln κ continued linearly with the
  interpolant's end slope at ``x_1``. This is a short interval (x_1 ≈ 1.02) that the table
  cannot cover exactly because the cell meshes degenerate at contact.
* ``w/d > x_n`` (``"above": "dilute_approach_empty_channel"``): the sphere becomes a dilute
  obstacle in a channel of height d, whose empty value (no-slip floor, free-slip lid) is
  κ∞/d² = 1/3. The permeability deficit of a dilute obstacle scales with its area fraction,
  ∝ (d/w)², so κ(x) = κ∞ − (κ∞ − κ_n)·(x_n/x)². This is continuous, increasing and bounded by
  the empty-channel value (κ can never exceed d²/3), so no throat gets an unphysical
  conductance however wide it becomes.
* ``w/d < 1 − 1e-6``: :class:`~porenet.errors.InputError` — grains cannot overlap. Values in
  ``[1 − 1e-6, 1)`` (round-off of touching grains) follow the log-linear rule.

The paper's quartic is kept for comparison only (:meth:`PermeabilityCurve.polynomial_ratio`);
it is evaluated only inside its fit range and never extrapolated.
"""

from __future__ import annotations

import functools
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from porenet.errors import InputError
from porenet.io import atomic_open

SCHEMA = "porenet.permeability_curve"
SCHEMA_VERSION = 1
#: κ/d² of the empty channel of height d (no-slip floor, free-slip lid): the upper bound
KAPPA_EMPTY_OVER_D2 = 1.0 / 3.0
#: tolerance below the physical limit w/d = 1 accepted as round-off of touching grains
W_OVER_D_TOLERANCE = 1e-6
INTERPOLANT_KIND = "pchip_log"
EXTRAPOLATION_RULES = {
    "below": "log_linear_end_slope",
    "above": "dilute_approach_empty_channel",
    "lower_limit_w_over_d": 1.0,
    "kappa_limit_over_d2": KAPPA_EMPTY_OVER_D2,
}
_EXTRAPOLATION_DOC = (
    "Between w/d = 1 and the first table point: ln(kappa) continued linearly with the "
    "interpolant's end slope. Above the last table point x_n: kappa = kappa_inf - "
    "(kappa_inf - kappa_n)*(x_n/x)^2 with kappa_inf/d^2 = 1/3 (empty channel of height d, "
    "no-slip floor, free-slip lid; deficit of a dilute obstacle ~ its area fraction). "
    "w/d < 1 - 1e-6 is an error (grains cannot overlap). The quartic is never extrapolated."
)
_REQUIRED = (
    "schema",
    "schema_version",
    "provisional",
    "description",
    "kappa0_over_d2",
    "polynomial",
    "polynomial_range",
    "polynomial_max_rel_residual",
    "table",
    "interpolant",
    "extrapolation",
    "cell",
    "provenance",
)


def default_curve_path() -> Path:
    """Path of the curve file shipped with the package (``porenet/data/permeability_curve.json``)."""
    try:
        from importlib.resources import files

        return Path(str(files("porenet") / "data" / "permeability_curve.json"))
    except (ImportError, TypeError, ModuleNotFoundError):  # pragma: no cover
        return Path(__file__).resolve().parent / "data" / "permeability_curve.json"


# --------------------------------------------------------------------------------------------
# monotone cubic Hermite interpolation (Fritsch–Butland, as scipy's PchipInterpolator)


def pchip_derivatives(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Knot derivatives of the monotone PCHIP through (x, y) (same rule as scipy).

    Interior: weighted harmonic mean of the neighbouring secants, zero where they differ in
    sign or one is zero. Ends: the shape-preserving three-point formula.
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    h = np.diff(x)
    delta = np.diff(y) / h
    m = np.zeros_like(y)
    if x.size == 2:
        m[:] = delta[0]
        return m
    w1 = 2.0 * h[1:] + h[:-1]
    w2 = h[1:] + 2.0 * h[:-1]
    same = (np.sign(delta[:-1]) * np.sign(delta[1:])) > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        harm = (w1 + w2) / (w1 / delta[:-1] + w2 / delta[1:])
    m[1:-1] = np.where(same, harm, 0.0)
    m[0] = _edge_derivative(h[0], h[1], delta[0], delta[1])
    m[-1] = _edge_derivative(h[-1], h[-2], delta[-1], delta[-2])
    return m


def _hermite_segments(x: np.ndarray, y: np.ndarray, m: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per-segment Horner coefficients of ln κ in (w/d − base), segments indexed by
    ``searchsorted(x, ·, 'right')``: 0 is the log-linear continuation below x_1, 1..n−1 the
    Hermite cubics, n the end value (replaced by the dilute rule for w/d > x_n)."""
    h = np.diff(x)
    delta = np.diff(y) / h
    base = np.concatenate([[x[0]], x[:-1], [x[-1]]])
    c0 = np.concatenate([[y[0]], y[:-1], [y[-1]]])
    c1 = np.concatenate([[m[0]], m[:-1], [0.0]])
    c2 = np.concatenate([[0.0], (3.0 * delta - 2.0 * m[:-1] - m[1:]) / h, [0.0]])
    c3 = np.concatenate([[0.0], (m[:-1] + m[1:] - 2.0 * delta) / h**2, [0.0]])
    return (np.array(x, dtype=float), base, c0, c1, c2, c3)


def _edge_derivative(h0: float, h1: float, d0: float, d1: float) -> float:
    d = ((2.0 * h0 + h1) * d0 - h0 * d1) / (h0 + h1)
    if np.sign(d) != np.sign(d0):
        return 0.0
    if np.sign(d0) != np.sign(d1) and abs(d) > abs(3.0 * d0):
        return 3.0 * d0
    return float(d)


# --------------------------------------------------------------------------------------------
# the curve


@dataclass(frozen=True, eq=False)  # arrays inside: compare fields explicitly
class PermeabilityCurve:
    """κ(w/d) of the channel cell: table, interpolant, extrapolation rules and the quartic.

    Build it with :meth:`load` (validated). Arrays are read-only. All inputs ``w_over_d`` are
    dimensionless; outputs are κ/d² (dimensionless) or κ/κ0.
    """

    source: str
    provisional: bool
    description: str
    kappa0_over_d2: float
    polynomial: tuple[float, ...]
    polynomial_range: tuple[float, float]
    polynomial_max_rel_residual: float
    w_over_d: np.ndarray
    table_kappa_over_d2: np.ndarray
    rel_error: np.ndarray
    _log_kappa: np.ndarray
    _slope: np.ndarray
    _segments: tuple[np.ndarray, ...]
    data: Mapping[str, Any]

    # ---------------------------------------------------------------------------- loading
    @classmethod
    def load(cls, path: str | os.PathLike[str] | None = None) -> PermeabilityCurve:
        """Read and validate a curve file (default: the one shipped with porenet).

        Raises :class:`InputError` naming the file and the offending value when the file is
        missing, not JSON, of another schema or version, lacks a key, or holds an invalid
        table (w/d < 1, not increasing, κ ≤ 0, κ above the empty-channel value d²/3, ...).
        """
        p = Path(path) if path is not None and str(path) != "" else default_curve_path()
        if not p.is_file():
            raise InputError(f"permeability curve file {str(p)!r} does not exist")
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise InputError(
                f"permeability curve file {str(p)!r} is not valid JSON: {exc}"
            ) from None
        return cls.from_dict(data, source=str(p))

    @classmethod
    def from_dict(cls, data: Any, source: str = "<dict>") -> PermeabilityCurve:
        """Validate a parsed curve document (see :func:`validate_curve_dict`) and build the curve."""
        validate_curve_dict(data, source)
        x = np.array([row["w_over_d"] for row in data["table"]], dtype=float)
        k = np.array([row["kappa_over_d2"] for row in data["table"]], dtype=float)
        e = np.array([row["rel_error"] for row in data["table"]], dtype=float)
        logk = np.log(k)
        slope = pchip_derivatives(x, logk)
        segments = _hermite_segments(x, logk, slope)
        for a in (x, k, e, logk, slope, *segments):
            a.setflags(write=False)
        return cls(
            source=source,
            provisional=bool(data["provisional"]),
            description=str(data["description"]),
            kappa0_over_d2=float(data["kappa0_over_d2"]),
            polynomial=tuple(float(c) for c in data["polynomial"]),
            polynomial_range=(
                float(data["polynomial_range"][0]),
                float(data["polynomial_range"][1]),
            ),
            polynomial_max_rel_residual=float(data["polynomial_max_rel_residual"]),
            w_over_d=x,
            table_kappa_over_d2=k,
            rel_error=e,
            _log_kappa=logk,
            _slope=slope,
            _segments=segments,
            data=data,
        )

    # ---------------------------------------------------------------------------- evaluation
    def kappa_over_d2(self, w_over_d: np.ndarray | float) -> np.ndarray:
        """κ/d² at the given w/d (vectorised; rules in the module docstring).

        Raises :class:`InputError` if any w/d is below 1 − 1e-6 (overlapping grains) or NaN.
        """
        x = np.asarray(w_over_d, dtype=float)
        scalar = x.ndim == 0
        x = np.atleast_1d(x)
        if x.size == 0:
            return x.copy()
        lo = x.min()
        if not lo >= 1.0 - W_OVER_D_TOLERANCE:  # also catches NaN
            bad = float("nan") if np.isnan(lo) else float(lo)
            raise InputError(
                f"w/d = {bad!r} is out of range: allowed [1, inf) (grains cannot overlap; "
                f"curve {self.source})"
            )
        c = self._segments
        k = np.searchsorted(c[0], x, side="right")  # 0: below the table, n: at/after its end
        dx = x - c[1][k]
        out = np.exp(c[2][k] + dx * (c[3][k] + dx * (c[4][k] + dx * c[5][k])))
        above = k == c[0].size
        if above.any():
            kinf = KAPPA_EMPTY_OVER_D2
            xn = c[0][-1]
            kn = self.table_kappa_over_d2[-1]
            out[above] = kinf - (kinf - kn) * (xn / x[above]) ** 2
        return out[0] if scalar else out

    def kappa_ratio(self, w_over_d: np.ndarray | float) -> np.ndarray:
        """κ/κ0 from the interpolant, with κ0 = ``kappa0_over_d2`` of the file (the fit at w/d = 1)."""
        return self.kappa_over_d2(w_over_d) / self.kappa0_over_d2

    def polynomial_ratio(self, w_over_d: np.ndarray | float) -> np.ndarray:
        """The paper's quartic κ/κ0 = Σ c_k (w/d)^k, only inside ``polynomial_range``.

        Raises :class:`InputError` outside the fit range (the quartic is never extrapolated).
        """
        x = np.asarray(w_over_d, dtype=float)
        a, b = self.polynomial_range
        if x.size and not (np.all(x >= a) and np.all(x <= b)):
            bad = x[~((x >= a) & (x <= b))].ravel()[0]
            raise InputError(
                f"w/d = {float(bad)!r} is outside the quartic's fit range [{a:g}, {b:g}] "
                f"(curve {self.source}); use kappa_ratio() for the whole range"
            )
        return np.polynomial.polynomial.polyval(x, np.asarray(self.polynomial))

    @property
    def table(self) -> list[dict[str, Any]]:
        """The raw table rows (``w_over_d``, ``kappa_over_d2``, ``rel_error``, ...) as stored."""
        return [dict(row) for row in self.data["table"]]

    def table_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(w/d, κ/d², relative error) of the table as read-only arrays."""
        return self.w_over_d, self.table_kappa_over_d2, self.rel_error

    @property
    def table_range(self) -> tuple[float, float]:
        """(first, last) w/d of the computed table."""
        return float(self.w_over_d[0]), float(self.w_over_d[-1])


# --------------------------------------------------------------------------------------------
# validation


def _fail(source: str, msg: str) -> None:
    raise InputError(f"permeability curve file {source!r}: {msg}")


def _finite_number(value: Any) -> bool:
    return (
        isinstance(value, int | float)
        and not isinstance(value, bool)
        and math.isfinite(float(value))
    )


def validate_curve_dict(data: Any, source: str = "<dict>") -> None:
    """Check a curve document against schema version 1; raise :class:`InputError` naming the value."""
    if not isinstance(data, dict):
        _fail(source, f"top level must be a JSON object, got {type(data).__name__}")
    if data.get("schema") != SCHEMA:
        _fail(source, f"schema = {data.get('schema')!r}, expected {SCHEMA!r}")
    if data.get("schema_version") != SCHEMA_VERSION:
        _fail(
            source,
            f"schema_version = {data.get('schema_version')!r} is not supported: "
            f"this porenet reads version {SCHEMA_VERSION}",
        )
    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        _fail(source, f"missing key(s) {missing}")
    if not isinstance(data["provisional"], bool):
        _fail(source, f"provisional = {data['provisional']!r} must be true or false")
    if not isinstance(data["description"], str) or not data["description"].strip():
        _fail(source, "description must be a non-empty string")
    k0 = data["kappa0_over_d2"]
    if not _finite_number(k0) or not 0.0 < k0 <= KAPPA_EMPTY_OVER_D2:
        _fail(source, f"kappa0_over_d2 = {k0!r} is out of range: allowed (0, 1/3]")
    poly = data["polynomial"]
    if not (isinstance(poly, list) and len(poly) == 5 and all(_finite_number(c) for c in poly)):
        _fail(source, f"polynomial = {poly!r} must be 5 finite numbers c0..c4 (lowest first)")
    pr = data["polynomial_range"]
    if not (
        isinstance(pr, list)
        and len(pr) == 2
        and all(_finite_number(v) for v in pr)
        and 1.0 <= pr[0] < pr[1]
    ):
        _fail(source, f"polynomial_range = {pr!r} must be [a, b] with 1 <= a < b")
    res = data["polynomial_max_rel_residual"]
    if not _finite_number(res) or res < 0:
        _fail(source, f"polynomial_max_rel_residual = {res!r} must be a finite number >= 0")
    table = data["table"]
    if not isinstance(table, list) or len(table) < 4:
        _fail(source, "table must be a list of at least 4 rows")
    for r, row in enumerate(table):
        if not isinstance(row, dict):
            _fail(source, f"table row {r} must be an object")
        for key in ("w_over_d", "kappa_over_d2", "rel_error"):
            if key not in row:
                _fail(source, f"table row {r} lacks {key!r}")
            if not _finite_number(row[key]):
                _fail(source, f"table row {r}: {key} = {row[key]!r} is not a finite number")
        if row["w_over_d"] < 1.0:
            _fail(
                source,
                f"table row {r}: w_over_d = {row['w_over_d']!r} is below the physical limit 1 "
                "(grains cannot overlap)",
            )
        if not 0.0 < row["kappa_over_d2"] <= KAPPA_EMPTY_OVER_D2:
            _fail(
                source,
                f"table row {r}: kappa_over_d2 = {row['kappa_over_d2']!r} is out of range: "
                "allowed (0, 1/3] (positive, at most the empty channel's d^2/3)",
            )
        if row["rel_error"] < 0:
            _fail(source, f"table row {r}: rel_error = {row['rel_error']!r} must be >= 0")
    x = np.array([row["w_over_d"] for row in table], dtype=float)
    k = np.array([row["kappa_over_d2"] for row in table], dtype=float)
    dx = np.diff(x)
    if np.any(dx <= 0):
        r = int(np.argmax(dx <= 0)) + 1
        _fail(
            source,
            f"table w_over_d must increase strictly: row {r} has {x[r]!r} after {x[r - 1]!r}",
        )
    dk = np.diff(k)
    if np.any(dk < 0):
        r = int(np.argmax(dk < 0)) + 1
        _fail(
            source,
            f"table kappa_over_d2 must not decrease with w/d: row {r} has {k[r]!r} "
            f"after {k[r - 1]!r} (not monotone)",
        )
    interp = data["interpolant"]
    if not isinstance(interp, dict) or interp.get("kind") != INTERPOLANT_KIND:
        _fail(source, f"interpolant = {interp!r}: kind must be {INTERPOLANT_KIND!r}")
    ext = data["extrapolation"]
    if not isinstance(ext, dict):
        _fail(source, "extrapolation must be an object")
    for key in ("below", "above"):
        if ext.get(key) != EXTRAPOLATION_RULES[key]:
            _fail(
                source,
                f"extrapolation.{key} = {ext.get(key)!r}: this porenet implements "
                f"{EXTRAPOLATION_RULES[key]!r}",
            )
    for key in ("cell", "provenance"):
        if not isinstance(data[key], dict):
            _fail(source, f"{key} must be an object")
    # the quartic must reproduce the table inside its range within the stated residual
    a, b = pr
    inside = (x >= a) & (x <= b)
    if inside.sum() >= 1:
        fit = np.polynomial.polynomial.polyval(x[inside], np.asarray(poly, dtype=float)) * k0
        rel = np.abs(fit / k[inside] - 1.0)
        worst = float(rel.max())
        if worst > res * (1.0 + 1e-9) + 1e-14:
            _fail(
                source,
                f"the quartic misses the table by {worst:.3g} (relative) at w/d = "
                f"{float(x[inside][np.argmax(rel)])!r}, more than the stated "
                f"polynomial_max_rel_residual = {res!r}",
            )


# --------------------------------------------------------------------------------------------
# writing (used by the stokes_cell sweep and to generate the provisional file)


def fit_quartic(
    w_over_d: Sequence[float],
    kappa_over_d2: Sequence[float],
    fit_range: tuple[float, float] = (1.05, 1.9),
) -> tuple[float, list[float], float]:
    """Least-squares quartic of κ/d² in w/d over the table points inside ``fit_range``.

    Returns ``(kappa0_over_d2, coefficients of κ/κ0 lowest degree first, max relative
    residual on the fitted points)`` with κ0 = the quartic at w/d = 1 (the paper's κ0).
    """
    x = np.asarray(w_over_d, dtype=float)
    k = np.asarray(kappa_over_d2, dtype=float)
    inside = (x >= fit_range[0]) & (x <= fit_range[1])
    if inside.sum() < 5:
        raise InputError(
            f"the quartic needs at least 5 table points in {list(fit_range)}, got {int(inside.sum())}"
        )
    c = np.polynomial.polynomial.polyfit(x[inside], k[inside], 4)
    k0 = float(np.polynomial.polynomial.polyval(1.0, c))
    if not k0 > 0:
        raise InputError(f"the quartic fit gives kappa0/d^2 = {k0!r} <= 0 at w/d = 1")
    ratio = c / k0
    resid = np.abs(np.polynomial.polynomial.polyval(x[inside], c) / k[inside] - 1.0)
    return k0, [float(v) for v in ratio], float(resid.max())


def curve_to_dict(
    table: Sequence[Mapping[str, float]],
    *,
    description: str,
    provisional: bool,
    cell: Mapping[str, Any],
    provenance: Mapping[str, Any],
    polynomial_range: tuple[float, float] = (1.05, 1.9),
    polynomial: Sequence[float] | None = None,
    kappa0_over_d2: float | None = None,
    polynomial_max_rel_residual: float | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Assemble a schema-1 curve document from a table, fitting the quartic if not given.

    ``table`` rows need ``w_over_d``, ``kappa_over_d2`` (the extrapolated value) and
    ``rel_error``; further keys per row (e.g. GCI, observed order) are kept. The result is
    validated exactly as :meth:`PermeabilityCurve.load` would.
    """
    rows = [dict(r) for r in table]
    rows.sort(key=lambda r: r["w_over_d"])
    x = [r["w_over_d"] for r in rows]
    k = [r["kappa_over_d2"] for r in rows]
    if polynomial is None:
        k0, coeffs, resid = fit_quartic(x, k, polynomial_range)
    else:
        if kappa0_over_d2 is None or polynomial_max_rel_residual is None:
            raise InputError(
                "give kappa0_over_d2 and polynomial_max_rel_residual together with polynomial"
            )
        k0, coeffs, resid = (
            float(kappa0_over_d2),
            [float(c) for c in polynomial],
            float(polynomial_max_rel_residual),
        )
    data: dict[str, Any] = {
        "schema": SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "provisional": bool(provisional),
        "description": description,
        "kappa0_over_d2": k0,
        "polynomial": coeffs,
        "polynomial_range": [float(polynomial_range[0]), float(polynomial_range[1])],
        "polynomial_max_rel_residual": resid,
        "table": rows,
        "interpolant": {
            "kind": INTERPOLANT_KIND,
            "variable": "w_over_d",
            "value": "ln(kappa_over_d2)",
            "derivatives": "Fritsch-Butland (scipy.interpolate.PchipInterpolator)",
        },
        "extrapolation": {**EXTRAPOLATION_RULES, "doc": _EXTRAPOLATION_DOC},
        "cell": dict(cell),
        "provenance": dict(provenance),
    }
    if extra:
        for key, value in extra.items():
            if key in data:
                raise InputError(f"extra key {key!r} would overwrite a schema key")
            data[key] = value
    validate_curve_dict(data, "<curve_to_dict>")
    return data


def write_curve(path: str | os.PathLike[str], data: Mapping[str, Any]) -> Path:
    """Validate a curve document and write it as JSON atomically (temp file + rename)."""
    p = Path(path)
    validate_curve_dict(dict(data), str(p))
    with atomic_open(p, "w") as fh:
        json.dump(data, fh, indent=2)
        fh.write("\n")
    return p


# --------------------------------------------------------------------------------------------
# the provisional estimate shipped until the Stokes-cell sweep replaces it


def lubrication_estimate(w_over_d: float, n_quad: int = 400) -> float:
    """A lubrication (Hele-Shaw) estimate of κ/d² of the channel cell — PROVISIONAL data only.

    Cell: width w (x, periodic), height d (no-slip floor, free-slip lid), length l = w, one
    sphere of diameter d touching floor and lid at its centre. Where the sphere is absent the
    column transmits like the empty channel, T = d³/3 (flux per unit width per unit
    −∇p/μ). Above a point at horizontal distance r < d/2 from the sphere's axis the fluid is
    split into two gaps of height g = d/2 − sqrt(d²/4 − r²) each: floor–sphere (no slip on
    both, g³/12) and sphere–lid (no slip / free slip, g³/3), T = 5g³/12. The 2D transmissivity
    field is combined as cross sections in parallel (∫T dx) and sections in series along the
    flow (∫dz/C), an upper bound of the Hele-Shaw problem; κ = l/(w·∫dz/C(z)).
    Not tuned to anything; its error is unquantified (lubrication fails near the sphere's
    equator where the gap is not thin) and may well be tens of percent.
    """
    if not w_over_d >= 1.0:
        raise InputError(f"w/d = {w_over_d!r} is out of range: allowed [1, inf)")
    d = 1.0
    R = 0.5 * d
    w = float(w_over_d) * d
    l_cell = w
    xg, wg = _gauss_legendre(int(n_quad))

    def column_transmissivity(z: np.ndarray) -> np.ndarray:
        # C(z) = ∫ T(x, z) dx over the width; substitution x = a sin θ resolves the chord ends
        a = np.sqrt(np.maximum(R * R - z * z, 0.0))
        theta = 0.5 * np.pi * xg  # θ ∈ (−π/2, π/2)
        xs = a[:, None] * np.sin(theta)[None, :]
        r2 = xs * xs + (z * z)[:, None]
        g = R - np.sqrt(np.maximum(R * R - r2, 0.0))
        integrand = 5.0 * g**3 / 12.0 * a[:, None] * np.cos(theta)[None, :]
        inside = (integrand * (0.5 * np.pi * wg)[None, :]).sum(axis=1)
        return (w - 2.0 * a) * d**3 / 3.0 + inside

    phi = 0.5 * np.pi * xg
    z = R * np.sin(phi)
    resist_sphere = np.sum((0.5 * np.pi * wg) * R * np.cos(phi) / column_transmissivity(z))
    resist_free = (l_cell - 2.0 * R) / (w * d**3 / 3.0)
    return float(l_cell / (w * d * (resist_sphere + resist_free)))


@functools.lru_cache(maxsize=4)
def _gauss_legendre(n: int) -> tuple[np.ndarray, np.ndarray]:
    return np.polynomial.legendre.leggauss(n)


def provisional_curve_dict(points: int = 24) -> dict[str, Any]:
    """The PROVISIONAL curve document shipped until the computed Stokes-cell curve exists."""
    xs = 1.0 + np.geomspace(0.02, 2.0, points)
    rows = [
        {
            "w_over_d": round(float(x), 6),
            "kappa_over_d2": lubrication_estimate(round(float(x), 6)),
            "rel_error": 0.5,
        }
        for x in xs
    ]
    return curve_to_dict(
        rows,
        description=(
            "PROVISIONAL placeholder, NOT the computed Stokes-cell curve: it must be replaced by "
            "the file written by the stokes_cell sweep. Table from a lubrication (Hele-Shaw) "
            "estimate of a sphere of diameter d in a channel of height d (no-slip floor, "
            "free-slip lid), cell length = width, combined as sections in series of columns in "
            "parallel (porenet.curve.lubrication_estimate). Not tuned to the paper or to any "
            "data; rel_error 0.5 is an unquantified order-of-magnitude statement."
        ),
        provisional=True,
        cell={
            "gap_epsilon": 0.0,
            "l_cell_over_w": 1.0,
            "element": "none (lubrication estimate)",
            "solver": "Gauss-Legendre quadrature, porenet.curve.lubrication_estimate",
        },
        provenance={
            "generator": "porenet.curve.provisional_curve_dict",
            "method": "lubrication / Hele-Shaw estimate",
        },
    )


__all__ = [
    "KAPPA_EMPTY_OVER_D2",
    "SCHEMA",
    "SCHEMA_VERSION",
    "PermeabilityCurve",
    "curve_to_dict",
    "default_curve_path",
    "fit_quartic",
    "lubrication_estimate",
    "pchip_derivatives",
    "provisional_curve_dict",
    "validate_curve_dict",
    "write_curve",
]
