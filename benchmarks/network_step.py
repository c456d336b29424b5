"""Steps per second of the erosion loop, with the split per step, for both contact rules.

    .venv/bin/python benchmarks/network_step.py [--sizes 40,100,200,400] [--steps 200]
    .venv/bin/python benchmarks/network_step.py --profile [--steps 500]
    .venv/bin/python benchmarks/network_step.py --make-jammed     # regenerate the jammed state
    .venv/bin/python benchmarks/network_step.py --kernels [--steps 300]   # inside kernels vs not

Default mode: the first steps from the initial lattice at each size, the stop rule (default)
and the slide rule (the comparison, in the same process), incremental triangulation, with the
full re-triangulation path as the baseline at the smallest size. ``--profile``: 40×40 grains,
both rules, in the free phase (the first ``--steps`` steps from the lattice, φ = 0.71) and
in the jammed phase (from ``benchmarks/data/jammed_40x40_phi057.npz``: a φ = 0.57 layer after
5000 stop-rule steps) and in the late phase of a φ = 0.80 run (``late_40x40_phi080.npz``, also
on the full re-triangulation path as a baseline; free and late phases also with the pressure
solver of commit ``BASELINE_FLOW``, ``flow = "0b561ef"``; and, interleaved with the current code in
chunks of 50 steps, the stop rule with the flow kernels of commit ``BASELINE_KERNELS`` in all
three phases, which must give the same positions bit for bit, with the flow and line-push
kernels of commit ``BASELINE_STEP`` in all three phases, bit for bit too, and with the pressure
solver of ``BASELINE_FLOW`` in the free and late phases), with the split per step
(triangulation, throats, pressure, drag, contacts, bookkeeping) and the contact step alone
(one step's inputs replayed, so the rest of the step does not evict its data from the
caches). ``--kernels``: the same three phases (stop rule), the time inside the compiled
kernels against the rest of the step (Python and numpy between them), per kernel. Tables are
printed and stored in benchmarks/results/*.json.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from pressure_solve import load_baseline

import porenet.contacts.lines
import porenet.flow
import porenet.simulation as simulation
import porenet.throats
from porenet.io import git_commit, versions, write_npz_atomic
from porenet.params import SimulationConfig
from porenet.simulation import NetworkState, Simulation

HERE = Path(__file__).resolve().parent
JAMMED = HERE / "data" / "jammed_40x40_phi057.npz"
#: a φ = 0.80 layer after 78000 stop-rule steps of a paper-preset run (seed 1, commit 6c66b88):
#: dendrites, and a void near the inlet bridged by edges spanning 0.32·lx
LATE = HERE / "data" / "late_40x40_phi080.npz"
#: the pressure solver before the cost-based ordering, the calibrated work units and the
#: back-off of the re-measurements (issue 10, 2026-12-18, third session)
BASELINE_FLOW = "0b561ef"
#: the compiled flow kernels before their hot loops indexed with unsigned integers (issue 10,
#: 2026-12-20): the same arithmetic, so the two runs must agree bit for bit
BASELINE_KERNELS = "a8dee45"
#: the code before the grid lookup of the curve's segments (``conductance_exponent``) and the
#: push kernel that skips cells without a pushed grain (issue 10, 2026-12-23): the same
#: arithmetic, so the two runs must agree bit for bit
BASELINE_STEP = "65a6dea"
#: modules that call the flow kernels (through their attribute ``_k``)
KERNEL_USERS = (porenet.flow, porenet.throats)


def config(
    n: int, porosity: float, rule: str, path: str = "incremental", push: str = "along_flow"
) -> SimulationConfig:
    return SimulationConfig().with_overrides(
        {
            "network.nx": n,
            "network.ny": n,
            "network.porosity": porosity,
            "dynamics.triangulation": path,
            "dynamics.contact_rule": rule,
            "dynamics.line_push": push,
            "run.checkpoint_every": 10**9,
        }
    )


def measure(sim: Simulation, steps: int, warmup: int = 20) -> dict:
    for _ in range(warmup):  # caches, first solver set-up, kernel loading and compiling
        sim.step()
    start = mark(sim)
    t0 = time.perf_counter()
    for _ in range(steps):
        sim.step()
    return step_row(sim, steps, time.perf_counter() - t0, start)


def mark(sim: Simulation) -> tuple[dict, int]:
    """Start a measurement: the split per part counts from zero; returns the solver's counters
    and the fallbacks so far, for :func:`step_row`."""
    for k in sim.timings:
        sim.timings[k] = 0.0
    return dict(sim._solver.stats), sim.fallbacks


def step_row(sim: Simulation, steps: int, wall: float, start: tuple[dict, int]) -> dict:
    """The table row of ``steps`` measured steps that took ``wall`` seconds since ``mark``."""
    stats0, fallbacks0 = start
    n = len(sim.state.positions)
    return {
        "grains": n,
        "steps": steps,
        "steps_per_s": steps / wall,
        "ms_per_step": wall / steps * 1e3,
        "us_per_grain_step": wall / steps / n * 1e6,
        "split_ms": {k: v / steps * 1e3 for k, v in sim.timings.items()},
        "contacts_per_step": float(np.mean(sim.series["contacts"][-steps:])),
        # per measured step: solves, new orderings, factorisations, CG iterations
        "solver": {k: (sim._solver.stats[k] - stats0[k]) / steps for k in stats0},
        "fallbacks_per_step": (sim.fallbacks - fallbacks0) / steps,
    }


def jammed_simulation(
    rule: str, path: Path = JAMMED, triangulation: str = "incremental", push: str = "along_flow"
) -> Simulation:
    """A 40×40 simulation at step 0 from a stored state (``benchmarks/data/*.npz``: positions,
    velocities, porosity)."""
    data = np.load(path)
    cfg = config(40, float(data["porosity"]), rule, triangulation, push)
    state = NetworkState(
        step=0, time=0.0, positions=data["positions"].copy(), velocities=data["velocities"].copy()
    )
    return Simulation(cfg, state=state)


def make_jammed(steps: int = 5000) -> None:
    sim = Simulation(config(40, 0.57, "stop"))
    t0 = time.perf_counter()
    for k in range(steps):
        sim.step()
        if (k + 1) % 500 == 0:
            print(f"  step {k + 1}: {time.perf_counter() - t0:.0f} s", flush=True)
    write_npz_atomic(
        JAMMED,
        positions=sim.state.positions,
        velocities=sim.state.velocities,
        porosity=np.array(0.57),
        steps=np.array(steps),
        commit=np.array(git_commit() or ""),
    )
    print(f"wrote {JAMMED} ({steps} steps, {time.perf_counter() - t0:.0f} s)")


def _line(label: str, r: dict) -> str:
    split = "  ".join(f"{a} {b:.3f}" for a, b in r["split_ms"].items())
    return (
        f"{label:<28} {r['steps_per_s']:9.1f} steps/s {r['ms_per_step']:8.3f} ms/step  "
        f"{r['us_per_grain_step']:6.3f} µs/grain  [{split}] ms, {r['contacts_per_step']:.0f} contacts"
    )


def contact_step_alone(sim: Simulation, repeats: int = 500) -> float:
    """ms of one contact step, its inputs captured from the next step and replayed alone.

    The run's neighbour list is put back to its state before the step for every replay: it
    carries the interior point starts of the slide rule, which a replay of the same step
    would otherwise take from that very problem's solution."""
    captured = {}
    real = simulation.contact_step

    def capture(*args):
        captured["args"] = args
        return real(*args)

    simulation.contact_step = capture
    try:
        sim.step()
    finally:
        simulation.contact_step = real
    args = captured["args"]
    nl = sim.neighbours
    state = copy.deepcopy((nl._warm, nl._routes))
    real(*args)
    elapsed = 0.0
    for _ in range(repeats):
        nl._warm, nl._routes = copy.deepcopy(state)
        t0 = time.perf_counter()
        real(*args)
        elapsed += time.perf_counter() - t0
    return elapsed / repeats * 1e3


def interleaved(phase: str, steps: int, label: str, install, chunk: int = 50) -> list[dict]:
    """The stop rule on the current code and on a baseline, the two runs advanced alternately
    by ``chunk`` steps (ABBA order, an even number of chunks) so that the machine's changing
    speed (up to 2× within minutes here) hits both alike. ``install(baseline)`` switches the
    code path (called before each run is built and before each of its chunks); ``label``
    names the baseline. Returns the two rows; ``identical`` says whether their positions
    agree bit for bit at the end."""
    sims = {}
    try:
        for name in ("current", "baseline"):
            install(name == "baseline")
            sims[name] = (
                Simulation(config(40, 0.71, "stop"))
                if phase == "free"
                else jammed_simulation("stop", JAMMED if phase == "jammed" else LATE)
            )
            for _ in range(20):
                sims[name].step()
        wall = dict.fromkeys(sims, 0.0)
        start = {name: mark(s) for name, s in sims.items()}
        chunks = max(2, 2 * round(steps / (2 * chunk)))
        order = ("current", "baseline")
        for k in range(chunks):
            for name in order if k % 2 == 0 else order[::-1]:
                install(name == "baseline")
                t0 = time.perf_counter()
                for _ in range(chunk):
                    sims[name].step()
                wall[name] += time.perf_counter() - t0
    finally:
        install(False)
    done = chunks * chunk
    identical = bool(
        np.array_equal(sims["current"].state.positions, sims["baseline"].state.positions)
    )
    rows = []
    for name, sim in sims.items():
        row = step_row(sim, done, wall[name], start[name])
        row.update(
            phase=phase,
            rule="stop",
            side=40,
            path="incremental",
            flow="current" if name == "current" else label,
            interleaved=True,
            identical=identical,
        )
        rows.append(row)
    return rows


def kernels_installer(kernels):
    """``install`` for :func:`interleaved`: the flow kernels module ``kernels`` as baseline
    (kernels added since, e.g. ``pore_graph``, are taken from the current module)."""
    current = porenet.flow._k
    for name, value in vars(current).items():
        if not name.startswith("__") and not hasattr(kernels, name):
            setattr(kernels, name, value)

    def install(baseline: bool) -> None:
        for user in KERNEL_USERS:
            user._k = kernels if baseline else current

    return install


def step_kernels_installer(commit: str):
    """``install`` for :func:`interleaved`: the flow kernels and the line-push kernel of
    ``commit`` as baseline."""
    flow_install = kernels_installer(load_baseline(commit, "porenet/_flow_kernels.py"))
    old_push = load_baseline(commit, "porenet/contacts/lines.py")._push_kernel
    current_push = porenet.contacts.lines._push_kernel
    for kernel in (old_push, current_push):  # compiled now: a free phase may push only later
        kernel(np.zeros(1), np.zeros(1), np.zeros(1, np.int64), 1.0, 10.0, 0.0, 1.0)

    def install(baseline: bool) -> None:
        flow_install(baseline)
        porenet.contacts.lines._push_kernel = old_push if baseline else current_push

    return install


def solver_installer(solver):
    """``install`` for :func:`interleaved`: the pressure solver class ``solver`` as baseline
    (a run keeps the solver it was built with)."""
    current = simulation.PressureSolver

    def install(baseline: bool) -> None:
        simulation.PressureSolver = solver if baseline else current

    return install


def profile(steps: int) -> list[dict]:
    """Free, jammed and late (φ = 0.80) phases, both rules; in the free and late phases also
    the stop rule with the pressure solver of commit ``BASELINE_FLOW`` (the refresh and
    ordering rules before the work-unit calibration) and, late, the full re-triangulation
    path, which is what every step of such a layer cost before the incremental path accepted
    edges longer than lx/4."""
    rows = []
    cases = [("free", r, "incremental", "current") for r in ("stop", "slide")]
    cases += [("free", "stop", "incremental", BASELINE_FLOW)]
    cases += [("jammed", r, "incremental", "current") for r in ("stop", "slide")]
    cases += [
        ("late", "stop", "incremental", "current"),
        ("late", "stop", "incremental", BASELINE_FLOW),
        ("late", "stop", "full", "current"),
        ("late", "slide", "incremental", "current"),
    ]
    solver = simulation.PressureSolver
    baseline = load_baseline(BASELINE_FLOW).PressureSolver
    for phase, rule, path, flow in cases:
        simulation.PressureSolver = solver if flow == "current" else baseline
        try:
            if phase == "free":
                sim = Simulation(config(40, 0.71, rule))
            else:
                sim = jammed_simulation(rule, JAMMED if phase == "jammed" else LATE, path)
            r = measure(sim, steps if phase == "free" else max(50, steps // 5))
        finally:
            simulation.PressureSolver = solver
        r.update(phase=phase, rule=rule, side=40, path=path, flow=flow)
        r["contact_step_alone_ms"] = contact_step_alone(sim, 500 if rule == "stop" else 20)
        rows.append(r)
        print(
            _line(f"40x40 {phase} {rule} {path}" + ("" if flow == "current" else f" {flow}"), r)
            + f"; contact step alone {r['contact_step_alone_ms']:.3f} ms; per step: "
            + ", ".join(f"{k} {v:.2f}" for k, v in r["solver"].items())
            + f", fallbacks {r['fallbacks_per_step']:.2f}",
            flush=True,
        )
    # interleaved A/B: the kernels of BASELINE_KERNELS (bit-identical results expected) and
    # the pressure solver of BASELINE_FLOW (same physics, other refresh/ordering choices)
    comparisons = [
        (f"kernels {BASELINE_KERNELS}", ("free", "jammed", "late"), kernels_installer(
            load_baseline(BASELINE_KERNELS, "porenet/_flow_kernels.py")
        )),
        (f"solver {BASELINE_FLOW}", ("free", "late"), solver_installer(baseline)),
        (f"kernels {BASELINE_STEP}", ("free", "jammed", "late"),
         step_kernels_installer(BASELINE_STEP)),
    ]  # fmt: skip
    for label, phases, install in comparisons:
        for phase in phases:
            pair = interleaved(
                phase, steps if phase == "free" else max(100, steps // 2), label, install
            )
            cur, base = pair
            for r, name in ((cur, "current"), (base, label)):
                print(_line(f"40x40 {phase} stop, interleaved, {name}", r))
            print(
                f"  {phase}: current / {label} = "
                f"{cur['steps_per_s'] / base['steps_per_s']:.3f} in steps/s; positions "
                f"identical: {cur['identical']}; per step current / baseline: "
                + ", ".join(
                    f"{k} {cur['solver'][k]:.2f}/{base['solver'][k]:.2f}" for k in cur["solver"]
                ),
                flush=True,
            )
            rows += pair
    return rows


@contextmanager
def kernel_timers():
    """Time the compiled kernels the porenet modules call: every numba dispatcher found as a
    module attribute is replaced by a wrapper that adds the time of its outermost calls to
    ``totals[name] = [seconds, calls]`` (yielded). The kernels must be compiled before (a kernel
    compiled while the wrappers are in place would see a Python function as its callee)."""
    from numba.core.registry import CPUDispatcher

    totals: dict[str, list] = {}
    inside = [False]

    def timed(name, kernel):
        def call(*args, **kwargs):
            if inside[0]:
                return kernel(*args, **kwargs)
            inside[0] = True
            t0 = time.perf_counter()
            try:
                return kernel(*args, **kwargs)
            finally:
                entry = totals.setdefault(name, [0.0, 0])
                entry[0] += time.perf_counter() - t0
                entry[1] += 1
                inside[0] = False

        return call

    originals = []
    wrappers: dict[int, object] = {}
    for mod_name, mod in list(sys.modules.items()):
        if mod is None or not (mod_name == "porenet" or mod_name.startswith("porenet.")):
            continue
        for attr, value in list(vars(mod).items()):
            if isinstance(value, CPUDispatcher):
                name = f"{value.py_func.__module__}.{value.py_func.__name__}"
                wrapper = wrappers.setdefault(id(value), timed(name, value))
                originals.append((mod, attr, value))
                setattr(mod, attr, wrapper)
    try:
        yield totals
    finally:
        for mod, attr, value in originals:
            setattr(mod, attr, value)


def kernel_share(steps: int) -> list[dict]:
    """How much of a 40×40 stop-rule step runs inside compiled kernels, per phase: the step
    timed plainly, then again with :func:`kernel_timers` (the wrappers' own cost, ≈ 1 µs per
    call, is inside the second timing)."""
    rows = []
    for phase in ("free", "jammed", "late"):
        if phase == "free":
            sim = Simulation(config(40, 0.71, "stop"))
        else:
            sim = jammed_simulation("stop", JAMMED if phase == "jammed" else LATE)
        n = steps if phase == "free" else max(100, steps // 2)
        plain = measure(sim, n)
        with kernel_timers() as totals:
            t0 = time.perf_counter()
            for _ in range(n):
                sim.step()
            wall = time.perf_counter() - t0
        inside = sum(v[0] for v in totals.values())
        top = sorted(totals.items(), key=lambda kv: -kv[1][0])
        row = {
            "phase": phase,
            "rule": "stop",
            "side": 40,
            "steps": n,
            "ms_per_step_plain": plain["ms_per_step"],
            "ms_per_step_timed": wall / n * 1e3,
            "kernels_ms_per_step": inside / n * 1e3,
            "outside_ms_per_step": (wall - inside) / n * 1e3,
            "kernel_share": inside / wall,
            "kernel_calls_per_step": sum(v[1] for v in totals.values()) / n,
            "kernels": {k: {"ms_per_step": v[0] / n * 1e3, "calls_per_step": v[1] / n}
                        for k, v in top},
        }  # fmt: skip
        rows.append(row)
        print(
            f"40x40 {phase:6s} stop: {row['ms_per_step_plain']:.3f} ms/step plain, "
            f"{row['ms_per_step_timed']:.3f} timed, of which {row['kernels_ms_per_step']:.3f} ms "
            f"in {row['kernel_calls_per_step']:.1f} kernel calls ({row['kernel_share']:.0%}) and "
            f"{row['outside_ms_per_step']:.3f} ms outside",
            flush=True,
        )
        for name, v in top[:8]:
            print(f"    {name:52s} {v[0] / n * 1e3:7.3f} ms  {v[1] / n:5.1f} calls")
    return rows


def sizes_table(sizes: list[int], steps: int, porosity: float) -> list[dict]:
    rows = []
    for n in sizes:
        k = max(10, min(steps, int(steps * (40 / n) ** 2 * 4)))
        paths = [("stop", "incremental"), ("slide", "incremental")]
        if n == sizes[0]:
            paths.append(("stop", "full"))
        for rule, path in paths:
            r = measure(Simulation(config(n, porosity, rule, path)), k)
            r.update(side=n, rule=rule, path=path, phase="free")
            rows.append(r)
            print(_line(f"{n}x{n} {rule} {path}", r), flush=True)
    base = next(r for r in rows if r["rule"] == "stop" and r["path"] == "incremental")
    print(
        f"\n{'grains':>8} {'stop st/s':>10} {'slide st/s':>10} {'µs/grain (stop)':>16} {'× of first':>10}"
    )
    for n in sizes:
        s = next(
            r for r in rows if r["side"] == n and r["rule"] == "stop" and r["path"] == "incremental"
        )
        sl = next(r for r in rows if r["side"] == n and r["rule"] == "slide")
        ratio = s["us_per_grain_step"] / base["us_per_grain_step"]
        print(
            f"{n * n:>8} {s['steps_per_s']:>10.1f} {sl['steps_per_s']:>10.1f} "
            f"{s['us_per_grain_step']:>16.3f} {ratio:>10.2f}"
        )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="40,100,200,400")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--porosity", type=float, default=0.71)
    ap.add_argument("--profile", action="store_true", help="40×40 split, free and jammed phase")
    ap.add_argument("--make-jammed", action="store_true", help="regenerate the jammed state")
    ap.add_argument("--quick", action="store_true", help="40 and 100 only, 50 steps")
    ap.add_argument(
        "--kernels", action="store_true", help="40×40: time inside compiled kernels vs outside"
    )
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.make_jammed:
        make_jammed()
        return
    if args.kernels:
        rows = kernel_share(args.steps or 300)
        out = args.out or HERE / "results" / "network_step_kernels.json"
        name = "network_step_kernels"
    elif args.profile:
        rows = profile(args.steps or 500)
        out = args.out or HERE / "results" / "network_step_profile.json"
        name = "network_step_profile"
    else:
        sizes = [40, 100] if args.quick else [int(s) for s in args.sizes.split(",")]
        rows = sizes_table(sizes, 50 if args.quick else (args.steps or 200), args.porosity)
        out = args.out or HERE / "results" / "network_step.json"
        name = "network_step"
    doc = {
        "benchmark": name,
        "rows": rows,
        "commit": git_commit(),
        "versions": versions(),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
        "load_average": os.getloadavg(),
        "argv": sys.argv,
        "date": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
