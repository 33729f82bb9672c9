"""Run roboloc's performance benchmarks against the peer libraries and save bench.json.

Usage::

    python benchmarks/run.py [--smoke] [--out DIR] [--cases product,kf,pf,...]

``--cases product`` runs the product-path group (the same log through ``localize``, what
``roboloc run`` executes, and through the peers); ``--cases kernel`` the kernels alone.

A thin script over :func:`roboloc.bench.run_benchmarks`; the table goes to stdout.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from roboloc.bench import CASES, GROUPS, format_table, run_benchmarks


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="tiny sizes, runs in seconds")
    ap.add_argument("--out", type=Path, default=Path("bench-out"), help="output folder")
    ap.add_argument(
        "--cases",
        default=",".join(CASES),
        help=f"subset of {','.join(CASES)} or a group: {','.join(GROUPS)}",
    )
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    report = run_benchmarks(args.out, smoke=args.smoke, cases=args.cases.split(","))
    print(format_table(report))
    print(f"wrote {args.out / 'bench.json'}")
    return 0 if report["agreement_ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
