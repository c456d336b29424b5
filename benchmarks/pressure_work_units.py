"""Calibration of the pressure solver's work units against time (porenet.flow._LaggedCholeskyCG).

The refresh rule compares the cost of a factorisation with the cost of CG iterations through
the lagged factor in deterministic work units (so a run does not depend on the machine's
speed). This script measures, on the pressure systems of real states (the lattice after a few
and after some hundred steps at 40×40 and 100×100, the stored jammed φ = 0.57 and late φ = 0.80
states), the time of

* the numeric factorisation (``numeric_cholesky``), against its flops Σc² and entries nnz(L),
* the symbolic analysis with the permutation (``permute_upper`` + ``symbolic_cholesky``),
* one CG iteration (``pcg`` with a perturbed factor, 8 iterations, per iteration),
* a new fill-reducing ordering (``_order``: the graph, PETSc's AMD, permutation and analysis),
  against a factorisation with its analysis at that ordering's own fill — the measured
  counterpart of ``ORDERING_PRICE`` (median over the states),

fits time = α·flops + β·nnz(L) (factorisation and analysis) and time = γ·nnz(L) + δ·(m + n)
(iteration) by least squares on the relative misfit, and prints the model's work units, in flops of the numeric
factorisation: F = flops + (β/α)·nnz(L), I = (γ/α)·nnz(L) + (δ/α)·(m + n). They are compared
with the constants in ``_LaggedCholeskyCG`` (``FACTOR_ENTRY_UNITS``, ``SOLVE_ENTRY_UNITS``,
``VECTOR_UNITS``), whose values come from this measurement. Times are the min over repeats.

    PYTHONPATH=. python benchmarks/pressure_work_units.py [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import network_step as nb  # noqa: E402

from porenet import _flow_kernels as _k  # noqa: E402
from porenet.flow import _LaggedCholeskyCG  # noqa: E402
from porenet.io import git_commit, versions, write_text_atomic  # noqa: E402
from porenet.simulation import Simulation  # noqa: E402


def best(f, repeat: int) -> float:
    """Min over ``repeat`` calls of f, seconds (after one warm-up call)."""
    f()
    t = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        f()
        t.append(time.perf_counter() - t0)
    return min(t)


def states():
    """(label, Simulation) pairs at the states measured."""
    for side, steps in ((40, 20), (40, 300), (100, 20), (100, 150)):
        sim = Simulation(nb.config(side, 0.71, "stop"))
        for _ in range(steps):
            sim.step()
        yield f"{side}x{side} free, step {steps}", sim
    for label, path in (("40x40 jammed", nb.JAMMED), ("40x40 late", nb.LATE)):
        sim = nb.jammed_simulation("stop", path)
        for _ in range(20):
            sim.step()
        yield label, sim


def measure(cs: _LaggedCholeskyCG, repeat: int) -> dict:
    n, w = cs.n, cs.work_i
    cs.refresh()  # the current matrix with the current ordering

    def analysis():
        cs._permute()
        return _k.symbolic_cholesky(cs.cp, cs.ci, cs.parent, cs.colcount, cs.lp, w[0])

    lnz, flops = analysis()

    def numeric() -> int:
        return _k.numeric_cholesky(
            cs.cp, cs.ci, cs.cx, cs.parent, cs.lp, cs.li, cs.lx, cs.y, w[0, :n], w[1, :n], w[2, :n]
        )

    t_sym = best(analysis, repeat)
    t_num = best(numeric, repeat)
    # a factor of a perturbed matrix, so that CG takes its 8 iterations: the internal
    # conductances scaled down by up to 30 % (the diagonal kept: still diagonally dominant,
    # so positive definite)
    gi = cs.gi.copy()
    rng = np.random.default_rng(0)
    cs.gi[: cs.m] *= 1.0 - 0.3 * rng.random(cs.m)
    cs._permute()
    status = numeric()
    assert status == 0, f"perturbed factorisation failed at pivot {status - 1}"
    _k.inverse_diagonal(cs.lp, cs.lx, cs.dinv)
    cs.gi[:] = gi
    r, z, pv, q = cs.work_f
    x0 = cs.x.copy()
    its = 8

    def iterations():
        x = x0.copy()
        k, _, _ = _k.pcg(
            cs.ia, cs.ib, cs.gi, cs.m, cs.diag, cs.rhs, x, 0.0, its,
            cs.lp, cs.li, cs.lx, cs.dinv, cs.perm, r, z, pv, q, cs.y,
        )  # fmt: skip
        assert k == its

    t_it = best(iterations, repeat) / its
    # a new fill-reducing ordering with its graph, permutation and symbolic analysis (what
    # _order does), and a factorisation at that ordering's own fill: ORDERING_PRICE is the
    # ratio of the two
    saved = (cs.perm.copy(), cs.ordering_lnz, cs.ordering_cost, cs.ordering_excess, cs.orderings)
    t_order = best(cs._order, max(3, repeat // 3))
    fresh_lnz, fresh_cost = cs.ordering_lnz, cs.ordering_cost
    if cs.li.size < fresh_lnz:  # (the kernels do not check bounds)
        cs.li = np.empty(fresh_lnz, cs.li.dtype)
        cs.lx = np.empty(fresh_lnz, cs.lx.dtype)
    t_fresh = best(numeric, repeat) + best(analysis, repeat)
    cs.perm, cs.ordering_lnz, cs.ordering_cost, cs.ordering_excess, cs.orderings = saved
    cs.pinv[cs.perm] = np.arange(n)
    cs.symbolic_valid = False
    cs.refresh()  # leave the solver as it was: factor of the current matrix
    cs.ordering_excess = saved[3]  # (refresh() accounted its factorisation once more)
    return {
        "n": n,
        "m": cs.m,
        "lnz": int(lnz),
        "flops": float(flops),
        "numeric_ms": t_num * 1e3,
        "analysis_ms": t_sym * 1e3,
        "iteration_ms": t_it * 1e3,
        "ordering_ms": t_order * 1e3,
        "fresh_lnz": int(fresh_lnz),
        "fresh_factor_cost": float(fresh_cost),
        "fresh_factorisation_ms": t_fresh * 1e3,
        "ordering_in_factorisations": t_order / t_fresh,
    }


def fit(rows: list[dict]) -> dict:
    flops = np.array([r["flops"] for r in rows])
    lnz = np.array([r["lnz"] for r in rows], float)
    mn = np.array([r["m"] + r["n"] for r in rows], float)
    t_f = np.array([r["numeric_ms"] + r["analysis_ms"] for r in rows]) * 1e-3
    t_i = np.array([r["iteration_ms"] for r in rows]) * 1e-3
    # relative least squares: the small systems matter as much as the large ones
    (alpha, beta), *_ = np.linalg.lstsq(
        np.c_[flops, lnz] / t_f[:, None], np.ones(len(rows)), rcond=None
    )
    (gamma, delta), *_ = np.linalg.lstsq(
        np.c_[lnz, mn] / t_i[:, None], np.ones(len(rows)), rcond=None
    )
    return {
        "ns_per_flop": alpha * 1e9,
        "factor_entry_units": beta / alpha,
        "solve_entry_units": gamma / alpha,
        "vector_units": delta / alpha,
        "factor_model_error": float(np.max(np.abs(alpha * flops + beta * lnz - t_f) / t_f)),
        "iteration_model_error": float(np.max(np.abs(gamma * lnz + delta * mn - t_i) / t_i)),
    }


def write_results(path: Path, benchmark: str, payload: dict) -> None:
    """The benchmark's JSON (``payload`` with the provenance: commit, versions, machine, load,
    command, date), written atomically."""
    out = {
        "benchmark": benchmark,
        **payload,
        "commit": git_commit(),
        "versions": versions(),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
        "load_average": list(os.getloadavg()),
        "argv": sys.argv,
        "date": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    write_text_atomic(path, json.dumps(out, indent=1) + "\n")
    print(f"wrote {path}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=30)
    ap.add_argument("--out", type=Path, default=HERE / "results" / "pressure_work_units.json")
    args = ap.parse_args()
    rows = []
    hdr = f"{'state':26s} {'n':>6s} {'nnz(L)':>8s} {'flops':>9s} {'numeric':>8s} {'analysis':>8s}"
    print(hdr + f" {'CG it':>7s} {'ordering':>8s}  (ms) {'ordering/factorisation':>23s}")
    for label, sim in states():
        r = measure(sim._solver._compiled, args.repeat)
        r["state"] = label
        rows.append(r)
        print(
            f"{label:26s} {r['n']:6d} {r['lnz']:8d} {r['flops']:9.3g} {r['numeric_ms']:8.3f} "
            f"{r['analysis_ms']:8.3f} {r['iteration_ms']:7.4f} {r['ordering_ms']:8.3f}"
            f"{r['ordering_in_factorisations']:29.2f}",
            flush=True,
        )
    f = fit(rows)
    cls = _LaggedCholeskyCG
    used = {
        "factor_entry_units": cls.FACTOR_ENTRY_UNITS,
        "solve_entry_units": cls.SOLVE_ENTRY_UNITS,
        "vector_units": cls.VECTOR_UNITS,
        "ordering_price": cls.ORDERING_PRICE,
    }
    print(f"fit: {f['ns_per_flop']:.3f} ns per factorisation flop; in those units")
    f["ordering_price"] = float(np.median([r["ordering_in_factorisations"] for r in rows]))
    for k, v in used.items():
        print(f"  {k:20s} measured {f[k]:6.2f}   used {v:6.2f}")
    print(
        f"  largest relative misfit: factorisation {f['factor_model_error']:.2f}, "
        f"iteration {f['iteration_model_error']:.2f}"
    )
    write_results(args.out, "pressure_work_units", {"rows": rows, "fit": f, "used": used})


if __name__ == "__main__":
    main()
