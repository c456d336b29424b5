"""Command line: ``stokes-cell solve`` (channel cell) and ``stokes-cell array`` (simple cubic).

User errors print ``error: <message>`` on stderr and exit with status 2 (no traceback, no
output file). Solver failures exit with status 1.
"""

from __future__ import annotations

import argparse
import json
import sys

from porenet.errors import InputError, SolverError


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
    s.add_argument("--gap", type=float, default=DEFAULT_GAP, help="relative gap eps (0, 0.2]")
    s.add_argument("--length-over-width", type=float, default=1.0, help="l_cell / w")
    s.add_argument("--d", type=float, default=30e-6, help="grain diameter, m")
    s.add_argument("--symmetry", action="store_true", help="solve the half cell x < w/2")
    s.add_argument("--no-sphere", action="store_true", help="empty channel (verification)")
    common(s)

    a = sub.add_parser("array", help="drag of the simple-cubic sphere array")
    a.add_argument("--solid-fraction", type=float, required=True, help="c in (0, pi/6)")
    a.add_argument("--L", type=float, default=1e-4, help="cube side, m")
    common(a)
    return p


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
        out = _run(args)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except SolverError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    from stokes_cell._dolfinx import MPI

    if MPI.COMM_WORLD.rank == 0:
        if args.json:
            print(json.dumps(out, default=float))
        else:
            _print_text(args.command, out)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
