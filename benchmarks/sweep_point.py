"""Wall time per permeability-sweep point (κ at one w/d: 3 gaps × 3 meshes, Richardson).

Two modes:

* ``--from DIR`` (default ``docs/data/cell/sweep`` if it exists): read the stored points of
  a finished sweep and tabulate their wall time (per point, per solve, DOFs), the total and
  the projected total for the sweep;
* ``--run W [W ...]``: compute the points at these w/d from scratch in a temporary folder
  (no cache), e.g. ``mpirun -n 2 .venv/bin/python benchmarks/sweep_point.py --run 1.05 1.5 3``.

Prints a table and writes ``benchmarks/results/sweep_point.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def summarize(records: list[dict]) -> list[dict]:
    rows = []
    for r in sorted(records, key=lambda r: r["w_over_d"]):
        walls = [t for g in r["per_gap"].values() for t in g["wall_time"]]
        dofs = [n for g in r["per_gap"].values() for n in g["dofs"]]
        rows.append(
            {
                "w_over_d": r["w_over_d"],
                "solves": len(walls),
                "point_wall_s": r.get("wall_time", sum(walls)),
                "solve_wall_s_sum": sum(walls),
                "max_dofs": max(dofs),
                "rel_error": r["rel_error"],
            }
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--from", dest="src", default=str(ROOT / "docs" / "data" / "cell" / "sweep"))
    ap.add_argument("--run", type=float, nargs="+", default=None, help="w/d values to compute")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "sweep_point.json"))
    args = ap.parse_args(argv)

    from stokes_cell import sweep as sw

    t0 = time.perf_counter()
    if args.run:
        eps_doc = sw.read_json(ROOT / "docs" / "data" / "cell" / "gap_study.json")
        eps = sw.EpsModel(**eps_doc["eps_model"]) if eps_doc else sw.EpsModel()
        with tempfile.TemporaryDirectory() as tmp:
            tmp = sw._bcast(tmp)
            recs = sw.run_sweep(tmp, args.run, sw.DEFAULT_SWEEP_GAPS, sw.StudyConfig(), eps)
        mode = "fresh"
    else:
        recs = [json.loads(p.read_text()) for p in sorted(Path(args.src).glob("points/*.json"))]
        if not recs:
            print(f"error: no sweep points under {args.src}", file=sys.stderr)
            return 2
        mode = f"stored sweep {args.src}"
    rows = summarize(recs)
    if not sw._rank0():
        return 0
    total = sum(r["point_wall_s"] for r in rows)
    print(f"sweep point wall times ({mode}; ranks {recs[0]['provenance']['mpi_ranks']})")
    print(f"{'w/d':>7} {'solves':>6} {'point s':>8} {'solves s':>8} {'max DOFs':>9} {'err %':>6}")
    for r in rows:
        print(
            f"{r['w_over_d']:7.4f} {r['solves']:6d} {r['point_wall_s']:8.1f} "
            f"{r['solve_wall_s_sum']:8.1f} {r['max_dofs']:9d} {100 * r['rel_error']:6.2f}"
        )
    print(f"total {total:.0f} s over {len(rows)} points (mean {total / len(rows):.1f} s)")
    out = {
        "mode": mode,
        "rows": rows,
        "total_s": total,
        "points": len(rows),
        "max_rel_error": max(r["rel_error"] for r in rows),
        "machine": {"node": platform.node(), "cpus": __import__("os").cpu_count()},
        "provenance": recs[-1].get("provenance"),
        "benchmark_wall_s": time.perf_counter() - t0,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
