"""Cost of the slide rule's interior point iterations: the compiled Cholesky against PETSc's.

The interior point method factorises AAᵀ + diag(s/λ) on one pattern 10–30 times per QP
(:class:`porenet.cholesky.PatternCholesky`). Since 2026-12-23 that is the pressure solve's
compiled simplicial Cholesky (:mod:`porenet._flow_kernels`, AMD); before, PETSc's own Cholesky
(``PCCHOLESKY``, quotient minimum degree, values written into the array PETSc's matrix reads),
which is kept here as the baseline (:class:`PetscPatternCholesky`). From the stored 40×40,
φ = 0.71 state ``SLIDE`` (a slide-rule run of the paper preset's sensitivity study after its
20000 steps, where every QP goes to the interior point method) this script

* records the matrices the interior point method factorises in ``--steps`` slide-rule steps
  and times, per pattern and interleaved, an iteration's linear algebra: a factorisation and
  ``SOLVES`` solves (predictor, corrector and the Gondzio correctors: 3.7 solves per
  factorisation on this state), with the largest difference of the two solutions;
* times ``--steps`` whole slide-rule steps from that state with either implementation,
  interleaved over ``--repeat`` rounds (process time, median), and the largest difference of
  the positions after them (the two factorisations differ in rounding only).

    .venv/bin/python benchmarks/pattern_cholesky.py [--steps 3] [--repeat 5] [--out FILE]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import porenet.contacts.slide as slide
from porenet.cholesky import PatternCholesky, import_petsc

HERE = Path(__file__).resolve().parent
#: positions and velocities of the paper preset's contact_rule_slide run at φ = 0.71, seed 1,
#: after its 20000 steps (commit 5d882d8)
SLIDE = HERE / "data" / "slide_40x40_phi071.npz"
#: solves per factorisation in the interior point iterations of the SLIDE state
SOLVES = 4
sys.path.insert(0, str(HERE))
from network_step import jammed_simulation  # noqa: E402
from pressure_work_units import write_results  # noqa: E402


class PetscPatternCholesky:
    """The previous implementation (until 2026-12-23): PETSc's Cholesky on the pattern, ordered
    (QMD) and analysed once, numeric refactorisations with the values in PETSc's array."""

    def __init__(self, indptr: np.ndarray, indices: np.ndarray) -> None:
        PETSc = import_petsc()
        it = PETSc.IntType
        self.n = int(len(indptr) - 1)
        self._indptr = np.ascontiguousarray(indptr, dtype=it)
        self._indices = np.ascontiguousarray(indices, dtype=it)
        self._vals = np.zeros(len(indices), dtype=PETSc.ScalarType)
        self._mat = PETSc.Mat().createAIJWithArrays(
            (self.n, self.n), (self._indptr, self._indices, self._vals), comm=PETSc.COMM_SELF
        )
        self._mat.assemble()
        ksp = PETSc.KSP().create(comm=PETSc.COMM_SELF)
        ksp.setType("preonly")
        pc = ksp.getPC()
        pc.setType("cholesky")
        pc.setFactorSolverType("petsc")
        pc.setFactorOrdering("qmd")
        pc.setFactorPivot(zeropivot=1e-300)
        ksp.setOperators(self._mat)
        self._ksp, self._petsc = ksp, PETSc
        self._b, self._x = self._mat.createVecs()
        self.version = 0

    def factor(self, data: np.ndarray) -> int:
        self._vals[...] = data  # (MatCreateSeqAIJWithArrays does not copy: PETSc reads _vals)
        self._mat.stateIncrease()
        self._mat.assemble()
        try:
            self._ksp.setUp()
        except self._petsc.Error as exc:
            raise RuntimeError(f"Cholesky factorisation failed: {exc}") from None
        self.version += 1
        return self.version

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        self._b.setArray(rhs)
        self._ksp.solve(self._b, self._x)
        if self._ksp.getConvergedReason() < 0:
            raise RuntimeError("Cholesky solve failed (a failed factorisation)")
        return self._x.getArray().copy()

    def __del__(self) -> None:  # pragma: no cover - interpreter shutdown order varies
        for obj in (self._ksp, self._mat, self._b, self._x):
            obj.destroy()


IMPLEMENTATIONS = {"petsc": PetscPatternCholesky, "kernels": PatternCholesky}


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

    slide.PatternCholesky = Recording
    try:
        sim = jammed_simulation("slide", SLIDE)
        for _ in range(steps):
            sim.step()
    finally:
        slide.PatternCholesky = PatternCholesky
    return [r for r in seen if len(r["data"]) >= 5]


def iteration_ms(chol, values: list[np.ndarray], b: np.ndarray) -> tuple[float, list]:
    """Median time (ms) of a factorisation and SOLVES solves over the value sets; the
    solutions."""
    times, xs = [], []
    for data in values:
        t0 = time.perf_counter()
        chol.factor(data)
        x = chol.solve(b)
        for _ in range(SOLVES - 1):
            chol.solve(b)
        times.append(time.perf_counter() - t0)
        xs.append(x)
    return 1e3 * float(np.median(times)), xs


def steps_ms(implementation, steps: int) -> tuple[float, np.ndarray]:
    """Process time (ms) per slide-rule step from SLIDE with ``implementation``; positions."""
    slide.PatternCholesky = implementation
    try:
        sim = jammed_simulation("slide", SLIDE)
        t0 = time.process_time()
        for _ in range(steps):
            sim.step()
        return 1e3 * (time.process_time() - t0) / steps, sim.state.positions.copy()
    finally:
        slide.PatternCholesky = PatternCholesky


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--out", type=Path, default=HERE / "results" / "pattern_cholesky.json")
    args = ap.parse_args()
    records = capture(args.steps)
    rows = []
    print(f"per iteration (a factorisation and {SOLVES} solves), ms, best of {args.repeat}")
    print(f"{'rows':>6s} {'entries':>8s} {'sets':>5s} {'petsc':>8s} {'kernels':>8s} {'ratio':>6s}"
          f" {'max rel. difference':>20s}")  # fmt: skip
    for r in records:
        n = r["indptr"].size - 1
        b = np.random.default_rng(0).normal(size=n)
        chols = {k: c(r["indptr"], r["indices"]) for k, c in IMPLEMENTATIONS.items()}
        best = dict.fromkeys(chols, np.inf)
        xs = {}
        for _ in range(args.repeat):  # interleaved: the machine's speed drifts
            for k, chol in chols.items():
                t, xs[k] = iteration_ms(chol, r["data"], b)
                best[k] = min(best[k], t)
        diff = max(
            float(np.abs(x - y).max() / np.abs(y).max())
            for x, y in zip(xs["kernels"], xs["petsc"], strict=True)
        )
        row = {
            "rows": n,
            "entries": int(r["indices"].size),
            "value_sets": len(r["data"]),
            "factor_entries": chols["kernels"].factor_entries,
            "flops": chols["kernels"].flops,
            "petsc_ms": best["petsc"],
            "kernels_ms": best["kernels"],
            "petsc_over_kernels": best["petsc"] / best["kernels"],
            "max_relative_difference": diff,
        }
        rows.append(row)
        print(f"{n:6d} {row['entries']:8d} {row['value_sets']:5d} {best['petsc']:8.3f}"
              f" {best['kernels']:8.3f} {row['petsc_over_kernels']:6.2f} {diff:20.2e}")  # fmt: skip
    times: dict[str, list[float]] = {k: [] for k in IMPLEMENTATIONS}
    positions = {}
    for impl in IMPLEMENTATIONS.values():  # warm-up (compilation, imports)
        steps_ms(impl, 1)
    for _ in range(args.repeat):
        for k, impl in IMPLEMENTATIONS.items():
            t, positions[k] = steps_ms(impl, args.steps)
            times[k].append(t)
    med = {k: float(np.median(v)) for k, v in times.items()}
    d = float(jammed_simulation("slide", SLIDE).config.grains.diameter)
    dpos = float(np.abs(positions["kernels"] - positions["petsc"]).max()) / d
    steps = {
        "steps": args.steps,
        "petsc_ms_per_step": med["petsc"],
        "kernels_ms_per_step": med["kernels"],
        "petsc_over_kernels": med["petsc"] / med["kernels"],
        "max_position_difference_over_d": dpos,
        "ms_per_step_by_round": times,
    }
    print(
        f"whole steps from the φ = 0.71 slide state ({args.steps} steps, process time, median of "
        f"{args.repeat}): petsc {med['petsc']:.1f} ms, kernels {med['kernels']:.1f} ms "
        f"(×{steps['petsc_over_kernels']:.2f}); positions differ by ≤ {dpos:.2g} d"
    )
    write_results(args.out, "pattern_cholesky", {"rows": rows, "whole_steps": steps})


if __name__ == "__main__":
    main()
