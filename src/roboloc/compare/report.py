"""The outputs of a campaign: tables (parquet / CSV / JSON) and figures, written atomically.

* ``runs.parquet`` -- one row per run (every axis, replicate, seeds, status, every metric).
* ``summary.csv`` / ``summary.json`` -- per configuration: mean, median and bootstrap CI;
  ``summary.md`` the same as a Markdown table (mean [CI]).
* ``comparisons.csv`` -- paired Wilcoxon tests with Holm-adjusted p-values.
* ``not_applicable.csv`` -- configuration, its axes and the reason.
* ``figures/bars_<metric>.png`` -- grouped bars (filters x sensor sets) with CIs per
  (scenario, dims, speed); ``figures/error_cdf.png`` -- pooled error CDFs per configuration;
  ``figures/rmse_over_pcrlb.png`` -- RMSE / PCRLB per configuration with CIs.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from roboloc.compare.campaign import AXES, Campaign, Configuration
from roboloc.compare.stats import paired_comparisons, summarize
from roboloc.io.atomic import atomic_write_text

__all__ = ["markdown_table", "not_applicable_frame", "write_figures", "write_outputs"]


def _atomic_file(path: Path, write: Any) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def not_applicable_frame(na: Sequence[tuple[Configuration, str]]) -> pd.DataFrame:
    """``configuration``, the axes and ``reason`` per not-applicable configuration."""
    rows = [{"configuration": c.label, **c.as_dict(), "reason": why} for c, why in na]
    return pd.DataFrame(rows, columns=["configuration", *AXES, "reason"])


def _fmt(v: float) -> str:
    return f"{v:.3g}" if math.isfinite(v) else "-"


def markdown_table(
    summary: pd.DataFrame, metrics: Sequence[str], medians: Sequence[str] = ("rmse_m",)
) -> str:
    """The summary as a Markdown table: one row per configuration, per metric
    ``mean [ci_lo, ci_hi]``, plus the median of the ``medians`` metrics (``summary.md``)."""
    head = ["configuration", "ok / runs"]
    for m in metrics:
        head.append(f"{m} mean [95 % CI]")
        if m in medians:
            head.append(f"{m} median")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for _, r in summary.iterrows():
        cells = [str(r["configuration"]), f"{int(r['n_ok'])} / {int(r['n_runs'])}"]
        for m in metrics:
            mean, lo, hi = (float(r[f"{m}_{k}"]) for k in ("mean", "ci_lo", "ci_hi"))
            ok = math.isfinite(lo)
            cells.append(f"{_fmt(mean)} [{_fmt(lo)}, {_fmt(hi)}]" if ok else _fmt(mean))
            if m in medians:
                cells.append(_fmt(float(r[f"{m}_median"])))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _json_clean(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _json_clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_json_clean(x) for x in v]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def write_outputs(
    campaign: Campaign,
    out: Path,
    runs: pd.DataFrame,
    na: Sequence[tuple[Configuration, str]],
    *,
    figures: bool = True,
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Write every output of a finished campaign into ``out``; returns (summary,
    comparisons)."""
    summary = summarize(
        runs,
        campaign.metrics,
        seed=campaign.seed,
        n_boot=campaign.n_boot,
        confidence=campaign.confidence,
        ci_method=campaign.ci_method,
    )
    comparisons = paired_comparisons(
        runs,
        campaign.compare,
        campaign.compare_axes,
        seed=campaign.seed,
        n_boot=campaign.n_boot,
        confidence=campaign.confidence,
        alpha=campaign.alpha,
        ci_method=campaign.ci_method,
    )
    _atomic_file(out / "runs.parquet", lambda p: runs.to_parquet(p, index=False))
    _atomic_file(out / "summary.csv", lambda p: summary.to_csv(p, index=False))
    _atomic_file(out / "comparisons.csv", lambda p: comparisons.to_csv(p, index=False))
    nadf = not_applicable_frame(na)
    _atomic_file(out / "not_applicable.csv", lambda p: nadf.to_csv(p, index=False))
    doc = {
        "schema": "roboloc.compare/1",
        "campaign": campaign.name,
        "confidence": campaign.confidence,
        "n_boot": campaign.n_boot,
        "ci_method": campaign.ci_method,
        "metrics": list(campaign.metrics),
        "n_runs": len(runs),
        "n_failed": int((runs["status"] != "ok").sum()),
        "configurations": _json_clean(summary.to_dict("records")),
        "not_applicable": _json_clean(nadf.to_dict("records")),
    }
    atomic_write_text(out / "summary.json", json.dumps(doc, indent=2, allow_nan=False) + "\n")
    atomic_write_text(out / "summary.md", markdown_table(summary, campaign.metrics))
    if figures:
        write_figures(out / "figures", runs, summary, campaign.metrics)
    return summary, comparisons


_METRIC_LABEL = {
    "rmse_m": "RMSE (m)",
    "cep95_m": "CEP95 (m)",
    "rmse_over_pcrlb": "RMSE / PCRLB",
    "nees_in_bounds_frac": "NEES in 95 % bounds (fraction)",
    "runtime_s": "filter runtime (s)",
}


def _panels(summary: pd.DataFrame) -> list[tuple[Any, pd.DataFrame]]:
    return list(summary.groupby(["scenario", "dims", "speed"], sort=True))


def write_figures(
    folder: Path, runs: pd.DataFrame, summary: pd.DataFrame, metrics: Sequence[str]
) -> list[Path]:
    """The campaign figures (PNG, matplotlib's Agg backend); returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    if len(summary) == 0:
        return written
    panels = _panels(summary)
    ncol = min(2, len(panels))
    nrow = math.ceil(len(panels) / ncol)
    sensors = sorted(summary["sensors"].unique())
    colors = plt.get_cmap("tab10")
    for m in dict.fromkeys([*metrics, "rmse_over_pcrlb"]):
        if f"{m}_mean" not in summary:
            continue
        name = "rmse_over_pcrlb.png" if m == "rmse_over_pcrlb" else f"bars_{m}.png"
        fig, axes = plt.subplots(nrow, ncol, figsize=(6.5 * ncol, 3.6 * nrow), squeeze=False)
        for ax, (key, g) in zip(axes.ravel(), panels, strict=False):
            filters = list(dict.fromkeys(g.sort_values("filter")["filter"]))
            here = [s for s in sensors if s in set(g["sensors"])]
            w = 0.8 / max(1, len(here))
            for j, s in enumerate(sensors):
                if s not in here:
                    continue
                k = here.index(s)
                gs = g[g["sensors"] == s].set_index("filter")
                xs, ys, lo, hi = [], [], [], []
                for i, f in enumerate(filters):
                    if f in gs.index:
                        r = gs.loc[f]
                        xs.append(i + (k - (len(here) - 1) / 2) * w)
                        ys.append(r[f"{m}_mean"])
                        lo.append(r[f"{m}_mean"] - r[f"{m}_ci_lo"])
                        hi.append(r[f"{m}_ci_hi"] - r[f"{m}_mean"])
                if xs:
                    err = np.nan_to_num(np.array([lo, hi], dtype=float), nan=0.0)
                    ax.bar(xs, ys, width=w, color=colors(j % 10), label=s, yerr=err, capsize=2)
            if m == "rmse_over_pcrlb":
                ax.axhline(1.0, color="k", lw=0.8, ls="--")
            if m == "nees_in_bounds_frac":
                ax.axhline(0.95, color="k", lw=0.8, ls="--")
            ax.set_xticks(range(len(filters)))
            ax.set_xticklabels(filters)
            ax.set_title(f"{key[0]}, {key[1]}-D, {key[2]:g} m/s", fontsize=9)
            ax.set_ylabel(_METRIC_LABEL.get(m, m))
            vals = np.asarray(g[f"{m}_mean"], dtype=float)
            vals = vals[np.isfinite(vals)]
            if (
                m in ("rmse_m", "cep95_m", "rmse_over_pcrlb", "runtime_s")
                and vals.size
                and np.all(vals > 0)
            ):
                ax.set_yscale("log")
        for ax in axes.ravel()[len(panels) :]:
            ax.axis("off")
        handles: dict[str, Any] = {}
        for ax in axes.ravel():
            for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
                handles.setdefault(lab, h)
        axes.ravel()[0].legend(
            list(handles.values()), list(handles), fontsize=7, title="sensors", title_fontsize=7
        )
        fig.suptitle(f"{_METRIC_LABEL.get(m, m)}: mean over seeds, 95 % bootstrap CI", fontsize=10)
        fig.tight_layout()
        p = folder / name
        _atomic_file(p, lambda t, fig=fig: fig.savefig(t, dpi=110, format="png"))
        plt.close(fig)
        written.append(p)
    # error CDFs: every run's 101 error quantiles pooled per configuration
    ok = runs[runs["status"] == "ok"]
    if len(ok):
        fig, axes = plt.subplots(nrow, ncol, figsize=(6.5 * ncol, 3.6 * nrow), squeeze=False)
        for ax, (key, _) in zip(axes.ravel(), panels, strict=False):
            sel = ok[(ok["scenario"] == key[0]) & (ok["dims"] == key[1]) & (ok["speed"] == key[2])]
            for i, (label, g) in enumerate(sel.groupby(["filter", "sensors"], sort=True)):
                q = np.sort(
                    np.concatenate([np.asarray(v, dtype=float) for v in g["error_quantiles"]])
                )
                if q.size == 0:
                    continue
                y = np.arange(1, q.size + 1) / q.size
                ax.plot(q, y, lw=1.0, color=colors(i % 10), ls="-" if i < 10 else "--",
                        label=f"{label[0]} {label[1]}")  # fmt: skip
            ax.set_xscale("log")
            ax.set_xlabel("position error (m)")
            ax.set_ylabel("CDF")
            ax.set_title(f"{key[0]}, {key[1]}-D, {key[2]:g} m/s", fontsize=9)
            ax.legend(fontsize=6)
        for ax in axes.ravel()[len(panels) :]:
            ax.axis("off")
        fig.suptitle("Error CDF per configuration (all seeds pooled)", fontsize=10)
        fig.tight_layout()
        p = folder / "error_cdf.png"
        _atomic_file(p, lambda t: fig.savefig(t, dpi=110, format="png"))
        plt.close(fig)
        written.append(p)
    return written
