"""Flow part of one erosion step, before and after issue 10 (same process, same networks).

Records the networks of real runs (triangulation + positions at every step, the slide rule
from the lattice) and replays them through

* baseline: ``porenet/flow.py`` of commit ``BASELINE`` (loaded from ``git show`` into a module)
  with the numpy throat geometry (``throats._build_throats_numpy``) and the numpy conductance;
* new: ``build_throats`` + ``throat_conductance`` + ``PressureSolver`` of this tree.

Times per step (ms): min over ``--repeat`` replays of the mean over the sequence (the machine
is shared: the min is the least disturbed). Prints a table and writes JSON to
``benchmarks/results/pressure_solve.json``.

    PYTHONPATH=. python benchmarks/pressure_solve.py [--quick]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BASELINE = "b0538cb"


def load_baseline(commit: str = BASELINE, path: str = "porenet/flow.py"):
    """The module at ``path`` as of ``commit``, loaded under a name of its own (by default
    ``porenet/flow.py``, which imports the current kernels, ``porenet._flow_kernels``)."""
    src = subprocess.run(
        ["git", "-C", str(ROOT), "show", f"{commit}:{path}"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    name = f"{Path(path).stem}_{commit}"
    file = Path(tempfile.mkdtemp()) / f"{name}.py"
    file.write_text(src)
    spec = importlib.util.spec_from_file_location(name, file)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def record(nx: int, porosity: float, steps: int):
    from porenet.params import SimulationConfig
    from porenet.simulation import Simulation

    cfg = SimulationConfig().with_overrides(
        {
            "network.nx": nx,
            "network.ny": nx,
            "network.porosity": porosity,
            "run.checkpoint_every": 10**9,
            "dynamics.contact_rule": "slide",
        }
    )
    sim = Simulation(cfg)
    seq = []
    orig = sim.solve_flow

    def hook():
        seq.append((sim.triangulation, sim.state.positions.copy(), *sim.y_bounds))
        return orig()

    sim.solve_flow = hook
    for _ in range(steps):
        sim.step()
    return sim, cfg, seq


def replay(sim, cfg, seq, new: bool, fb):
    from porenet.flow import PressureSolver, throat_conductance
    from porenet.throats import _build_throats_numpy, build_throats

    d, mu, curve = sim.diameter, cfg.fluid.viscosity, sim.curve
    solver = (
        PressureSolver(cfg.flow.backend, cfg.flow.rtol)
        if new
        else fb.PressureSolver(cfg.flow.backend, cfg.flow.rtol)
    )
    t_thr = t_sol = 0.0
    its = 0
    out = []
    for tri, pos, y_out, y_in in seq:
        t0 = time.perf_counter()
        if new:
            th = build_throats(tri, pos, y_in, y_out, reservoir=cfg.flow.reservoir)
            g = throat_conductance(th.width, th.length, d, mu, curve)
        else:
            th = _build_throats_numpy(tri, pos, y_in, y_out, reservoir=cfg.flow.reservoir)
            g = th.width * d * (curve.kappa_over_d2(th.width / d) * (d * d)) / (mu * th.length)
        t1 = time.perf_counter()
        f = solver.solve(
            th, g, len(tri.triangles), cfg.flow.pressure_drop, 0.0, sim.lx, sim.ly, d, mu
        )
        t2 = time.perf_counter()
        t_thr += t1 - t0
        t_sol += t2 - t1
        its += f.iterations
        out.append(f.pressure)
    n = len(seq)
    return dict(
        throats_ms=1e3 * t_thr / n,
        solve_ms=1e3 * t_sol / n,
        iterations=its / n,
        pc_builds=solver.stats["pc_builds"],
    ), out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    cases = [(40, 0.71, 300), (40, 0.57, 150), (100, 0.71, 40), (200, 0.71, 12)]
    if a.quick:
        cases = [(40, 0.71, 60), (100, 0.71, 10)]
    fb = load_baseline()
    rows = []
    for nx, phi, steps in cases:
        sim, cfg, seq = record(nx, phi, steps)
        res = {"baseline": None, "new": None}
        for _ in range(a.repeat):  # interleaved, so that both see the same machine load
            for name, new in (("baseline", False), ("new", True)):
                r, p = replay(sim, cfg, seq, new, fb)
                r["total_ms"] = r["throats_ms"] + r["solve_ms"]
                if res[name] is None or r["total_ms"] < res[name]["total_ms"]:
                    res[name] = r
                res[name + "_p"] = p
        dp = max(np.abs(x - y).max() for x, y in zip(res["baseline_p"], res["new_p"], strict=True))
        row = dict(
            nx=nx,
            porosity=phi,
            steps=steps,
            pores=int(len(seq[-1][0].triangles)),
            grains=nx * nx,
            baseline=res["baseline"],
            new=res["new"],
            speedup=res["baseline"]["total_ms"] / res["new"]["total_ms"],
            max_pressure_difference_over_dp=float(dp / cfg.flow.pressure_drop),
        )
        row["new_us_per_grain"] = 1e3 * row["new"]["total_ms"] / row["grains"]
        row["baseline_us_per_grain"] = 1e3 * row["baseline"]["total_ms"] / row["grains"]
        rows.append(row)
        b, nw = row["baseline"], row["new"]
        print(
            f"{nx}x{nx} phi={phi} pores={row['pores']} steps={steps}: baseline "
            f"{b['throats_ms']:.3f}+{b['solve_ms']:.3f}={b['total_ms']:.3f} ms ({b['iterations']:.1f} its) | new "
            f"{nw['throats_ms']:.3f}+{nw['solve_ms']:.3f}={nw['total_ms']:.3f} ms ({nw['iterations']:.1f} its, "
            f"{nw['pc_builds']} factorisations) | x{row['speedup']:.2f} | {row['new_us_per_grain']:.3f} us/grain "
            f"| max |dp|/Δp {row['max_pressure_difference_over_dp']:.1e}",
            flush=True,
        )
    meta = dict(
        baseline_commit=BASELINE,
        python=platform.python_version(),
        numpy=np.__version__,
        machine="2-core KVM Xeon (Sapphire Rapids), shared with other developers' jobs",
        load_average=os.getloadavg(),
        timing="min over repeats of the mean ms per step",
    )
    try:
        from porenet.cholesky import import_petsc

        meta["petsc"] = ".".join(map(str, import_petsc().Sys.getVersion()))
        import numba

        meta["numba"] = numba.__version__
    except Exception:  # pragma: no cover
        pass
    out = (
        ROOT
        / "benchmarks"
        / "results"
        / ("pressure_solve_quick.json" if a.quick else "pressure_solve.json")
    )
    out.write_text(json.dumps(dict(meta=meta, rows=rows), indent=1))
    print("wrote", out)


if __name__ == "__main__":
    main()
