"""Benchmark of the channel-cell Stokes solver: MINRES + block AMG vs MUMPS LU.

The cell at w/d = 1.5 (default gap) on meshes of about 30k, 150k and 500k DOFs: mesh,
assembly, solver set-up and solve times, MINRES iterations, peak memory, and the direct solver
on the same mesh in the same run. Prints a table and writes benchmarks/results/cell_solver.json.

    .venv/bin/python benchmarks/cell_solver.py [--quick]
    mpirun -n 2 .venv/bin/python benchmarks/cell_solver.py

MUMPS is skipped above ``--mumps-max-dofs`` (default 200000; its fill-in and time grow much
faster than the iterative solver's) and the table says so.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time
from pathlib import Path

from stokes_cell import _dolfinx as dx
from stokes_cell.geometry import CellParams, MeshParams, create_cell_mesh
from stokes_cell.permeability import CellSolver, cell_result
from stokes_cell.problem import channel_bcs
from stokes_cell.solvers import BlockSolver, SolverParams, resolve_amg

#: refinement parameter h -> about 30k, 150k, 500k DOFs at w/d = 1.5, eps = 0.02
SIZES = {"30k": 0.19, "150k": 0.088, "500k": 0.05}


def peak_mb(comm) -> float:
    """Sum over ranks of the peak resident set size of the process so far (MB; cumulative
    over the run, so it includes earlier, smaller stages)."""
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return comm.allreduce(kb, op=dx.MPI.SUM) / 1024.0


def rss_mb(comm) -> float:
    """Sum over ranks of the current resident set size (MB), taken while the solver's data
    (AMG hierarchy or LU factors) is alive: the memory this stage holds."""
    try:
        with open("/proc/self/statm") as fh:
            pages = int(fh.read().split()[1])
        mb = pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        mb = float("nan")
    return comm.allreduce(mb, op=dx.MPI.SUM)


def run_size(label: str, h: float, args, comm) -> dict:
    cell = CellParams(w_over_d=1.5)
    row: dict = {"label": label, "h": h, "ranks": comm.size}
    comm.barrier()
    t0 = time.perf_counter()
    cm = create_cell_mesh(cell, MeshParams(h=h), comm)
    comm.barrier()
    row["mesh_s"] = time.perf_counter() - t0
    it_params = SolverParams(method="iterative", rtol=args.rtol, amg=args.amg)
    t0 = time.perf_counter()
    cs = CellSolver(cm, channel_bcs(cell.dp), cell.mu, 2, it_params)
    comm.barrier()
    row["dofs"] = cs.pb.dofs
    row["cells"] = cm.num_cells
    row["assembly_s"] = cs.timings["forms"] + cs.timings["assembly"]
    t0 = time.perf_counter()
    info = cs.solve({"inlet": cell.dp, "outlet": 0.0})
    comm.barrier()
    row["iterative"] = {
        "amg": info.amg,
        "setup_s": cs.timings["solver_setup"],
        "solve_s": time.perf_counter() - t0,
        "total_s": cs.timings["solver_setup"] + time.perf_counter() - t0,
        "iterations": info.iterations,
        "kappa_over_d2": cell_result(cell, cs, info, cell.dp).kappa_over_d2,
        "rss_mb": rss_mb(comm),
        "peak_mb": peak_mb(comm),
    }
    if row["dofs"] <= args.mumps_max_dofs:
        t0 = time.perf_counter()
        ds = BlockSolver(cs.A, cs.P, SolverParams(method="direct"))
        comm.barrier()
        t_fact = time.perf_counter() - t0
        x = cs.x.duplicate()
        from stokes_cell.problem import assemble_rhs

        b = assemble_rhs(cs.pb)
        t1 = time.perf_counter()
        ds.solve(b, x)
        comm.barrier()
        t_solve = time.perf_counter() - t1
        cs.x = x
        xu, xp = x.getNestSubVecs()
        dx.vec_to_function(xu, cs.pb.u)
        dx.vec_to_function(xp, cs.pb.p)
        k_direct = cell_result(cell, cs, info, cell.dp).kappa_over_d2
        mem_direct = rss_mb(comm)
        row["direct"] = {
            "setup_s": t_fact,
            "solve_s": t_solve,
            "total_s": t_fact + t_solve,
            "kappa_over_d2": k_direct,
            "rss_mb": mem_direct,
            "peak_mb": peak_mb(comm),
        }
        row["speedup"] = row["direct"]["total_s"] / row["iterative"]["total_s"]
        row["kappa_rel_diff"] = abs(row["iterative"]["kappa_over_d2"] / k_direct - 1.0)
        ds.destroy()
    else:
        row["direct"] = None
        row["direct_skipped"] = f"dofs > --mumps-max-dofs {args.mumps_max_dofs}"
    cs.destroy()
    return row


def table(rows: list[dict]) -> str:
    head = (
        f"{'size':>5} {'DOFs':>8} {'mesh s':>7} {'asm s':>6} | {'MINRES s':>8} "
        f"{'its':>4} {'RSS MB':>8} | {'MUMPS s':>8} {'RSS MB':>8} | {'speedup':>7}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        it, d = r["iterative"], r["direct"]
        ds = f"{d['total_s']:8.2f} {d['rss_mb']:8.0f}" if d else f"{'skipped':>8} {'':>8}"
        sp = f"{r['speedup']:7.1f}" if d else f"{'-':>7}"
        lines.append(
            f"{r['label']:>5} {r['dofs']:>8} {r['mesh_s']:7.2f} {r['assembly_s']:6.2f} | "
            f"{it['total_s']:8.2f} {it['iterations']:>4} {it['rss_mb']:8.0f} | {ds} | {sp}"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="only the ~30k-DOF mesh")
    p.add_argument("--sizes", nargs="*", default=None, help=f"subset of {list(SIZES)}")
    p.add_argument("--rtol", type=float, default=1e-7)
    p.add_argument("--amg", default="auto", choices=("auto", "gamg", "hypre"))
    p.add_argument("--mumps-max-dofs", type=int, default=200_000)
    p.add_argument("--out", default=str(Path(__file__).parent / "results" / "cell_solver.json"))
    args = p.parse_args(argv)
    comm = dx.MPI.COMM_WORLD
    labels = ["30k"] if args.quick else (args.sizes or list(SIZES))
    rows = []
    for lab in labels:
        rows.append(run_size(lab, SIZES[lab], args, comm))
        if comm.rank == 0:
            print(table(rows[-1:]).splitlines()[-1], flush=True)
    if comm.rank == 0:
        print()
        print(f"w/d = 1.5, eps = 0.02, P2/P1, {comm.size} rank(s), AMG {resolve_amg(args.amg)}")
        print(table(rows))
        print("times: MINRES/MUMPS = solver set-up + solve; RSS = resident memory summed over")
        print("ranks while the solver is alive (peak_mb in the JSON is the cumulative peak)")
        for r in rows:
            if r["direct"] is None:
                print(f"{r['label']}: MUMPS skipped ({r['direct_skipped']})")
        out = {
            "benchmark": "cell_solver",
            "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "ranks": comm.size,
            "dolfinx": ".".join(map(str, dx.DOLFINX_VERSION)),
            "petsc": ".".join(map(str, dx.PETSc.Sys.getVersion())),
            "python": sys.version.split()[0],
            "machine": platform.machine(),
            "cpus": os.cpu_count(),
            "rtol": args.rtol,
            "rows": rows,
        }
        path = Path(args.out)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(out, indent=2))
        os.replace(tmp, path)
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
