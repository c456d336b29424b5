"""Cost of the contact step (``resolve_contacts`` + ``remove_approach_velocity``) in real runs.

    # 1. record the contact calls of S steps of a run resumed from a checkpoint
    .venv/bin/python benchmarks/contacts.py capture CHECKPOINT_DIR --steps 50 --trace T.npz
    # 2. replay them (timing, admissibility, agreement with another implementation)
    .venv/bin/python benchmarks/contacts.py replay T.npz [--module /path/to/other_contacts.py] \
        [--petsc-cholesky] [--json benchmarks/results/contacts.json --label NAME]
    # or step a checkpoint and report ms per step of the dynamics part
    .venv/bin/python benchmarks/contacts.py step CHECKPOINT_DIR --steps 50 [--module OTHER.py]

CHECKPOINT_DIR is a run folder (``config.toml`` + ``checkpoint.npz``), e.g. from
``porenet run --grains 16 --porosity 0.71 --seed 1 --max-steps 1500 --set dynamics.dt=1.0``.
Replaying runs the calls in sequence with one ``NeighbourList`` (as in the simulation) and, with
``--module``, the same calls with another implementation of the module (e.g. an old version), and
reports the largest difference of the corrected displacements and velocities.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path

import numpy as np

import porenet.contacts as contacts
import porenet.simulation as simulation
from porenet.io import read_npz
from porenet.params import load_config


def _load(run_dir: str) -> simulation.Simulation:
    d = Path(run_dir)
    cfg = load_config(d / "config.toml")
    # the projection QPs this benchmark measures belong to the slide rule
    cfg = cfg.with_overrides(
        {"run.max_steps": 10**9, "run.checkpoint_every": 10**9, "dynamics.contact_rule": "slide"}
    )
    return simulation.Simulation.from_checkpoint(cfg, read_npz(d / "checkpoint.npz"))


def capture(run_dir: str, steps: int, trace: str) -> None:
    sim = _load(run_dir)
    calls: list[dict[str, np.ndarray]] = []
    # the slide rule (porenet.contacts._slide) looks the two projections up in porenet.contacts
    real_rc, real_rv = contacts.resolve_contacts, contacts.remove_approach_velocity

    def rc(positions, dx, diameter, lx, y_bounds, **kw):
        calls.append(
            {"positions": positions.copy(), "dx": np.array(dx), "y_bounds": np.array(y_bounds)}
        )
        return real_rc(positions, dx, diameter, lx, y_bounds, **kw)

    def rv(v, positions, pairs, normals, **kw):
        calls[-1].update(v=np.array(v), frame_velocity=np.asarray(kw["frame_velocity"]))
        return real_rv(v, positions, pairs, normals, **kw)

    contacts.resolve_contacts, contacts.remove_approach_velocity = rc, rv
    try:
        for _ in range(steps):
            sim.step()
    finally:
        contacts.resolve_contacts, contacts.remove_approach_velocity = real_rc, real_rv
    out = {"diameter": np.array(sim.diameter), "lx": np.array(sim.lx), "ly": np.array(sim.ly)}
    for k, c in enumerate(calls):
        for key, val in c.items():
            out[f"{k}_{key}"] = val
    np.savez_compressed(trace, n_calls=np.array(len(calls)), **out)
    print(f"{len(calls)} calls, {len(sim.state.positions)} grains -> {trace}")


def _replay(mod, tr: dict, repeat: int, warm: bool) -> tuple[float, float, list, int]:
    d, lx, ly = float(tr["diameter"]), float(tr["lx"]), float(tr["ly"])
    best_rc = best_rv = np.inf
    outs: list = []
    n_contacts = 0
    for _ in range(repeat):
        nl = mod.NeighbourList(d, lx, warm_start=True) if warm else mod.NeighbourList(d, lx)
        extra = {"neighbours": nl}  # the velocity projections share the run's solver routes
        t_rc = t_rv = 0.0
        outs = []
        n_contacts = 0
        for k in range(int(tr["n_calls"])):
            pos, dx = tr[f"{k}_positions"], tr[f"{k}_dx"]
            # the lines of that step (traces recorded before 2026-12-22: the box)
            yb = tuple(tr.get(f"{k}_y_bounds", (0.0, ly)))
            t0 = time.perf_counter()
            res = mod.resolve_contacts(pos, dx, d, lx, yb, neighbours=nl)
            t1 = time.perf_counter()
            v = mod.remove_approach_velocity(
                tr[f"{k}_v"],
                pos + res.dx,
                res.pairs,
                res.normals,
                diameter=d,
                lx=lx,
                y_bounds=yb,
                frame_velocity=tr[f"{k}_frame_velocity"],
                **extra,
                **({"guess": res.loaded} if getattr(res, "loaded", None) is not None else {}),
            )
            t2 = time.perf_counter()
            t_rc += t1 - t0
            t_rv += t2 - t1
            outs.append((res, v))
            n_contacts += len(res.pairs)
            end = pos + res.dx
            assert contacts.overlaps(end, d, lx) <= 1e-9 * d, k
            assert (
                end[:, 1].min() >= yb[0] + d / 2 - 1e-12 * d
                and end[:, 1].max() <= yb[1] - d / 2 + 1e-12 * d
            )
        best_rc, best_rv = min(best_rc, t_rc), min(best_rv, t_rv)
    return best_rc, best_rv, outs, n_contacts


def replay(
    trace: str,
    module: str | None,
    repeat: int,
    warm: bool,
    json_path: str | None = None,
    label: str | None = None,
    petsc_cholesky: bool = False,
) -> None:
    tr = dict(np.load(trace))
    n = int(tr["n_calls"])
    mods = [("current" + (" (warm start)" if warm else ""), contacts)]
    if module:
        other = _module(module)
        if petsc_cholesky:  # the interior point method's Cholesky before 2026-12-23
            sys.path.insert(0, str(Path(__file__).resolve().parent))
            from pattern_cholesky import PetscPatternCholesky

            other.PatternCholesky = PetscPatternCholesky
        mods.append((module, other))
    results = {}
    record: dict = {
        "trace": label or Path(trace).name,
        "calls": n,
        "grains": len(tr["0_positions"]),
        "repeat": repeat,
        "ms_per_step": {},
    }
    best: dict[str, tuple[float, float]] = {}
    for _ in range(repeat):  # the implementations interleaved: the machine's speed drifts
        for name, mod in mods:
            t_rc, t_rv, results[name], nc = _replay(mod, tr, 1, warm and mod is contacts)
            rc0, rv0 = best.get(name, (np.inf, np.inf))
            best[name] = (min(rc0, t_rc), min(rv0, t_rv))
    for name, mod in mods:
        t_rc, t_rv = best[name]
        record["contacts_per_step"] = nc / n
        record["ms_per_step"][name if mod is contacts else "other"] = {
            "resolve_contacts": t_rc / n * 1e3,
            "remove_approach_velocity": t_rv / n * 1e3,
            "total": (t_rc + t_rv) / n * 1e3,
        }
        print(
            f"{name}: {n} calls, {len(tr['0_positions'])} grains, {nc / n:.0f} contacts/step: "
            f"resolve_contacts {t_rc / n * 1e3:.2f} ms, remove_approach_velocity "
            f"{t_rv / n * 1e3:.2f} ms, total {(t_rc + t_rv) / n * 1e3:.2f} ms per step"
        )
    if module:
        d = float(tr["diameter"])
        a, b = results[mods[0][0]], results[module]
        ddx = max(float(np.abs(x[0].dx - y[0].dx).max()) for x, y in zip(a, b, strict=True))
        vs = max(float(np.abs(tr[f"{k}_v"]).max()) for k in range(n))
        dv = max(float(np.abs(x[1] - y[1]).max()) for x, y in zip(a, b, strict=True))
        print(f"max |dx_current - dx_other| = {ddx / d:.3g} d; max |v diff| = {dv / vs:.3g} max|v|")
        record["other_module"] = Path(module).name + (" (PETSc Cholesky)" if petsc_cholesky else "")
        record["speed_up"] = (
            record["ms_per_step"]["other"]["total"] / record["ms_per_step"][mods[0][0]]["total"]
        )
        record["max_dx_difference_over_d"] = ddx / d
        record["max_v_difference_over_max_v"] = dv / vs
    if json_path:
        _append_json(Path(json_path), record)


def _append_json(path: Path, record: dict) -> None:
    """Add ``record`` to the list in ``path`` (replacing an entry for the same trace)."""
    import json

    from porenet.io import write_json_atomic

    rows = json.loads(path.read_text()) if path.is_file() else []
    rows = [r for r in rows if r.get("trace") != record["trace"]] + [record]
    write_json_atomic(path, rows)


def _module(path: str):
    spec = importlib.util.spec_from_file_location("other_contacts", path)
    assert spec is not None and spec.loader is not None
    other = importlib.util.module_from_spec(spec)
    sys.modules["other_contacts"] = other
    spec.loader.exec_module(other)
    return other


def step(run_dir: str, steps: int, module: str | None) -> None:
    if module:  # the simulation with another implementation of porenet.contacts
        other = _module(module)
        # the slide rule looks these up in porenet.contacts; the simulation builds its list
        for name in ("NeighbourList", "resolve_contacts", "remove_approach_velocity"):
            setattr(contacts, name, getattr(other, name))
        simulation.NeighbourList = other.NeighbourList
    sim = _load(run_dir)
    for k in sim.timings:
        sim.timings[k] = 0.0
    t0 = time.perf_counter()
    contacts_seen = 0
    for _ in range(steps):
        contacts_seen += sim.step().contacts
    wall = time.perf_counter() - t0
    split = ", ".join(f"{k} {v / steps * 1e3:.2f}" for k, v in sim.timings.items())
    print(
        f"{len(sim.state.positions)} grains, {contacts_seen / steps:.0f} contacts/step: "
        f"{wall / steps * 1e3:.2f} ms per step ({split} ms)"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("capture")
    c.add_argument("run_dir")
    c.add_argument("--steps", type=int, default=50)
    c.add_argument("--trace", required=True)
    r = sub.add_parser("replay")
    r.add_argument("trace")
    r.add_argument("--module")
    r.add_argument("--repeat", type=int, default=3)
    r.add_argument("--warm", action="store_true", help="NeighbourList(warm_start=True)")
    r.add_argument(
        "--json", help="append the timings to this JSON list (e.g. results/contacts.json)"
    )
    r.add_argument("--label", help="name of the trace in the JSON (default: its file name)")
    r.add_argument(
        "--petsc-cholesky",
        action="store_true",
        help="the --module's interior point method uses PETSc's Cholesky (the code before "
        "2026-12-23, benchmarks/pattern_cholesky.py)",
    )
    s = sub.add_parser("step")
    s.add_argument("run_dir")
    s.add_argument("--steps", type=int, default=50)
    s.add_argument("--module")
    args = ap.parse_args()
    if args.cmd == "capture":
        capture(args.run_dir, args.steps, args.trace)
    elif args.cmd == "replay":
        replay(
            args.trace, args.module, args.repeat, args.warm, args.json, args.label,
            args.petsc_cholesky,
        )  # fmt: skip
    else:
        step(args.run_dir, args.steps, args.module)


if __name__ == "__main__":
    main()
