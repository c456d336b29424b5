"""Steps per second of the erosion loop, full vs incremental re-triangulation, with a time split.

    .venv/bin/python benchmarks/network_step.py [--sizes 40,100,200,400] [--steps 200] [--quick]

Prints a table and writes benchmarks/results/network_step.json. The baseline for the speed-up
is the full re-triangulation path, run in the same process on the same configuration.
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

from porenet.io import git_commit, versions
from porenet.params import SimulationConfig
from porenet.simulation import Simulation


def bench(n: int, path: str, steps: int, porosity: float, backend: str) -> dict:
    cfg = SimulationConfig().with_overrides(
        {
            "network.nx": n,
            "network.ny": n,
            "network.porosity": porosity,
            "dynamics.triangulation": path,
            "flow.backend": backend,
            "run.max_steps": steps + 10,
            "run.checkpoint_every": 10**9,
        }
    )
    sim = Simulation(cfg)
    for _ in range(3):  # warm-up: caches, first solver set-up
        sim.step()
    for k in sim.timings:
        sim.timings[k] = 0.0
    t0 = time.perf_counter()
    for _ in range(steps):
        sim.step()
    wall = time.perf_counter() - t0
    split = {k: v / steps * 1e3 for k, v in sim.timings.items()}
    return {
        "grains": n * n,
        "side": n,
        "path": path,
        "backend": backend,
        "steps": steps,
        "steps_per_s": steps / wall,
        "ms_per_step": wall / steps * 1e3,
        "us_per_grain_step": wall / steps / (n * n) * 1e6,
        "split_ms": split,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="40,100,200,400")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--porosity", type=float, default=0.71)
    ap.add_argument("--backend", default="petsc")
    ap.add_argument("--quick", action="store_true", help="40 and 100 only, 50 steps")
    ap.add_argument("--out", default=str(Path(__file__).with_name("results") / "network_step.json"))
    args = ap.parse_args()
    sizes = [40, 100] if args.quick else [int(s) for s in args.sizes.split(",")]
    steps = 50 if args.quick else args.steps
    rows = []
    for n in sizes:
        k = max(10, min(steps, int(steps * (40 / n) ** 2 * 4)))
        for path in ("full", "incremental"):
            r = bench(n, path, k, args.porosity, args.backend)
            rows.append(r)
            print(
                f"{n:>4}x{n:<4} {path:<11} {r['steps_per_s']:9.1f} steps/s  "
                f"{r['ms_per_step']:8.3f} ms/step  {r['us_per_grain_step']:6.3f} µs/grain/step  "
                + "  ".join(f"{a} {b:.3f}" for a, b in r["split_ms"].items()),
                flush=True,
            )
    print()
    print(
        f"{'grains':>8} {'full st/s':>10} {'incr st/s':>10} {'speed-up':>9} {'µs/grain (incr)':>16}"
    )
    base_cost = None
    for n in sizes:
        f = next(r for r in rows if r["side"] == n and r["path"] == "full")
        i = next(r for r in rows if r["side"] == n and r["path"] == "incremental")
        base_cost = base_cost or i["us_per_grain_step"]
        print(
            f"{n * n:>8} {f['steps_per_s']:>10.1f} {i['steps_per_s']:>10.1f} "
            f"{i['steps_per_s'] / f['steps_per_s']:>9.2f} {i['us_per_grain_step']:>10.3f} "
            f"({i['us_per_grain_step'] / base_cost:.2f}× of {sizes[0]}²)"
        )
    out = {
        "benchmark": "network_step",
        "rows": rows,
        "commit": git_commit(),
        "versions": versions(),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
        "argv": sys.argv,
        "date": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    _ = np
    main()
