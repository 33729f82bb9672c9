"""Ship the results of a finished default campaign into the docs, for the claims tests.

    python benchmarks/campaign_tables.py CAMPAIGN_DIR [--docs docs/comparison]

Reads ``CAMPAIGN_DIR/runs.parquet`` and ``summary.csv`` (written by ``roboloc compare
examples/paper_campaign.toml --out CAMPAIGN_DIR``) and writes

* ``paper_campaign_runs.csv``: one row per run, the columns the docs and the tests use, floats
  with shortest round-trip digits (so a re-run of one run can be compared exactly);
* ``paper_campaign_summary.csv``: the campaign's summary as written;
* the campaign's figures (``figures/*.png``) as ``paper_campaign_<name>.png``;
* on standard output, the Markdown results table of docs/comparison.md (one row per
  configuration: runs, RMSE mean [95 % CI], median, RMSE / PCRLB, NEES in bounds, median runtime).

``tests/test_comparison_claims.py`` checks the docs table and the README's figures against
these files and re-runs a few of the campaign's runs to check they still give the shipped rows.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import pandas as pd

RUN_COLUMNS = [
    "run_id",
    "configuration",
    "scenario",
    "filter",
    "sensors",
    "dims",
    "speed",
    "replicate",
    "sim_seed",
    "run_seed",
    "status",
    "reason",
    "backend",
    "rmse_m",
    "cep95_m",
    "pcrlb_rmse_m",
    "rmse_over_pcrlb",
    "nees_in_bounds_frac",
    "runtime_s",
]

SHORT = {"paper_lab": "lab", "paper_lab_two_heights": "two-heights"}


def g3(v: float) -> str:
    """Three significant digits, as the docs table prints them."""
    return f"{v:.3g}"


def table(summary: pd.DataFrame) -> str:
    head = (
        "| configuration | ok / runs | RMSE m, mean [95 % CI] | median | RMSE / PCRLB | "
        "NEES in bounds | runtime s, median |\n|---|---|---|---|---|---|---|\n"
    )
    rows = []
    for _, r in summary.iterrows():
        label = str(r["configuration"])
        scen, rest = label.split("/", 1)
        rows.append(
            f"| {SHORT.get(scen, scen)}/{rest} | {int(r['n_ok'])} / {int(r['n_runs'])} | "
            f"{g3(r['rmse_m_mean'])} [{g3(r['rmse_m_ci_lo'])}, {g3(r['rmse_m_ci_hi'])}] | "
            f"{g3(r['rmse_m_median'])} | {g3(r['rmse_over_pcrlb_mean'])} | "
            f"{g3(r['nees_in_bounds_frac_mean'])} | {g3(r['runtime_s_median'])} |"
        )
    return head + "\n".join(rows) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("campaign_dir", type=Path)
    ap.add_argument("--docs", type=Path, default=Path("docs/comparison"))
    a = ap.parse_args(argv)
    runs = pd.read_parquet(a.campaign_dir / "runs.parquet")
    summary = pd.read_csv(a.campaign_dir / "summary.csv")
    a.docs.mkdir(parents=True, exist_ok=True)
    out = runs[RUN_COLUMNS].sort_values(["configuration", "replicate"])
    out.to_csv(a.docs / "paper_campaign_runs.csv", index=False, float_format=None)
    shutil.copyfile(a.campaign_dir / "summary.csv", a.docs / "paper_campaign_summary.csv")
    for png in sorted((a.campaign_dir / "figures").glob("*.png")):
        shutil.copyfile(png, a.docs / f"paper_campaign_{png.name}")
    sys.stdout.write(table(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
