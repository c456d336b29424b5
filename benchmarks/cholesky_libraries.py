"""Is a library's sparse Cholesky faster than the pressure solve's own kernel at 40×40 grains?

Issue 10's free phase needs the pressure solve well under 1 ms, and a numeric factorisation
(``porenet._flow_kernels.numeric_cholesky``, simplicial up-looking, ≈ 0.6 ns per multiply-add)
is most of it. This script times, on the pressure matrices of two real 40×40 states (the free
phase from the lattice, φ = 0.71, after 100 steps; the stored late φ = 0.80 state after 20
steps), the numeric refactorisation of the same matrix by

* ``ours``: the solver's kernel at the solver's own fill-reducing ordering;
* PETSc's ``PCCHOLESKY`` with each factorisation package this PETSc has (``petsc`` itself,
  ``cholmod`` — SuiteSparse's supernodal CHOLMOD, which picks its own ordering — and
  ``mumps``), each with ``nd`` and ``qmd`` orderings where the package takes one.

PETSc factorises at the first solve after the matrix values change, so its time is that of
a solve after a value change minus that of a repeated solve (both measured; the solve alone
is reported too). Times are the min over ``--repeat`` calls. Prints a table and writes
``benchmarks/results/cholesky_libraries.json``.

    .venv/bin/python benchmarks/cholesky_libraries.py [--repeat 30]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from pressure_floor import phases, record  # noqa: E402
from pressure_work_units import measure, write_results  # noqa: E402

from porenet.cholesky import import_petsc  # noqa: E402

#: (factorisation package, ordering) pairs tried; cholmod orders by itself
PACKAGES = (
    ("petsc", "nd"),
    ("petsc", "qmd"),
    ("cholmod", "natural"),
    ("mumps", "natural"),
)


def petsc_numeric(a, package: str, ordering: str, repeat: int) -> dict | None:
    """Numeric refactorisation and solve times (ms) of PETSc's Cholesky with ``package``, or
    None if this PETSc lacks the package."""
    PETSc = import_petsc()
    n = a.shape[0]
    it = PETSc.IntType
    indptr, indices = a.indptr.astype(it), a.indices.astype(it)
    mat = PETSc.Mat().createAIJ((n, n), csr=(indptr, indices, a.data.copy()), comm=PETSc.COMM_SELF)
    mat.assemble()
    ksp = PETSc.KSP().create(comm=PETSc.COMM_SELF)
    ksp.setOperators(mat)
    ksp.setType("preonly")
    pc = ksp.getPC()
    pc.setType("cholesky")
    try:
        pc.setFactorSolverType(package)
        pc.setFactorOrdering(ordering)
        ksp.setUp()
    except PETSc.Error:
        ksp.destroy()
        mat.destroy()
        return None
    b, x = mat.createVecs()
    b.set(1.0)
    refactor, solve = [], []
    for k in range(repeat + 1):
        # new values in the same pattern (a relative change of 1e-6: the same fill)
        mat.setValuesCSR(indptr, indices, a.data * (1.0 + 1e-6 * (k % 2)))
        mat.assemble()
        t0 = time.perf_counter()
        ksp.solve(b, x)
        t1 = time.perf_counter()
        ksp.solve(b, x)
        t2 = time.perf_counter()
        if k:  # (the first pair: warm-up)
            refactor.append(t1 - t0)
            solve.append(t2 - t1)
    residual = float(np.abs(a @ x.getArray() - 1.0).max() / np.abs(a.data).max())
    info = pc.getFactorMatrix().getInfo()
    for obj in (ksp, mat, b, x):
        obj.destroy()
    return {
        "numeric_ms": 1e3 * (min(refactor) - min(solve)),
        "solve_ms": 1e3 * min(solve),
        "factor_entries": int(info["nz_used"]),
        "relative_residual": residual,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=30)
    ap.add_argument("--out", type=Path, default=HERE / "results" / "cholesky_libraries.json")
    args = ap.parse_args()
    rows = []
    print(
        f"{'phase':5s} {'factorisation':18s} {'entries':>8s} {'numeric ms':>10s} {'solve ms':>9s}"
    )
    for label, sim, warmup in phases():
        (system,) = record(sim, warmup, 1)
        unit = measure(sim._solver._compiled, args.repeat)
        found = [
            {
                "phase": label,
                "factorisation": "ours",
                "factor_entries": int(unit["lnz"]),
                "numeric_ms": unit["numeric_ms"],
                "solve_ms": None,
            }
        ]
        for package, ordering in PACKAGES:
            r = petsc_numeric(system["A"], package, ordering, args.repeat)
            if r is not None:
                found.append({"phase": label, "factorisation": f"{package}/{ordering}", **r})
        for r in found:
            r["ratio_to_ours"] = r["numeric_ms"] / unit["numeric_ms"]
            solve = "" if r["solve_ms"] is None else f"{r['solve_ms']:9.3f}"
            print(
                f"{label:5s} {r['factorisation']:18s} {r['factor_entries']:8d} "
                f"{r['numeric_ms']:10.3f} {solve:>9s}"
            )
        rows.extend(found)
    write_results(args.out, "cholesky_libraries", {"rows": rows, "repeat": args.repeat})


if __name__ == "__main__":
    main()
