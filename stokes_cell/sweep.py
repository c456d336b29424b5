"""Permeability sweep κ(w/d) with mesh and contact-gap error bars; gap and length studies.

Every quantity here is dimensionless (κ/d², w/d, ε, h relative to d); the solves themselves
are SI (:func:`stokes_cell.permeability.solve_cell`).

Error model of one sweep point (documented in docs/verification.md)
    1. **Mesh**. At each gap ε the cell is solved on ``levels`` (≥ 3) meshes h0, h0/r, h0/r², …
       The last three give the observed order p_h, the Richardson limit and Roache's
       grid-convergence index (GCI, safety factor Fs = 1.25) of the finest value
       (:func:`richardson`).
    2. **Contact gap**. The sphere must be shrunk by a relative gap ε for the mesh to exist;
       the shipped κ is the ε → 0 limit. The gap study (:func:`gap_study`, ε = 0.08 … 0.01 at
       w/d = 1.05, 1.5, 1.9) shows κ(ε) = κ0 + a ε + b ε² + … (observed orders of successive
       triples decrease towards 1). At every sweep point and mesh level the values at the
       gaps ε1 > ε2 > ε3 (default 0.04, 0.02, 0.01) are extrapolated to ε = 0 by the
       polynomial through them (:func:`eps_extrapolate`, exact for a quadratic in ε). The mesh
       Richardson step is then applied to this ε-extrapolated sequence, so the mesh GCI is the
       GCI of the shipped quantity itself. ε error: the next term, estimated as
       ``eps_safety · c(w/d) · |P_n − P_{n−1}|`` with P_{n−1} the extrapolation from the n − 1
       smallest gaps and ``c`` the ratio |P_{n+1} − P_n| / |P_n − P_{n−1}| measured in the gap
       study (where n + 1 gaps are available) at w/d = 1.02, 1.05, 1.5, 1.9, 3.0 (the ends of
       the sweep range included), interpolated linearly in w/d; ``eps_safety`` = 1.25.
    3. ``rel_error`` = sqrt(GCI_h² + err_ε²) (independent sources, in quadrature).

Storage and resume
    Every single solve is cached in ``DIR/solves/*.json`` (atomic write: temp file + rename)
    keyed by (w/d, ε, l/w, h, degree, symmetry), and every finished point in
    ``DIR/points/*.json``. A rerun skips finished points, and inside a point skips finished
    solves; the gap and length studies share the cache with the sweep.

MPI: run under ``mpirun -n 2``; rank 0 writes files and prints progress; all ranks take the
same decisions (they are broadcast from rank 0).
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from porenet.errors import InputError
from porenet.io import git_commit
from porenet.io import write_json_atomic as atomic_write_json

#: Roache's safety factor for a three-grid study with observed order
GCI_FS = 1.25
#: safety factor when the three grids do not show monotone convergence
GCI_FS_UNRELIABLE = 3.0
#: formal order of κ (P1 geometry of the sphere and P2/P1 flux functional)
FORMAL_ORDER = 2.0

# defaults of the shipped sweep (see docs/verification.md for the choice)
DEFAULT_SWEEP_RANGE = (1.02, 3.0)
DEFAULT_SWEEP_POINTS = 22
DEFAULT_H0 = 0.18
DEFAULT_RATIO = math.sqrt(2.0)
DEFAULT_LEVELS = 3
DEFAULT_H0_WIDTH_SCALING = 1.5
DEFAULT_SWEEP_GAPS = (0.04, 0.02, 0.01)
GAP_STUDY_GAPS = (0.08, 0.04, 0.02, 0.01)
#: pressure drops of the Darcy check (Pa over one cell of d = 30 µm)
DARCY_DPS = (1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0)
#: Reynolds numbers of the inertia study
DEFAULT_RE = (1e-3, 1e-2, 0.1, 0.3, 1.0, 2.0, 5.0, 10.0, 20.0, 35.0, 50.0, 70.0, 100.0)

#: allowed mesh refinement ratios (closer to 1 the Richardson differences drown in the
#: unstructured meshes' noise; above 4 the coarse meshes are far from the asymptotic range)
RATIO_RANGE = (1.1, 4.0)
#: most mesh levels of a study (the finest mesh shrinks by ratio^(levels - 1))
MAX_LEVELS = 8
#: most sweep points (each costs about one to a few minutes)
MAX_SWEEP_POINTS = 1000

GAP_STUDY_W = (1.02, 1.05, 1.5, 1.9, 3.0)
LENGTH_STUDY_L = (0.5, 1.0, 2.0)
LENGTH_STUDY_W = (1.05, 1.5, 2.5)


# --------------------------------------------------------------------------------------------
# Richardson extrapolation and GCI (pure functions, no dolfinx)


@dataclass
class Richardson:
    """Three-grid Richardson extrapolation of a functional f(h) = f0 + C h^p.

    ``values`` coarse → fine on meshes with constant ratio ``ratio`` > 1. ``order`` is the
    observed order (NaN if not monotone), ``order_used`` the one used for the extrapolation,
    ``extrapolated`` f0, ``gci_fine`` Roache's GCI of the finest value (relative to |f0|),
    ``rel_change`` |f_fine/f_mid − 1|, ``monotone`` whether the three values converge
    monotonically, ``fs`` the safety factor used.
    """

    values: list[float]
    ratio: float
    order: float
    order_used: float
    extrapolated: float
    gci_fine: float
    rel_change: float
    monotone: bool
    fs: float

    def to_dict(self) -> dict:
        return asdict(self)


def observed_order(f1: float, f2: float, f3: float, ratio: float) -> float:
    """Observed order p = ln((f1 − f2)/(f2 − f3))/ln r of three values coarse → fine.

    NaN when the differences have opposite signs or one is zero (no monotone convergence).
    """
    e21, e32 = f1 - f2, f2 - f3
    if e21 == 0.0 or e32 == 0.0 or (e21 > 0) != (e32 > 0):
        return float("nan")
    return math.log(e21 / e32) / math.log(ratio)


def richardson(
    values: Sequence[float],
    ratio: float,
    *,
    formal_order: float = FORMAL_ORDER,
    order: float | None = None,
    order_bounds: tuple[float, float] = (0.5, 4.0),
    fs: float = GCI_FS,
) -> Richardson:
    """Richardson extrapolation and GCI from the last three (or, with ``order``, two) values.

    ``values``: coarse → fine, constant refinement ratio ``ratio`` (h_k = h0/ratio^k, or
    ε_k = ε0/ratio^k). With ``order`` given, only the last two values are needed and that order
    is used. Otherwise the observed order of the last three is used when convergence is
    monotone and the order lies in ``order_bounds``; if not, the formal order with the safety
    factor 3 (Roache's rule for two-grid / unreliable studies).
    GCI_fine = Fs·|f_n − f_{n−1}|/(r^p − 1)/|f0|.
    """
    v = [float(x) for x in values]
    if ratio <= 1.0:
        raise InputError(f"ratio = {ratio!r} is out of range: allowed (1, inf)")
    need = 2 if order is not None else 3
    if len(v) < need:
        raise InputError(f"richardson needs at least {need} values, got {len(v)}")
    f2, f3 = v[-2], v[-1]
    if len(v) >= 3:
        p_obs = observed_order(v[-3], f2, f3, ratio)
    else:
        p_obs = float("nan")
    monotone = math.isfinite(p_obs)
    if order is not None:
        p, fs_used = float(order), fs
    elif monotone and order_bounds[0] <= p_obs <= order_bounds[1]:
        p, fs_used = p_obs, fs
    else:
        p, fs_used = formal_order, GCI_FS_UNRELIABLE
    corr = (f3 - f2) / (ratio**p - 1.0)
    f0 = f3 + corr
    return Richardson(
        values=v,
        ratio=float(ratio),
        order=p_obs,
        order_used=p,
        extrapolated=f0,
        gci_fine=fs_used * abs(corr) / abs(f0),
        rel_change=abs(f3 / f2 - 1.0),
        monotone=monotone,
        fs=fs_used,
    )


def extrapolate_two(f_coarse: float, f_fine: float, ratio: float, order: float) -> float:
    """f0 = f_fine + (f_fine − f_coarse)/(ratio^order − 1) (two-point Richardson)."""
    return f_fine + (f_fine - f_coarse) / (ratio**order - 1.0)


def sweep_points(lo: float, hi: float, n: int) -> list[float]:
    """``n`` values of w/d in [lo, hi], geometric in (w/d − 1): dense near contact."""
    from stokes_cell import checks
    from stokes_cell.geometry import W_OVER_D_MAX

    if not (math.isfinite(lo) and math.isfinite(hi) and 1.0 < lo < hi <= W_OVER_D_MAX):
        raise InputError(
            f"w/d range = {lo!r}:{hi!r} is out of range: allowed 1 < lo < hi <= {W_OVER_D_MAX:g}"
        )
    checks.integer("points", n, 2, MAX_SWEEP_POINTS)
    xs = 1.0 + np.geomspace(lo - 1.0, hi - 1.0, n)
    return [round(float(x), 5) for x in xs]


def parse_range(text: str) -> tuple[float, float]:
    """``"1.02:3.0"`` → (1.02, 3.0); a single number gives (x, x)."""
    try:
        parts = [float(t) for t in text.split(":")]
    except ValueError:
        raise InputError(f"w-over-d = {text!r} is not LO:HI or a number") from None
    if len(parts) == 1:
        return parts[0], parts[0]
    if len(parts) != 2:
        raise InputError(f"w-over-d = {text!r} is not LO:HI or a number")
    return parts[0], parts[1]


# --------------------------------------------------------------------------------------------
# file helpers


def read_json(path: Path) -> Any | None:
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None


def provenance() -> dict[str, Any]:
    """Versions (dolfinx, PETSc, gmsh, Python), commit and date of this run."""
    from stokes_cell import __version__
    from stokes_cell import _dolfinx as dx

    out: dict[str, Any] = {
        "stokes_cell": __version__,
        "dolfinx": getattr(dx.dolfinx, "__version__", ".".join(map(str, dx.DOLFINX_VERSION))),
        "python": sys.version.split()[0],
        "mpi_ranks": dx.MPI.COMM_WORLD.size,
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    try:
        out["petsc"] = ".".join(map(str, dx.PETSc.Sys.getVersion()))
    except Exception:  # pragma: no cover
        out["petsc"] = "unknown"
    try:
        from stokes_cell.geometry import python_keeps_ctrl_c

        with python_keeps_ctrl_c():  # Debian's gmsh takes SIGINT over on import
            import gmsh

        out["gmsh"] = getattr(gmsh, "__version__", None) or gmsh.GMSH_API_VERSION
    except Exception:  # pragma: no cover
        out["gmsh"] = "unknown"
    out["commit"] = git_commit()
    return out


# --------------------------------------------------------------------------------------------
# cached single solves


@dataclass(frozen=True)
class SolveKey:
    """Identity of one cached cell solve (dimensionless)."""

    w_over_d: float
    gap: float
    length_over_width: float = 1.0
    h: float = DEFAULT_H0
    degree: int = 2
    symmetry: bool = True

    def filename(self) -> str:
        s = "half" if self.symmetry else "full"
        return (
            f"w{self.w_over_d:.5f}_e{self.gap:.5f}_l{self.length_over_width:.4f}_"
            f"h{self.h:.6f}_p{self.degree}_{s}.json"
        )


@dataclass
class StudyConfig:
    """Settings shared by the sweep and the studies (dimensionless; solver settings)."""

    h0: float = DEFAULT_H0
    ratio: float = DEFAULT_RATIO
    levels: int = DEFAULT_LEVELS
    degree: int = 2
    symmetry: bool = True
    solver: str = "iterative"
    rtol: float = 1e-8
    amg: str = "auto"
    #: below this w/d the coarsest size is h0 * (w/d) / h0_width_scaling (None: off): near
    #: contact the cell is small and the lateral gap to the neighbour narrows, so the meshes
    #: are refined in proportion to the width (the cost per point stays about constant)
    h0_width_scaling: float | None = DEFAULT_H0_WIDTH_SCALING
    #: adaptive sweep: add mesh levels (up to ``max_levels``) at a point until its
    #: rel_error <= target_error (None: always ``levels``)
    target_error: float | None = None
    max_levels: int = 4

    def validate(self) -> StudyConfig:
        from stokes_cell import checks
        from stokes_cell.solvers import AMGS, METHODS, RTOL_RANGE

        checks.real("h0", self.h0, 0.0, 2.0, low_open=True)
        checks.real("ratio", self.ratio, *RATIO_RANGE)
        checks.integer("levels", self.levels, 3, MAX_LEVELS)
        checks.integer("degree", self.degree, 2, 3)
        checks.flag("symmetry", self.symmetry)
        checks.choice("solver", self.solver, METHODS)
        checks.real("rtol", self.rtol, *RTOL_RANGE)
        checks.choice("amg", self.amg, AMGS)
        if self.h0_width_scaling is not None:
            checks.real("h0_width_scaling", self.h0_width_scaling, 1.0, 10.0)
        if self.target_error is not None:
            checks.real("target_error", self.target_error, 0.0, 1.0, low_open=True)
        checks.integer("max_levels", self.max_levels, 3, MAX_LEVELS)
        return self

    def check_size(self, ws: Sequence[float], lengths: Sequence[float] = (1.0,)) -> None:
        """Refuse (InputError) a study whose finest mesh would not fit in memory, before any
        solve (estimate at the widest, longest cell)."""
        from stokes_cell import checks
        from stokes_cell.geometry import CellParams, MeshParams

        levels = max(self.levels, self.max_levels if self.target_error is not None else 0)
        worst = 0.0
        for w in ws:
            for lw in lengths:
                h = self.h0_at(w) / self.ratio ** (levels - 1)
                cell = CellParams(w_over_d=w, length_over_width=lw, symmetry=self.symmetry)
                worst = max(worst, cell.estimated_dofs(MeshParams(h=h, degree=self.degree)))
        checks.check_dofs(f"finest mesh of {levels} levels", worst, self.solver)

    def h0_at(self, w_over_d: float) -> float:
        """Coarsest refinement parameter used at this w/d (rounded to 6 digits)."""
        h0 = self.h0
        if self.h0_width_scaling is not None and w_over_d < self.h0_width_scaling:
            h0 *= w_over_d / self.h0_width_scaling
        return round(h0, 6)

    def hs(self, w_over_d: float = math.inf) -> list[float]:
        """The mesh sequence h0, h0/r, h0/r², … at this w/d (coarse → fine)."""
        h0 = self.h0_at(w_over_d)
        return [round(h0 / self.ratio**k, 6) for k in range(self.levels)]


def _bcast(obj):
    from stokes_cell._dolfinx import MPI

    return MPI.COMM_WORLD.bcast(obj, root=0)


def _rank0() -> bool:
    from stokes_cell._dolfinx import MPI

    return MPI.COMM_WORLD.rank == 0


class SolveCache:
    """Cell solves cached as JSON files in ``root/solves`` (see the module docstring).

    ``root=None``: the cache lives in memory only (a converged ``stokes-cell solve`` writes no
    files). ``xdmf``: ``(SolveKey, path)`` — when that solve is computed, its velocity and
    pressure are written to ``path`` (:func:`stokes_cell.permeability.solve_cell`).
    """

    def __init__(
        self,
        root: str | os.PathLike[str] | None,
        cfg: StudyConfig,
        log: Callable | None = None,
        xdmf: tuple[SolveKey, str] | None = None,
    ):
        self.root = Path(root) if root is not None else None
        self.dir = self.root / "solves" if self.root is not None else None
        self.cfg = cfg
        self.log = log or (lambda msg: None)
        self.solved = 0
        self.reused = 0
        self.memory: dict[SolveKey, dict] = {}
        self.xdmf = xdmf

    def get(self, key: SolveKey) -> dict:
        if key in self.memory:
            self.reused += 1
            return self.memory[key]
        path = self.dir / key.filename() if self.dir is not None else None
        rec = _bcast(read_json(path) if (path is not None and _rank0()) else None)
        if rec is not None and rec.get("rtol", 0) <= self.cfg.rtol * (1 + 1e-12):
            self.reused += 1
            self.memory[key] = rec
            return rec
        from stokes_cell.geometry import CellParams, MeshParams
        from stokes_cell.permeability import solve_cell
        from stokes_cell.solvers import SolverParams

        cell = CellParams(
            w_over_d=key.w_over_d,
            gap=key.gap,
            length_over_width=key.length_over_width,
            symmetry=key.symmetry,
        )
        xdmf = self.xdmf[1] if (self.xdmf is not None and self.xdmf[0] == key) else None
        t0 = time.perf_counter()
        r = solve_cell(
            cell,
            MeshParams(h=key.h, degree=key.degree),
            SolverParams(method=self.cfg.solver, rtol=self.cfg.rtol, amg=self.cfg.amg),
            xdmf=xdmf,
        )
        wall = time.perf_counter() - t0
        rec = {
            "key": asdict(key),
            "kappa_over_d2": r.kappa_over_d2,
            "dofs": r.dofs,
            "iterations": r.iterations,
            "mass_defect": r.mass_defect,
            "residual": r.residual,
            "num_cells": r.num_cells,
            "timings": r.timings,
            "wall_time": wall,
            "ranks": r.num_ranks,
            "solver": r.solver,
            "rtol": self.cfg.rtol,
        }
        if path is not None and _rank0():
            atomic_write_json(path, rec)
        self.memory[key] = rec
        self.solved += 1
        self.log(
            f"    solve w/d={key.w_over_d:.4f} eps={key.gap:g} l/w={key.length_over_width:g} "
            f"h={key.h:.4f}: kappa/d2={r.kappa_over_d2:.7g} dofs={r.dofs} its={r.iterations} "
            f"({wall:.1f} s)"
        )
        return rec

    def series(self, w: float, gap: float, length_over_width: float = 1.0) -> list[dict]:
        """The solves on the configured mesh sequence, coarse → fine."""
        c = self.cfg
        return [
            self.get(SolveKey(w, gap, length_over_width, h, c.degree, c.symmetry)) for h in c.hs(w)
        ]


# --------------------------------------------------------------------------------------------
# one sweep point


@dataclass
class EpsModel:
    """The contact-gap error model used at every sweep point (from the gap study).

    ``next_term_ratio``: the largest |P_{n+1} − P_n| / |P_n − P_{n−1}| of the gap study
    (P_k: the polynomial extrapolation to ε = 0 from the k smallest gaps); ``safety``: factor
    applied when carrying it to other w/d.
    """

    next_term_ratio: float = 0.1
    safety: float = GCI_FS
    source: str = "assumed"
    #: the ratio measured at each gap-study w/d (empty: use ``next_term_ratio`` everywhere)
    w_over_d: list = field(default_factory=list)
    ratios: list = field(default_factory=list)

    def validate(self) -> EpsModel:
        from stokes_cell import checks

        checks.real("next_term_ratio", self.next_term_ratio, 0.0, 10.0)
        checks.real("eps_safety", self.safety, 1.0, 10.0)
        for v in self.ratios:
            checks.real("eps model ratio", v, 0.0, 10.0)
        if len(self.w_over_d) != len(self.ratios):
            raise InputError("eps model: w_over_d and ratios must have the same length")
        return self

    def ratio_at(self, w_over_d: float) -> float:
        """The next-term ratio at this w/d: piecewise linear between the gap-study points
        (constant beyond them), or ``next_term_ratio`` without per-point data."""
        if not self.ratios:
            return self.next_term_ratio
        return float(np.interp(w_over_d, self.w_over_d, self.ratios))


def eps_extrapolate(gaps: Sequence[float], values: Sequence[float]) -> float:
    """Value at ε = 0 of the polynomial through (gaps, values) (Neville; any spacing)."""
    x = [float(g) for g in gaps]
    p = [float(v) for v in values]
    n = len(x)
    if n == 0 or n != len(p):
        raise InputError("eps_extrapolate needs as many values as gaps (at least one)")
    for m in range(1, n):
        for i in range(n - m):
            # P_{i..i+m}(0) from P_{i..i+m-1}(0) and P_{i+1..i+m}(0)
            p[i] = (x[i + m] * p[i] - x[i] * p[i + 1]) / (x[i + m] - x[i])
    return p[0]


def point_record(
    w: float,
    gaps: Sequence[float],
    cache: SolveCache,
    eps: EpsModel | None,
    length_over_width: float = 1.0,
) -> dict:
    """κ at one w/d: mesh Richardson (per gap and of the ε-extrapolated sequence) and errors."""
    cfg = cache.cfg
    gaps = sorted((float(g) for g in gaps), reverse=True)  # large ε → small ε
    per_gap = {}
    for g in gaps:
        s = cache.series(w, g, length_over_width)
        k = [r["kappa_over_d2"] for r in s]
        rich = richardson(k, cfg.ratio)
        per_gap[f"{g:g}"] = {
            "gap": g,
            "h": cfg.hs(w),
            "kappa_over_d2": k,
            "dofs": [r["dofs"] for r in s],
            "iterations": [r["iterations"] for r in s],
            "wall_time": [r["wall_time"] for r in s],
            "richardson": rich.to_dict(),
        }
    rec: dict[str, Any] = {
        "w_over_d": float(w),
        "length_over_width": float(length_over_width),
        "gaps": gaps,
        "per_gap": per_gap,
        "config": asdict(cfg),
    }
    if len(gaps) == 1 or eps is None:
        g = gaps[-1]
        rich = per_gap[f"{g:g}"]["richardson"]
        rec.update(
            kappa_over_d2=rich["extrapolated"],
            rel_error_mesh=rich["gci_fine"],
            rel_error_eps=float("nan"),
            rel_error=rich["gci_fine"],
            order_h=rich["order"],
            finite_gap=g,
        )
        return rec
    K = np.array([per_gap[f"{g:g}"]["kappa_over_d2"] for g in gaps])  # [gap, level]
    k0_levels = [eps_extrapolate(gaps, K[:, j]) for j in range(K.shape[1])]
    rich0 = richardson(k0_levels, cfg.ratio)
    k0 = rich0.extrapolated
    # ε error from the mesh-extrapolated values at each gap
    kr = [per_gap[f"{g:g}"]["richardson"]["extrapolated"] for g in gaps]
    p_n = eps_extrapolate(gaps, kr)
    p_nm1 = eps_extrapolate(gaps[1:], kr[1:])
    err_eps = eps.safety * eps.ratio_at(w) * abs(p_n - p_nm1) / abs(k0)
    rec.update(
        kappa_over_d2=k0,
        kappa_levels_eps0=list(map(float, k0_levels)),
        richardson_eps0=rich0.to_dict(),
        rel_error_mesh=rich0.gci_fine,
        rel_error_eps=err_eps,
        rel_error=math.hypot(rich0.gci_fine, err_eps),
        order_h=rich0.order,
        eps_model=asdict(eps),
        eps_correction=(k0 - kr[-1]) / k0,  # relative change from the smallest gap to ε = 0
        eps_lower_order=p_nm1,
    )
    return rec


def _point_path(root: Path, w: float, lw: float) -> Path:
    return root / "points" / f"w{w:.5f}_l{lw:.4f}.json"


def run_sweep(
    out: str | os.PathLike[str],
    ws: Sequence[float],
    gaps: Sequence[float],
    cfg: StudyConfig,
    eps: EpsModel | None,
    length_over_width: float = 1.0,
    log: Callable[[str], None] | None = None,
    verbose: bool = False,
) -> list[dict]:
    """Compute (or load) every sweep point; returns the point records sorted by w/d.

    A finished point whose stored settings equal the requested ones is skipped.
    """
    cfg.validate()
    if eps is not None:
        eps.validate()
    root = Path(out)
    say = log or (lambda m: print(m, flush=True) if _rank0() else None)
    cache = SolveCache(root, cfg, log=say if verbose else None)
    want = {
        "requested_config": asdict(cfg),
        "gaps": sorted((float(g) for g in gaps), reverse=True),
        "eps_model": asdict(eps) if (eps is not None and len(gaps) > 1) else None,
    }
    records = []
    t_start = time.perf_counter()
    n = len(ws)
    for i, w in enumerate(sorted(ws), 1):
        path = _point_path(root, w, length_over_width)
        old = _bcast(read_json(path) if _rank0() else None)
        if old is not None and all(old.get(k) == v for k, v in want.items()):
            records.append(old)
            say(f"[{i}/{n}] w/d={w:.4f} done earlier: kappa/d2={old['kappa_over_d2']:.6g} (skip)")
            continue
        t0 = time.perf_counter()
        cache.cfg = cfg
        rec = point_record(w, gaps, cache, eps, length_over_width)
        # adaptive: one more mesh level while the error bar exceeds the target
        while (
            cfg.target_error is not None
            and rec["rel_error"] > cfg.target_error
            and cache.cfg.levels < cfg.max_levels
        ):
            cache.cfg = replace(cache.cfg, levels=cache.cfg.levels + 1)
            rec = point_record(w, gaps, cache, eps, length_over_width)
        cache.cfg = cfg
        rec["requested_config"] = want["requested_config"]
        rec["levels_used"] = rec["config"]["levels"]
        rec["eps_model"] = want["eps_model"]
        # cost of the point = its solves (as first computed, even when taken from the cache)
        rec["wall_time"] = sum(t for g in rec["per_gap"].values() for t in g["wall_time"])
        rec["elapsed_this_run"] = time.perf_counter() - t0
        rec["provenance"] = provenance()
        if _rank0():
            atomic_write_json(path, rec)
        records.append(rec)
        el = time.perf_counter() - t_start
        say(
            f"[{i}/{n}] w/d={w:.4f} kappa/d2={rec['kappa_over_d2']:.6g} "
            f"err={100 * rec['rel_error']:.2f}% (mesh {100 * rec['rel_error_mesh']:.2f}%, "
            f"p_h={rec['order_h']:.2f}) {rec['wall_time']:.0f} s, elapsed {el:.0f} s"
        )
    return records


# --------------------------------------------------------------------------------------------
# gap study


def gap_study(
    out: str | os.PathLike[str],
    cfg: StudyConfig,
    ws: Sequence[float] = GAP_STUDY_W,
    gaps: Sequence[float] = GAP_STUDY_GAPS,
    sweep_gaps: Sequence[float] = DEFAULT_SWEEP_GAPS,
    log: Callable[[str], None] | None = None,
    verbose: bool = False,
) -> dict:
    """κ(ε) at several w/d: mesh-extrapolated κ per ε, observed order in ε, ε → 0 limit.

    ``gaps`` must form a geometric sequence (ratio q = gaps[k]/gaps[k+1]). Per w/d: the
    observed orders of consecutive triples, the polynomial extrapolations P_k to ε = 0 from
    the k smallest gaps (the best, ``kappa0``, uses all), and the check of the sweep's rule
    (``sweep_gaps``) against it, which gives the sweep's :class:`EpsModel`.
    Returns the document written to ``out/gap_study.json``; its ``eps_model`` is what the
    sweep uses.
    """
    cfg.validate()
    say = log or (lambda m: print(m, flush=True) if _rank0() else None)
    cache = SolveCache(out, cfg, log=say if verbose else None)
    gaps = sorted((float(g) for g in gaps), reverse=True)
    if len(gaps) < 3:
        raise InputError(f"gaps = {gaps!r}: the gap study needs at least 3 gaps")
    qs = [gaps[k] / gaps[k + 1] for k in range(len(gaps) - 1)]
    if max(qs) - min(qs) > 1e-9 * max(qs):
        raise InputError(f"gaps = {gaps!r} must form a geometric sequence")
    q = qs[0]
    rows = []
    for w in ws:
        per = []
        for g in gaps:
            s = cache.series(w, g)
            k = [r["kappa_over_d2"] for r in s]
            rich = richardson(k, cfg.ratio)
            per.append(
                {
                    "gap": g,
                    "kappa_over_d2_h": k,
                    "dofs": [r["dofs"] for r in s],
                    "kappa_over_d2": rich.extrapolated,
                    "gci_mesh": rich.gci_fine,
                    "order_h": rich.order,
                }
            )
            say(
                f"gap study w/d={w:g} eps={g:g}: kappa/d2={rich.extrapolated:.6g} "
                f"(GCI {100 * rich.gci_fine:.2f}%, p_h={rich.order:.2f})"
            )
        kk = [p["kappa_over_d2"] for p in per]
        orders = [observed_order(kk[j], kk[j + 1], kk[j + 2], q) for j in range(len(kk) - 2)]
        # P_k: polynomial extrapolation to eps = 0 from the k smallest gaps
        poly = {k: eps_extrapolate(gaps[-k:], kk[-k:]) for k in range(1, len(gaps) + 1)}
        ratios = [
            abs(poly[k + 1] - poly[k]) / abs(poly[k] - poly[k - 1])
            for k in range(2, len(gaps))
            if poly[k] != poly[k - 1]
        ]
        rows.append(
            {
                "w_over_d": float(w),
                "per_gap": per,
                "orders_eps": orders,
                "extrapolations": {str(k): v for k, v in poly.items()},
                "next_term_ratios": ratios,
                "kappa0": poly[len(gaps)],
            }
        )
        say(
            f"gap study w/d={w:g}: orders in eps {[round(o, 3) for o in orders]}, "
            f"kappa0/d2 = {poly[len(gaps)]:.6g} (P2 {poly[2]:.6g}, P3 {poly[3]:.6g})"
        )
    # the ratio for the sweep's number of gaps n: |P_{n+1} - P_n| / |P_n - P_{n-1}|
    n = len(sweep_gaps)
    sub = []
    for r in rows:
        kmap = {p["gap"]: p["kappa_over_d2"] for p in r["per_gap"]}
        sg = sorted(sweep_gaps, reverse=True)
        if n >= 2 and all(g in kmap for g in sg) and len(gaps) > n:
            pn = eps_extrapolate(sg, [kmap[g] for g in sg])
            pm = eps_extrapolate(sg[1:], [kmap[g] for g in sg[1:]])
            r["sweep_rule"] = {
                "kappa0": pn,
                "rel_diff_to_best": pn / r["kappa0"] - 1.0,
                "next_term_ratio": abs(r["kappa0"] - pn) / abs(pn - pm),
            }
            sub.append(r["sweep_rule"]["next_term_ratio"])
    ws_sub = [r["w_over_d"] for r in rows if "sweep_rule" in r]
    eps = EpsModel(
        next_term_ratio=float(max(sub)) if sub else EpsModel().next_term_ratio,
        source="gap_study" if sub else "assumed",
        w_over_d=ws_sub,
        ratios=[float(v) for v in sub],
    )
    doc = {
        "gaps": gaps,
        "gap_ratio": q,
        "w_over_d": list(map(float, ws)),
        "rows": rows,
        "eps_model": asdict(eps),
        "sweep_gaps": sorted(sweep_gaps, reverse=True),
        "config": asdict(cfg),
        "provenance": provenance(),
    }
    if _rank0():
        atomic_write_json(Path(out) / "gap_study.json", doc)
    return doc


def load_eps_model(path: str | os.PathLike[str]) -> EpsModel:
    """The ε model stored by :func:`gap_study` (``gap_study.json``)."""
    doc = read_json(Path(path))
    if doc is None or "eps_model" not in doc:
        raise InputError(f"gap study file {str(path)!r} is missing or has no eps_model")
    return EpsModel(**doc["eps_model"])


# --------------------------------------------------------------------------------------------
# cell-length study


def length_study(
    out: str | os.PathLike[str],
    cfg: StudyConfig,
    eps: EpsModel | None,
    ws: Sequence[float] = LENGTH_STUDY_W,
    lengths: Sequence[float] = LENGTH_STUDY_L,
    gaps: Sequence[float] = DEFAULT_SWEEP_GAPS,
    log: Callable[[str], None] | None = None,
    verbose: bool = False,
) -> dict:
    """κ(w/d) for several l_cell/w with the sweep's error model; writes ``length_study.json``."""
    rows = []
    for lw in lengths:
        recs = run_sweep(out, ws, gaps, cfg, eps, lw, log=log, verbose=verbose)
        for r in recs:
            rows.append(
                {
                    "length_over_width": float(lw),
                    "w_over_d": r["w_over_d"],
                    "kappa_over_d2": r["kappa_over_d2"],
                    "rel_error": r["rel_error"],
                }
            )
    doc = {"rows": rows, "config": asdict(cfg), "gaps": list(gaps), "provenance": provenance()}
    if _rank0():
        atomic_write_json(Path(out) / "length_study.json", doc)
    return doc


# --------------------------------------------------------------------------------------------
# the curve file


def curve_document(
    records: Sequence[dict],
    *,
    gap_doc: dict | None = None,
    description: str | None = None,
    length_over_width: float = 1.0,
) -> dict:
    """The schema-1 curve document (porenet.curve) from sweep point records."""
    from porenet.curve import curve_to_dict

    recs = sorted(records, key=lambda r: r["w_over_d"])
    rows = []
    for r in recs:
        row = {
            "w_over_d": float(r["w_over_d"]),
            "kappa_over_d2": float(r["kappa_over_d2"]),
            "rel_error": float(r["rel_error"]),
            "rel_error_mesh": float(r["rel_error_mesh"]),
            "rel_error_eps": float(r["rel_error_eps"])
            if math.isfinite(r["rel_error_eps"])
            else None,
            "order_h": float(r["order_h"]) if math.isfinite(r["order_h"]) else None,
            "eps_correction": r.get("eps_correction"),
            "dofs_finest": max(max(p["dofs"]) for p in r["per_gap"].values()),
            "mesh_levels": int(r["config"]["levels"]),
        }
        rows.append(row)
    cfg = recs[0]["config"]
    lv = sorted({int(r["config"]["levels"]) for r in recs})
    levels = str(lv[0]) if len(lv) == 1 else f"{lv[0]}-{lv[-1]} (adaptive)"
    gaps = recs[0]["gaps"]
    em = recs[0].get("eps_model")
    worst = max(r["rel_error"] for r in rows)
    desc = description or (
        "Computed Stokes-cell permeability kappa(w/d) of the channel cell (sphere of diameter "
        "d between a no-slip floor and a free-slip lid, symmetric sides, l_cell/w = "
        f"{length_over_width:g}), Taylor-Hood P{cfg['degree']}/P{cfg['degree'] - 1}. Each "
        f"kappa_over_d2 is extrapolated to zero mesh size (Richardson on the finest three of "
        f"{levels} meshes h0/r^k, h0 = {cfg['h0']:g} d, r = {cfg['ratio']:.4g}) and to zero "
        f"contact gap eps (quadratic in eps through {gaps}, model from the gap study); "
        "rel_error = GCI (Fs 1.25) and eps-extrapolation "
        f"uncertainty in quadrature (max {100 * worst:.2f} %). Generated by "
        "stokes_cell.sweep; see docs/verification.md."
    )
    prov = dict(recs[-1].get("provenance") or provenance())
    prov["generator"] = "stokes_cell.sweep.curve_document"
    cell = {
        "gap_epsilon": 0.0,
        "gap_epsilon_extrapolated_from": gaps,
        "eps_model": em,
        "l_cell_over_w": float(length_over_width),
        "element": f"Taylor-Hood P{cfg['degree']}/P{cfg['degree'] - 1}, P1 geometry",
        "solver": f"{cfg['solver']} (MINRES + block AMG/pressure mass), rtol {cfg['rtol']:g}",
        "domain": "half cell (mirror plane x = w/2)" if cfg["symmetry"] else "full cell",
        "mesh": {
            "h0": cfg["h0"],
            "ratio": cfg["ratio"],
            "levels": levels,
            "h0_width_scaling": cfg.get("h0_width_scaling"),
        },
        "boundary_conditions": "no-slip floor and sphere, free-slip lid, symmetry sides, "
        "pressure inlet/outlet (exact for the periodic array, docs/stokes_cell.md)",
    }
    if gap_doc is not None:
        cell["gap_study"] = {
            "w_over_d": gap_doc["w_over_d"],
            "gaps": gap_doc["gaps"],
            "orders_eps": [r["orders_eps"] for r in gap_doc["rows"]],
        }
    return curve_to_dict(
        rows,
        description=desc,
        provisional=False,
        cell=cell,
        provenance=prov,
    )
