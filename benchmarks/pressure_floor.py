"""How cheap can the pressure solve of one 40×40 step be? Iteration counts of the alternatives.

Issue 10 asks for ≥ 1000 steps/s, i.e. ≤ 1 ms for the whole step; the pressure solve alone
takes 1.6–2.0 ms in the free and late phases (benchmarks/network_step.py --profile). This
script records 30 consecutive pressure systems of a real run (the free phase from the lattice,
φ = 0.71, steps 100–130; the late phase of a φ = 0.80 run, ``network_step.LATE``) and counts the
CG iterations each preconditioner needs on them, from the previous step's pressure as the warm
start, to the solver's criterion ‖r‖₂ ≤ rtol·Q_total (docs/flow.md §3) at three tolerances:

* ``exact``: the Cholesky factor of the step's own matrix (a factorisation every step);
* ``lagged``: the factor of the first recorded step's matrix, kept for all 30;
* ``lagged+τ``: that factor exactly corrected for every change of a throat conductance larger
  than τ relative (a low-rank update, e.g. by the Woodbury formula; here the corrected matrix is
  factorised by SuperLU, which gives the same preconditioner). Its iteration count is a lower
  bound on what such an update achieves; its own cost (one sparse solve per changed throat) is
  left out, so its time column is a lower bound too.

The counts are converted to time with this machine's cost of one CG iteration and of one
factorisation with its analysis, measured on the first recorded system by
``pressure_work_units.measure``. Prints a table and writes benchmarks/results/pressure_floor.json.

    .venv/bin/python benchmarks/pressure_floor.py
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spl

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import network_step as nb  # noqa: E402
from pressure_work_units import measure, write_results  # noqa: E402

from porenet.simulation import Simulation  # noqa: E402

RTOLS = (1e-12, 1e-9, 1e-6)
TAUS = (0.1, 0.01)


def system(sim: Simulation) -> dict:
    """The pressure system L p = b of the step just taken, in unscaled units (m³/(Pa·s)),
    with its solution p; the solver scaled it by 1/max g (docs/flow.md)."""
    cs = sim._solver._compiled
    g = sim._conductance(sim.throats.width, sim.throats.length)
    unscale = float(g.max())
    n, m = cs.n, cs.m
    ia, ib, gi = cs.ia[:m], cs.ib[:m], cs.gi[:m] * unscale
    lap = sp.coo_matrix(
        (np.r_[-gi, -gi], (np.r_[ia, ib], np.r_[ib, ia])), shape=(n, n)
    ).tocsr() + sp.diags(cs.diag * unscale)
    lap.sum_duplicates()
    return {
        "A": lap.tocsr(),
        "b": cs.rhs * unscale,
        "x": cs.x.copy(),
        "q": float(sim.flow.inlet_flow + sim.flow.outlet_flow) / 2.0,
    }


def phases() -> tuple[tuple[str, Simulation, int], ...]:
    """The two 40×40 states measured, as (label, simulation, steps before recording): the free
    phase from the lattice at φ = 0.71 and the stored late φ = 0.80 state."""
    return (
        ("free", Simulation(nb.config(40, 0.71, "stop")), 100),
        ("late", nb.jammed_simulation("stop", nb.LATE), 20),
    )


def record(sim: Simulation, warmup: int, steps: int) -> list[dict]:
    for _ in range(warmup):
        sim.step()
    seq = []
    for _ in range(steps):
        sim.step()
        seq.append(system(sim))
    return seq


def cg_iterations(a, b, x, apply_m, atol: float, max_it: int = 1000) -> int:
    """Iterations of preconditioned CG from ``x`` until ‖b − A x‖₂ ≤ atol."""
    x = x.copy()
    r = b - a @ x
    if np.linalg.norm(r) <= atol:
        return 0
    z = apply_m(r)
    p = z.copy()
    rz = r @ z
    for it in range(1, max_it + 1):
        q = a @ p
        alpha = rz / (p @ q)
        x += alpha * p
        r -= alpha * q
        if np.linalg.norm(r) <= atol:
            return it
        z = apply_m(r)
        rz, rz_old = r @ z, rz
        p = z + (rz / rz_old) * p
    return max_it


def corrected(a0, a, tau: float):
    """A0 plus every change of A − A0 larger than ``tau`` relative: throat terms
    w·(e_i − e_j)(e_i − e_j)ᵀ and reservoir (diagonal) terms; returns (matrix, rank)."""
    d = (a - a0).tocoo()
    up = d.row < d.col
    i, j, w = d.row[up], d.col[up], -d.data[up]
    ref = np.maximum(abs(a0[i, j]).A1, abs(a[i, j]).A1)
    keep = np.abs(w) > tau * ref
    i, j, w = i[keep], j[keep], w[keep]
    n = a.shape[0]
    # the diagonal left after the throat terms: changes of the reservoir throats
    all_i, all_j, all_w = d.row[up], d.col[up], -d.data[up]
    rest = d.tocsr().diagonal() - np.bincount(all_i, all_w, n) - np.bincount(all_j, all_w, n)
    keep_d = np.abs(rest) > tau * np.maximum(a0.diagonal(), a.diagonal())
    upd = sp.coo_matrix(
        (np.r_[w, w, -w, -w], (np.r_[i, j, i, j], np.r_[i, j, j, i])), shape=(n, n)
    ) + sp.diags(np.where(keep_d, rest, 0.0))
    return (a0 + upd).tocsc(), int(keep.sum() + keep_d.sum())


def phase_rows(label: str, seq: list[dict], it_ms: float, factor_ms: float) -> list[dict]:
    rows = []
    a0 = seq[0]["A"]
    lagged = spl.splu(a0.tocsc())
    for rtol in RTOLS:
        counts: dict[str, list[int]] = {"exact": [], "lagged": []}
        ranks: dict[str, list[int]] = {}
        for k in range(1, len(seq)):
            s = seq[k]
            atol = rtol * s["q"]
            x0 = seq[k - 1]["x"]
            exact = spl.splu(s["A"].tocsc())
            counts["exact"].append(cg_iterations(s["A"], s["b"], x0, exact.solve, atol))
            if s["A"].shape != a0.shape:  # a pore gained or lost at a line: not comparable
                continue
            counts["lagged"].append(cg_iterations(s["A"], s["b"], x0, lagged.solve, atol))
            for tau in TAUS:
                m, rank = corrected(a0, s["A"], tau)
                key = f"lagged+{tau:g}"
                lu = spl.splu(m)
                counts.setdefault(key, []).append(cg_iterations(s["A"], s["b"], x0, lu.solve, atol))
                ranks.setdefault(key, []).append(rank)
        for key, its in counts.items():
            mean_its = float(np.mean(its))
            ms = mean_its * it_ms + (factor_ms if key == "exact" else 0.0)
            rows.append(
                {
                    "phase": label,
                    "rtol": rtol,
                    "preconditioner": key,
                    "iterations_mean": mean_its,
                    "iterations_max": int(max(its)),
                    "rank_mean": float(np.mean(ranks[key])) if key in ranks else None,
                    "pressure_ms_estimate": ms,
                    "is_lower_bound": key.startswith("lagged+"),
                }
            )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--out", type=Path, default=HERE / "results" / "pressure_floor.json")
    args = ap.parse_args()
    rows, costs = [], {}
    print(
        f"{'phase':5s} {'rtol':>6s} {'preconditioner':15s} {'its mean':>8s} {'max':>4s} "
        f"{'rank':>6s} {'ms/step':>8s}"
    )
    for label, sim, warmup in phases():
        seq = record(sim, warmup, args.steps + 1)
        unit = measure(sim._solver._compiled, 20)
        it_ms = unit["iteration_ms"]
        factor_ms = unit["numeric_ms"] + unit["analysis_ms"]
        costs[label] = {"iteration_ms": it_ms, "factorisation_ms": factor_ms}
        for r in phase_rows(label, seq, it_ms, factor_ms):
            rows.append(r)
            rank = "" if r["rank_mean"] is None else f"{r['rank_mean']:6.0f}"
            bound = " ≥" if r["is_lower_bound"] else "  "
            print(
                f"{label:5s} {r['rtol']:6.0e} {r['preconditioner']:15s} "
                f"{r['iterations_mean']:8.2f} {r['iterations_max']:4d} {rank:>6s}"
                f"{bound}{r['pressure_ms_estimate']:6.2f}",
                flush=True,
            )
        print(
            f"  ({label}: one CG iteration {it_ms:.3f} ms, one factorisation with its analysis "
            f"{factor_ms:.3f} ms)"
        )
    write_results(args.out, "pressure_floor", {"rows": rows, "costs": costs})


if __name__ == "__main__":
    main()
