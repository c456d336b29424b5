"""Cost of one interior point iteration of the slide rule's contact QP (porenet.cholesky).

The interior point method factorises AAᵀ + diag(s/λ) on one pattern 15–30 times per QP
(:class:`porenet.cholesky.PatternCholesky`, PETSc's Cholesky). This script records those
matrices from slide-rule steps of the stored 40×40, φ = 0.71 state ``SLIDE`` (a slide-rule run
of the paper preset's sensitivity study after its 20000 steps, where every QP goes to the
interior point method: 24–30 iterations on 2 800–2 950 rows) and times, per matrix and interleaved in one process, a factorisation and two solves
(the predictor and the corrector of an iteration)

* ``in_place``: the values written into the array PETSc's matrix reads (the current code),
* ``set_values``: the same through ``setValuesCSR`` (the code before 2026-12-22),
* ``kernels``: the simplicial up-looking Cholesky of the pressure solve
  (:mod:`porenet._flow_kernels`, AMD ordering), the alternative that was measured and not used.

The first two must give the same solutions bit for bit (every value set, every round). Times are medians over the matrices of
each pattern, min over ``--repeat`` rounds.

    .venv/bin/python benchmarks/pattern_cholesky.py [--steps 3] [--out FILE]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import porenet.cholesky as cholesky
from porenet import _flow_kernels as _k
from porenet.cholesky import PatternCholesky
from porenet.flow import _fill_reducing_ordering

HERE = Path(__file__).resolve().parent
#: positions and velocities of the paper preset's contact_rule_slide run at φ = 0.71, seed 1,
#: after its 20000 steps (commit 5d882d8)
SLIDE = HERE / "data" / "slide_40x40_phi071.npz"
sys.path.insert(0, str(HERE))
from network_step import jammed_simulation  # noqa: E402
from pressure_work_units import write_results  # noqa: E402


def capture(steps: int, per_pattern: int = 30) -> list[dict]:
    """The patterns and value sets the interior point method factorised in ``steps`` steps."""
    seen: list[dict] = []

    class Recording(PatternCholesky):
        def __init__(self, indptr, indices):
            super().__init__(indptr, indices)
            self._record = {"indptr": np.array(indptr), "indices": np.array(indices), "data": []}
            seen.append(self._record)

        def factor(self, data):
            if len(self._record["data"]) < per_pattern:
                self._record["data"].append(np.array(data, dtype=float))
            return super().factor(data)

    original = cholesky.PatternCholesky
    import porenet.contacts.slide as slide

    slide.PatternCholesky = Recording
    try:
        sim = jammed_simulation("slide", SLIDE)
        for _ in range(steps):
            sim.step()
    finally:
        slide.PatternCholesky = original
    return [r for r in seen if len(r["data"]) >= 5]


class KernelCholesky:
    """The pressure solve's compiled Cholesky on a symmetric CSR pattern (for comparison)."""

    def __init__(self, indptr: np.ndarray, indices: np.ndarray) -> None:
        n = indptr.size - 1
        col = np.repeat(np.arange(n), np.diff(indptr))
        upper = indices < col
        self.n, self.off, self.dpos = n, np.flatnonzero(upper), np.flatnonzero(indices == col)
        self.ia, self.ib = indices[upper].astype(np.int64), col[upper].astype(np.int64)
        self.m = self.off.size
        self.perm = _fill_reducing_ordering(n, self.ia, self.ib)
        self.pinv = np.empty(n, np.int64)
        self.pinv[self.perm] = np.arange(n)
        i8 = np.int64
        self.cp, self.ci = np.empty(n + 1, i8), np.empty(n + self.m, i8)
        self.cx, self.w = np.empty(n + self.m), np.empty(2 * n, i8)
        self.parent, self.count, self.lp = np.empty(n, i8), np.empty(n, i8), np.empty(n + 1, i8)
        self.gi, self.diag = np.zeros(self.m), np.zeros(n)
        self._permute()
        lnz, self.flops = _k.symbolic_cholesky(
            self.cp, self.ci, self.parent, self.count, self.lp, self.w
        )
        self.lnz = int(lnz)
        self.li, self.lx = np.empty(self.lnz, np.int32), np.empty(self.lnz)
        self.y, self.dinv, self.work = np.empty(n), np.empty(n), np.empty((3, n), i8)

    def _permute(self) -> None:
        _k.permute_upper(
            self.ia, self.ib, self.gi, self.m, self.diag, self.pinv,
            self.cp, self.ci, self.cx, self.w[: self.n],
        )  # fmt: skip

    def factor(self, data: np.ndarray) -> None:
        np.negative(data[self.off], out=self.gi)
        self.diag[:] = data[self.dpos]
        self._permute()
        w = self.work
        if _k.numeric_cholesky(
            self.cp, self.ci, self.cx, self.parent, self.lp, self.li, self.lx, self.y,
            w[0], w[1], w[2],
        ):  # fmt: skip
            raise RuntimeError("not positive definite")
        _k.inverse_diagonal(self.lp, self.lx, self.dinv)

    def solve(self, b: np.ndarray) -> np.ndarray:
        x = np.empty(self.n)
        _k.cholesky_solve(self.lp, self.li, self.lx, self.dinv, self.perm, b, x, self.y)
        return x


def iteration_ms(chol, values: list[np.ndarray], b: np.ndarray) -> tuple[float, list]:
    """Median time (ms) of factor + two solves over the value sets; every solution."""
    times = []
    xs = []
    for data in values:
        t0 = time.perf_counter()
        chol.factor(data)
        x = chol.solve(b)
        chol.solve(-b)
        times.append(time.perf_counter() - t0)
        xs.append(x)
    return 1e3 * float(np.median(times)), xs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--out", type=Path, default=HERE / "results" / "pattern_cholesky.json")
    args = ap.parse_args()
    records = capture(args.steps)
    rows = []
    print(f"{'rows':>6s} {'entries':>8s} {'sets':>5s} {'in place':>9s} {'setValuesCSR':>13s}"
          f" {'kernels':>8s} (ms per factorisation + 2 solves)  identical")  # fmt: skip
    for r in records:
        n = r["indptr"].size - 1
        b = np.random.default_rng(0).normal(size=n)
        in_place = PatternCholesky(r["indptr"], r["indices"])
        set_values = PatternCholesky(r["indptr"], r["indices"])
        set_values._shares_values = False
        kernels = KernelCholesky(r["indptr"], r["indices"])
        best = {"in_place": np.inf, "set_values": np.inf, "kernels": np.inf}
        identical = True
        for _ in range(args.repeat):  # interleaved: the machine's speed drifts
            t_a, x_a = iteration_ms(in_place, r["data"], b)
            t_b, x_b = iteration_ms(set_values, r["data"], b)
            t_c, _ = iteration_ms(kernels, r["data"], b)
            identical &= all(np.array_equal(a, b) for a, b in zip(x_a, x_b, strict=True))
            for key, t in zip(best, (t_a, t_b, t_c), strict=True):
                best[key] = min(best[key], t)
        row = {
            "rows": n,
            "entries": int(r["indices"].size),
            "value_sets": len(r["data"]),
            "kernel_factor_entries": kernels.lnz,
            "kernel_flops": float(kernels.flops),
            **{f"{k}_ms": v for k, v in best.items()},
            "set_values_over_in_place": best["set_values"] / best["in_place"],
            "identical": identical,
        }
        rows.append(row)
        print(f"{n:6d} {row['entries']:8d} {row['value_sets']:5d} {best['in_place']:9.3f}"
              f" {best['set_values']:13.3f} {best['kernels']:8.3f}"
              f"{'':35s}{identical}")  # fmt: skip
        for chol in (in_place, set_values):
            chol.close()
    write_results(args.out, "pattern_cholesky", {"rows": rows})


if __name__ == "__main__":
    main()
