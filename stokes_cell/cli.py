"""Command line: ``stokes-cell solve`` (channel cell), ``array`` (simple cubic), and the studies
``sweep``, ``gap-study``, ``length-study`` (:mod:`stokes_cell.sweep`), ``darcy``, ``reynolds``
(:mod:`stokes_cell.navier_stokes`).

User errors print ``error: <message>`` on stderr and exit with status 2 (no traceback, no
output file). Solver failures exit with status 3.
"""

from __future__ import annotations

import argparse
import json
import sys

from porenet.errors import InputError, SolverError, report_error


def _parser() -> argparse.ArgumentParser:
    from stokes_cell.geometry import DEFAULT_GAP

    p = argparse.ArgumentParser(
        prog="stokes-cell",
        description="Taylor–Hood Stokes solver for the channel cell of Maionchi et al.",
    )
    sub = p.add_subparsers(dest="command", required=True)

    def common(sp):
        sp.add_argument(
            "--mesh-size",
            type=float,
            default=None,
            help="refinement parameter h (far-field size relative to d; for the array cell "
            "the sphere-surface size relative to a); default: the module default",
        )
        sp.add_argument("--degree", type=int, default=2, help="velocity degree (2: P2/P1)")
        sp.add_argument("--solver", choices=("iterative", "direct"), default="iterative")
        sp.add_argument("--rtol", type=float, default=1e-7, help="MINRES relative tolerance")
        sp.add_argument("--amg", choices=("auto", "gamg", "hypre"), default="auto")
        sp.add_argument("--mu", type=float, default=1e-3, help="viscosity, Pa s")
        sp.add_argument("--dp", type=float, default=1.0, help="pressure drop over the cell, Pa")
        sp.add_argument("--json", action="store_true", help="print one JSON object")
        sp.add_argument("--xdmf", default=None, help="write velocity/pressure (P1) to FILE")

    s = sub.add_parser("solve", help="permeability of the channel cell")
    s.add_argument("--w-over-d", type=float, required=True, help="cell width / d (> 1)")
    s.add_argument(
        "--gap",
        type=float,
        default=DEFAULT_GAP,
        help="relative gap eps in (0, 0.2]; κ is reported at this eps (the eps -> 0 limit "
        "is what `sweep` extrapolates; see docs/verification.md §3)",
    )
    s.add_argument("--length-over-width", type=float, default=1.0, help="l_cell / w")
    s.add_argument("--d", type=float, default=30e-6, help="grain diameter, m")
    s.add_argument("--symmetry", action="store_true", help="solve the half cell x < w/2")
    s.add_argument("--no-sphere", action="store_true", help="empty channel (verification)")
    common(s)

    a = sub.add_parser("array", help="drag of the simple-cubic sphere array")
    a.add_argument("--solid-fraction", type=float, required=True, help="c in (0, pi/6)")
    a.add_argument("--L", type=float, default=1e-4, help="cube side, m")
    common(a)

    from stokes_cell import sweep as sw

    def study(sp, gaps_default):
        sp.add_argument("--out", required=True, help="study folder (cache, points, results)")
        sp.add_argument("--h0", type=float, default=sw.DEFAULT_H0, help="coarsest h (rel. d)")
        sp.add_argument("--ratio", type=float, default=sw.DEFAULT_RATIO, help="mesh ratio r")
        sp.add_argument("--levels", type=int, default=sw.DEFAULT_LEVELS, help="meshes (>= 3)")
        sp.add_argument(
            "--gap",
            type=float,
            nargs="+",
            default=list(gaps_default),
            help="contact gaps eps (two: extrapolated to eps -> 0)",
        )
        sp.add_argument("--rtol", type=float, default=1e-8, help="MINRES relative tolerance")
        sp.add_argument("--solver", choices=("iterative", "direct"), default="iterative")
        sp.add_argument("--amg", choices=("auto", "gamg", "hypre"), default="auto")
        sp.add_argument(
            "--h0-width-scaling",
            type=float,
            default=sw.DEFAULT_H0_WIDTH_SCALING,
            help="below this w/d, h0 is scaled by (w/d)/value (0: off)",
        )
        sp.add_argument(
            "--target-error",
            type=float,
            default=None,
            help="adaptive: add mesh levels at a point until rel_error <= this",
        )
        sp.add_argument("--max-levels", type=int, default=4, help="adaptive: at most this many")
        sp.add_argument("--full-cell", action="store_true", help="no symmetry reduction")
        sp.add_argument("--verbose", action="store_true", help="one line per solve")

    def eps_source(sp):
        sp.add_argument(
            "--gap-study",
            default=None,
            help="gap_study.json giving the eps order (default: OUT/gap_study.json)",
        )
        sp.add_argument(
            "--eps-order", type=float, default=None, help="eps order instead of the gap study's"
        )

    sw_ = sub.add_parser("sweep", help="kappa(w/d) with mesh and gap error bars (resumable)")
    sw_.add_argument("--w-over-d", default="1.02:3.0", help="LO:HI (geometric in w/d - 1)")
    sw_.add_argument("--points", type=int, default=sw.DEFAULT_SWEEP_POINTS)
    sw_.add_argument("--length-over-width", type=float, default=1.0, help="l_cell / w")
    sw_.add_argument("--curve", default=None, help="write the curve file (porenet schema) here")
    study(sw_, sw.DEFAULT_SWEEP_GAPS)
    eps_source(sw_)

    g = sub.add_parser("gap-study", help="kappa(eps) and its order as eps -> 0")
    g.add_argument("--w-over-d", type=float, nargs="+", default=list(sw.GAP_STUDY_W))
    g.add_argument("--sweep-gap", type=float, nargs=2, default=list(sw.DEFAULT_SWEEP_GAPS))
    study(g, sw.GAP_STUDY_GAPS)

    ls = sub.add_parser("length-study", help="kappa for several l_cell/w")
    ls.add_argument("--w-over-d", type=float, nargs="+", default=list(sw.LENGTH_STUDY_W))
    ls.add_argument("--length-over-width", type=float, nargs="+", default=list(sw.LENGTH_STUDY_L))
    study(ls, sw.DEFAULT_SWEEP_GAPS)
    eps_source(ls)

    def single_cell(p, mesh_size: float) -> None:
        p.add_argument("--w-over-d", type=float, default=1.5)
        p.add_argument("--gap", type=float, default=DEFAULT_GAP)
        p.add_argument("--mesh-size", type=float, default=mesh_size)
        p.add_argument("--out", default=None, help="write the result JSON here")

    dc = sub.add_parser("darcy", help="U against dp at fixed w/d (the paper's Darcy check)")
    single_cell(dc, 0.25)
    dc.add_argument("--dp", type=float, nargs="+", default=list(sw.DARCY_DPS))

    rn = sub.add_parser("reynolds", help="Navier-Stokes kappa_apparent(Re) (Newton)")
    single_cell(rn, 0.3)
    rn.add_argument("--re", type=float, nargs="+", default=list(sw.DEFAULT_RE))

    sl = sub.add_parser("slices", help="|u|/U in x-z planes (the paper's Fig. 4)")
    sl.add_argument("--w-over-d", type=float, default=1.05)
    sl.add_argument("--gap", type=float, default=0.01)
    sl.add_argument("--mesh-size", type=float, default=0.12)
    sl.add_argument("--heights", type=float, nargs="+", default=[0.25, 0.5, 0.75])
    sl.add_argument("--n", type=int, default=81, help="grid points per direction")
    sl.add_argument("--out", default=None, help="write the result JSON here")
    return p


def _study_config(args):
    from stokes_cell.sweep import StudyConfig

    return StudyConfig(
        h0=args.h0,
        ratio=args.ratio,
        levels=args.levels,
        symmetry=not args.full_cell,
        solver=args.solver,
        rtol=args.rtol,
        amg=args.amg,
        h0_width_scaling=args.h0_width_scaling or None,
        target_error=args.target_error,
        max_levels=args.max_levels,
    ).validate()


def _eps_model(args, gaps):
    from pathlib import Path

    from stokes_cell.sweep import EpsModel, load_eps_model

    if len(gaps) < 2:
        return None
    if args.eps_order is not None:
        return EpsModel(order=args.eps_order, source="command line").validate()
    path = Path(args.gap_study) if args.gap_study else Path(args.out) / "gap_study.json"
    return load_eps_model(path).validate()


def _run_study(args) -> dict:
    from stokes_cell import sweep as sw

    cfg = _study_config(args)
    if args.command == "sweep":
        lo, hi = sw.parse_range(args.w_over_d)
        ws = [lo] if lo == hi else sw.sweep_points(lo, hi, args.points)
        eps = _eps_model(args, args.gap)
        recs = sw.run_sweep(
            args.out, ws, args.gap, cfg, eps, args.length_over_width, verbose=args.verbose
        )
        out = {"points": len(recs), "max_rel_error": max(r["rel_error"] for r in recs)}
        if args.curve:
            from porenet.curve import write_curve

            gap_doc = None
            if eps is not None and eps.source == "gap_study":
                gp = args.gap_study or str(sw.Path(args.out) / "gap_study.json")
                gap_doc = sw.read_json(sw.Path(gp))
            doc = sw.curve_document(recs, gap_doc=gap_doc, length_over_width=args.length_over_width)
            if sw._rank0():
                write_curve(args.curve, doc)
            out.update(curve=args.curve, kappa0_over_d2=doc["kappa0_over_d2"])
        return out
    if args.command == "gap-study":
        doc = sw.gap_study(
            args.out, cfg, args.w_over_d, args.gap, args.sweep_gap, verbose=args.verbose
        )
        return {"eps_model": doc["eps_model"], "file": str(sw.Path(args.out) / "gap_study.json")}
    eps = _eps_model(args, args.gap)
    doc = sw.length_study(
        args.out,
        cfg,
        eps,
        args.w_over_d,
        args.length_over_width,
        args.gap,
        verbose=args.verbose,
    )
    return {"rows": doc["rows"]}


def _run_ns(args) -> dict:
    from stokes_cell import navier_stokes as ns
    from stokes_cell.geometry import CellParams, MeshParams

    cell = CellParams(w_over_d=args.w_over_d, gap=args.gap, symmetry=True).validate()
    mesh = MeshParams(h=args.mesh_size).validate()
    if args.command == "darcy":
        out = ns.darcy_study(cell, args.dp, mesh)
    elif args.command == "slices":
        out = ns.velocity_slices(cell, mesh, args.heights, args.n)
    else:
        out = ns.reynolds_study(cell, args.re, mesh)
    if args.out:
        from pathlib import Path

        from stokes_cell.sweep import _rank0, atomic_write_json

        if _rank0():
            atomic_write_json(Path(args.out), out)
    if args.command == "slices":  # the grids are large: print the summary only
        return {k: v for k, v in out.items() if k not in ("planes", "x_over_d", "z_over_d")}
    return out


def _run(args) -> dict:
    from stokes_cell import __version__
    from stokes_cell._dolfinx import DOLFINX_VERSION, MPI
    from stokes_cell.geometry import ArrayParams, CellParams, MeshParams
    from stokes_cell.permeability import hasimoto_K, solve_array, solve_cell
    from stokes_cell.solvers import SolverParams

    mesh = MeshParams(h=args.mesh_size, degree=args.degree).validate()
    solver = SolverParams(method=args.solver, rtol=args.rtol, amg=args.amg).validate()
    meta = {
        "stokes_cell": __version__,
        "dolfinx": ".".join(map(str, DOLFINX_VERSION)),
        "ranks": MPI.COMM_WORLD.size,
    }
    if args.command == "solve":
        cell = CellParams(
            w_over_d=args.w_over_d,
            gap=args.gap,
            length_over_width=args.length_over_width,
            d=args.d,
            mu=args.mu,
            dp=args.dp,
            symmetry=args.symmetry,
            sphere=not args.no_sphere,
        ).validate()
        r = solve_cell(cell, mesh, solver, xdmf=args.xdmf)
        out = r.to_dict()
    else:
        arr = ArrayParams(solid_fraction=args.solid_fraction, L=args.L, mu=args.mu, dp=args.dp)
        arr.validate()
        r = solve_array(arr, mesh, solver, xdmf=args.xdmf)
        out = r.to_dict()
        out["K_hasimoto"] = hasimoto_K(arr.solid_fraction)
    out.update(meta)
    return out


def _print_text(cmd: str, out: dict) -> None:
    t = out["timings"]
    times = ", ".join(f"{k} {v:.2f} s" for k, v in t.items())
    if cmd == "solve":
        print(f"kappa       = {out['kappa']:.6e} m^2")
        print(f"kappa/d^2   = {out['kappa_over_d2']:.6e}")
        print(f"U           = {out['U']:.6e} m/s (superficial)")
        print(f"Q_in, Q_out = {out['Q_in']:.6e}, {out['Q_out']:.6e} m^3/s")
        print(f"mass defect = {out['mass_defect']:.2e}")
    else:
        print(
            f"K           = {out['K']:.6f} (F / (6 pi mu a U)); surface drag: "
            f"{out['K_surface']:.6f}; Hasimoto series: {out['K_hasimoto']:.6f}"
        )
        print(f"kappa       = {out['kappa']:.6e} m^2 (kappa/a^2 = {out['kappa_over_a2']:.6e})")
        print(f"U           = {out['U']:.6e} m/s (superficial)")
    print(f"dofs        = {out['dofs']} (h = {out['h']:g}, ranks = {out['ranks']})")
    print(f"iterations  = {out['iterations']}")
    print(f"times       : {times}")


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``stokes-cell`` console script. Returns the exit status."""
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        if args.command in ("sweep", "gap-study", "length-study"):
            out = _run_study(args)
        elif args.command in ("darcy", "reynolds", "slices"):
            out = _run_ns(args)
        else:
            out = _run(args)
    except (InputError, SolverError) as exc:
        return report_error(exc)
    from stokes_cell._dolfinx import MPI

    if MPI.COMM_WORLD.rank == 0:
        if args.command not in ("solve", "array"):
            print(json.dumps(out, default=float, indent=1))
        elif args.json:
            print(json.dumps(out, default=float))
        else:
            _print_text(args.command, out)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
