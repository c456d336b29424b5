"""``porenet`` command line: run, resume, show, network, export, animate.

Every user error prints ``error: <message>`` (naming the value and its allowed range) and exits
with status 2, without a traceback and without leaving a half-written output.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from porenet.errors import InputError, SolverError, report_error


def _config_from_args(args: argparse.Namespace):
    from porenet.params import SimulationConfig, load_config

    config = load_config(args.config) if getattr(args, "config", None) else SimulationConfig()
    overrides: dict[str, Any] = {}
    if getattr(args, "porosity", None) is not None:
        overrides["network.porosity"] = args.porosity
    if getattr(args, "grains", None) is not None:
        overrides["network.nx"] = args.grains
        overrides["network.ny"] = args.grains
    if getattr(args, "seed", None) is not None:
        overrides["network.seed"] = args.seed
    if getattr(args, "max_steps", None) is not None:
        overrides["run.max_steps"] = args.max_steps
    if getattr(args, "pressure_drop", None) is not None:
        overrides["flow.pressure_drop"] = args.pressure_drop
    if getattr(args, "backend", None) is not None:
        overrides["flow.backend"] = args.backend
    if getattr(args, "curve", None) is not None:
        overrides["curve"] = args.curve
    for item in getattr(args, "set", None) or []:
        key, eq, value = item.partition("=")
        if not eq:
            raise InputError(f"--set {item!r} must look like section.key=value")
        overrides[key.strip()] = _parse_value(value.strip())
    return config.with_overrides(overrides) if overrides else config


def _parse_value(text: str) -> Any:
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


def _emit(args: argparse.Namespace, summary: dict, lines: list[str]) -> None:
    if getattr(args, "json", False):
        json.dump(summary, sys.stdout, default=lambda o: o.item() if hasattr(o, "item") else str(o))
        sys.stdout.write("\n")
    else:
        print("\n".join(lines))


def _add_common(p: argparse.ArgumentParser, *, run: bool, porosity: bool = True) -> None:
    p.add_argument("--config", help="TOML configuration file (defaults: the paper's parameters)")
    if porosity:
        p.add_argument("--porosity", type=float, help="slab porosity φ of the initial lattice")
    p.add_argument("--grains", type=int, help="grains per side (N×N network)")
    p.add_argument("--seed", type=int, help="seed of the random network")
    p.add_argument("--pressure-drop", type=float, help="Δp between inlet and outlet lines (Pa)")
    p.add_argument("--backend", choices=("petsc", "scipy"), help="pressure solver backend")
    p.add_argument("--curve", help="permeability curve JSON (default: the shipped one)")
    p.add_argument(
        "--set",
        action="append",
        metavar="SECTION.KEY=VALUE",
        help="override any configuration value, e.g. --set dynamics.dt=0.01",
    )
    if run:
        p.add_argument("--max-steps", type=int, help="step cap")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def cmd_network(args: argparse.Namespace) -> int:
    from porenet.network import initial_network_summary
    from porenet.params import check_resources

    config = _config_from_args(args)
    check_resources(config.with_overrides({"run.max_steps": 0}))  # one flow solve, no steps
    summary = initial_network_summary(config)
    _emit(args, summary, [f"{k}: {v}" for k, v in summary.items()])
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from porenet.io import check_output_dir
    from porenet.runner import Progress, start_run

    check_output_dir(args.out)
    config = _config_from_args(args)
    summary = start_run(config, args.out, progress=None if args.quiet else Progress())
    _emit(args, summary, _summary_lines(summary, args.out))
    return 130 if summary["status"] == "interrupted" else 0


def cmd_resume(args: argparse.Namespace) -> int:
    from porenet.runner import Progress, resume_run

    summary = resume_run(
        args.dir,
        progress=None if args.quiet else Progress(),
        max_steps=args.max_steps,
        allow_changed_curve=args.allow_changed_curve,
    )
    _emit(args, summary, _summary_lines(summary, args.dir))
    return 130 if summary["status"] == "interrupted" else 0


def cmd_show(args: argparse.Namespace) -> int:
    from porenet.io import check_output_dir
    from porenet.network import render_run
    from porenet.runner import load_summary

    _require_run_folder(args.dir)
    summary = load_summary(args.dir)  # verifies every file of the folder
    check_output_dir(args.dir, what="run folder")  # configuration.png, network.vtp go there
    summary["png"] = str(render_run(args.dir))
    _emit(args, summary, _summary_lines(summary, args.dir) + [f"picture: {summary['png']}"])
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from porenet.io import check_output_file
    from porenet.network import export_run
    from porenet.runner import load_summary

    _require_run_folder(args.dir)
    load_summary(args.dir)  # a finished run whose files are all whole
    output = args.output if args.output else str(Path(args.dir) / "network_openpnm.npz")
    check_output_file(output, what="--output" if args.output else "export file")
    path = export_run(args.dir, args.output)
    summary = {"export": str(path)}
    _emit(args, summary, [f"wrote {path} (OpenPNM names)"])
    return 0


def cmd_animate(args: argparse.Namespace) -> int:
    from porenet.animation import DEFAULT_NAME, MAX_FPS, animate_run
    from porenet.errors import require_int, require_range
    from porenet.io import check_output_file

    _require_run_folder(args.dir)
    require_range("--fps", args.fps, 0.0, MAX_FPS, low_open=True)
    require_int("--every", args.every, 1, None)
    out = args.out if args.out is not None else str(Path(args.dir) / DEFAULT_NAME)
    what = "--out" if args.out is not None else "animation file"
    check_output_file(out, what=what)
    if Path(out).suffix.lower() != ".gif":
        raise InputError(f"{what} {out!r} must end in .gif (the animation is a GIF)")
    path, frames = animate_run(args.dir, out, fps=args.fps, every=args.every)
    summary = {"animation": str(path), "frames": frames}
    _emit(args, summary, [f"wrote {path} ({frames} frames)"])
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from porenet.io import check_output_dir
    from porenet.sweep import FINISHED, mpi_comm, parse_porosities, run_sweep, tasks_for

    check_output_dir(args.out)
    config = _config_from_args(args)
    tasks = tasks_for(
        args.out,
        parse_porosities(args.porosity_list),
        args.realizations,
        first_seed=args.first_seed,
    )
    results = run_sweep(config, tasks, jobs=args.jobs, out=args.out)
    comm = mpi_comm()
    if comm is not None and comm.Get_rank() != 0:
        return 0  # under mpirun only rank 0 reports
    summary = {
        "runs": len(results),
        "out": str(args.out),
        "finished": sum(r.get("status") in FINISHED for r in results),
    }
    _emit(
        args,
        summary,
        [f"sweep: {summary['finished']}/{summary['runs']} runs finished in {args.out}"],
    )
    return 0


def _require_run_folder(folder: str) -> None:
    from porenet.runner import CONFIG

    p = Path(folder)
    if not p.is_dir():
        raise InputError(f"run folder {folder!r} does not exist or is not a folder")
    if not (p / CONFIG).is_file():
        raise InputError(f"{folder!r} is not a run folder (no {CONFIG})")


def _summary_lines(summary: dict, out: str | Path) -> list[str]:
    return [
        f"run folder: {out}",
        f"status: {summary['status']} after {summary['steps']} steps (t = {summary['time']:.4g} s)"
        + (f" — {summary['stop_reason']}" if summary.get("stop_reason") else ""),
        f"porosity {summary['porosity']}, {summary['grains']} grains, seed {summary['seed']}",
        f"κ_macro = {summary['kappa_macro']:.6g} m²  (κ_macro/κ0 = {summary['kappa_over_kappa0']:.6g})",
        f"touching pairs: {summary['touching_pairs']}",
        _run_time_line(summary),
    ]


def _run_time_line(summary: dict) -> str:
    from porenet.runner import run_time_of

    took = run_time_of(summary)
    covered = "all sittings" if took.complete else f"the last {took.steps:.0f} steps"
    speed = summary.get("steps_per_s")
    sitting = f", this sitting {speed:.0f} steps/s" if speed else ""
    return f"run time: {took.seconds:.1f} s over {covered}{sitting}"


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``error: porenet run: ...``, exit 2), like every other
    user error of this command line."""

    def error(self, message: str):  # type: ignore[override]
        print(f"error: {self.prog}: {message} (see {self.prog} --help)", file=sys.stderr)
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="porenet", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("network", help="build the initial network and solve the flow once")
    _add_common(p, run=False)
    p.set_defaults(func=cmd_network)

    p = sub.add_parser("run", help="run one realization until steady (or the step cap)")
    _add_common(p, run=True)
    p.add_argument("--out", required=True, help="run folder (must not hold a run yet)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser(
        "sweep", help="porosities × realizations, in parallel processes or MPI ranks"
    )
    _add_common(p, run=True, porosity=False)
    p.add_argument(
        "--porosity",
        dest="porosity_list",
        default="0.57,0.71,0.80",
        help="porosities: 0.57,0.71,0.80 or start:stop:step",
    )
    p.add_argument("--realizations", type=int, default=5)
    p.add_argument("--first-seed", type=int, default=1)
    p.add_argument("--jobs", type=int, default=1, help="parallel processes (ignored under mpirun)")
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("resume", help="continue a run from its last checkpoint")
    p.add_argument("dir")
    p.add_argument("--max-steps", type=int, help="raise the step cap")
    p.add_argument(
        "--allow-changed-curve",
        action="store_true",
        help="continue although the permeability curve file changed (recorded in provenance.json)",
    )
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_resume)

    p = sub.add_parser("show", help="summary and PNG of a run folder")
    p.add_argument("dir")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_show)

    p = sub.add_parser("export", help="export a run's final network as NPZ with OpenPNM names")
    p.add_argument("dir")
    p.add_argument("--output", help="NPZ path (default DIR/network_openpnm.npz)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("animate", help="GIF of a run's snapshots (run.snapshot_every)")
    p.add_argument("dir")
    p.add_argument("--out", help="GIF path (default DIR/animation.gif)")
    p.add_argument("--fps", type=float, default=5.0, help="frames per second (default 5)")
    p.add_argument("--every", type=int, default=1, help="use every K-th snapshot (default 1)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_animate)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one command; return its exit status (0 done, 2 bad input or a damaged or busy
    folder, 3 a solver that did not converge, 130 interrupted). Never a traceback for a
    user's error: argparse errors, Ctrl-C during start-up and file-system errors (a full disk,
    a permission) are one line too."""
    try:
        parser = build_parser()
        try:
            args = parser.parse_args(argv)
        except SystemExit as exc:  # --help (0) or a one-line usage error (2)
            return exc.code if isinstance(exc.code, int) else 2
        try:
            return args.func(args)
        except (InputError, SolverError) as exc:
            return report_error(exc)
        except OSError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
