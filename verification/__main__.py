"""``python -m verification {report,cell,contact-rules}``: regenerate the documents in docs/ from stored data."""

from __future__ import annotations

import argparse
import sys

from porenet.errors import InputError


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m verification", description=__doc__)
    sub = ap.add_subparsers(dest="what", required=True)
    r = sub.add_parser("report", help="the reproducibility report (docs/report/<preset>/)")
    r.add_argument("--preset", default="quick", choices=("quick", "paper", "tiny"))
    r.add_argument("--jobs", type=int, default=2)
    r.add_argument("--runs-dir", help="where the runs go (default out/report/<preset>)")
    r.add_argument("--docs-dir", help="where the report goes (default docs/report/<preset>)")
    r.add_argument(
        "--existing-runs-only",
        action="store_true",
        help="start no run: analyse the finished runs (sensitivity cases not finished are "
        "listed as not computed)",
    )
    sub.add_parser("cell", help="the Stokes-cell verification document (docs/verification.md)")
    c = sub.add_parser("contact-rules", help="the contact-rule study (docs/contact_rules.md)")
    c.add_argument("--jobs", type=int, default=2)
    c.add_argument("--max-steps", type=int, default=20000)
    args = ap.parse_args(argv)
    try:
        if args.what == "report":
            from verification.report import build_report

            build_report(
                args.preset,
                jobs=args.jobs,
                runs_dir=args.runs_dir,
                docs_dir=args.docs_dir,
                existing_runs_only=args.existing_runs_only,
            )
        elif args.what == "contact-rules":
            from verification.contact_rules import build

            build(jobs=args.jobs, max_steps=args.max_steps)
        else:
            from verification.cell import build_cell_document

            build_cell_document()
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM: the runs stopped at a checkpoint
        print(
            f"{args.what}: interrupted; the runs stopped cleanly and the same command resumes "
            "them (finished runs are reused)",
            file=sys.stderr,
        )
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
