"""``roboloc demo``: the paper's examples end to end, written to one output folder.

The folder (written atomically: complete or not at all) holds ``summary.json``, one CSV table
per study, PNG figures and a ``README.md`` index. The demo grows with the project; today it
follows the paper's workflow: the fusion study (eq. 6, 13-15) and the scalar Kalman filter
study (eq. 18-27 and the error split of Table I); the UWB calibration protocol of Section V-D
(5 x 5 grid, per-anchor bias estimated and removed, a noise-model file and the technique
advisor's recommendation); 2-D UWB localisation in the paper's lab with EKF, UKF, particle
filters (SIR and pure SIS) and the grid filter; and the self-navigation experiment of
Section VI (IMU between QR decision points at 1.0 and 0.5 m/s, Fig. 8).
"""

from __future__ import annotations

import csv
import json
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from roboloc import __version__
from roboloc.experiments.lab_uwb import LAB_ANCHORS, LAB_SIZE, LabUwbStudy, lab_uwb_study
from roboloc.experiments.paper import (
    FusionStudy,
    ScalarKalmanStudy,
    fusion_study,
    scalar_kalman_study,
)
from roboloc.experiments.self_navigation import plot_self_navigation
from roboloc.io.atomic import atomic_directory
from roboloc.rng import spawn

__all__ = ["run_demo"]

log = logging.getLogger(__name__)


def run_demo(
    out: str | os.PathLike[str], *, seed: int = 0, overwrite: bool = False, quick: bool = False
) -> dict[str, Any]:
    """Run every study and write the demo folder ``out``.

    Parameters
    ----------
    out : path
        Output folder (must not exist unless ``overwrite``).
    seed : int
        Master seed; each study gets an independent stream derived from it.
    quick : bool
        Smaller Monte Carlo sizes (used by the tests).

    Returns
    -------
    dict
        The flat summary also written to ``summary.json``.
    """
    import matplotlib

    matplotlib.use("Agg")
    from roboloc.calibrate.advisor import ModelDescription, advise
    from roboloc.calibrate.protocols import analyse_uwb, simulate_uwb_campaign
    from roboloc.experiments.self_navigation import self_navigation_study

    s_fusion, s_scalar, s_lab, s_cal = spawn(seed, 4)
    n_runs = 300 if quick else 2000
    fusion = fusion_study(n_draws=4000 if quick else 20000, seed=s_fusion)
    scalar = scalar_kalman_study(n_runs=n_runs, seed=s_scalar)
    campaign = simulate_uwb_campaign(n_per_point=40 if quick else 100, seed=s_cal)
    uwb_cal = analyse_uwb(campaign, n_boot=200 if quick else 1000, seed=s_cal)
    noise_model = uwb_cal.noise_model()
    advice = advise(noise_model, ModelDescription(linear=False, state_dim=4))
    lab = lab_uwb_study(
        duration=30.0 if quick else 60.0, n_particles=500 if quick else 2000, seed=s_lab
    )
    selfnav = self_navigation_study(
        n_seeds=30, seed=seed, n_boot=500 if quick else 2000, n_perm=2000 if quick else 10000
    )

    summary: dict[str, Any] = {"roboloc_version": __version__, "seed": seed}
    summary["fusion_var_ratio_n8"] = float(fusion.empirical[-1] / fusion.predicted[-1])
    ss = scalar.filt.steady_state()
    summary["scalar_K_final"] = float(scalar.K[-1])
    summary["scalar_K_steady"] = ss.K
    summary["scalar_C_final_m2"] = float(scalar.C[-1])
    summary["scalar_mse_e_final_m2"] = float(scalar.mse_e[-1])
    for a, st in uwb_cal.per_anchor.items():
        summary[f"uwb_bias_m[{a}]"] = float(st.mean)
    summary["uwb_residual_mean_m"] = float(uwb_cal.residual.mean)
    summary["advisor_technique"] = advice.technique
    for name, r in lab.runs.items():
        summary[f"lab_rmse_m[{name}]"] = r.rmse_m
        summary[f"lab_nees_mean[{name}]"] = r.nees_mean
    for v, m in zip(selfnav.speeds, selfnav.mean, strict=True):
        summary[f"selfnav_decision_error_m[{v:g} m/s]"] = float(m)
    summary["selfnav_welch_p"] = float(selfnav.comparisons[0].welch_p)

    with atomic_directory(out, overwrite=overwrite) as tmp:
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
        _write_fusion(tmp, fusion)
        _write_scalar(tmp, scalar)
        _write_calibration(tmp, uwb_cal, campaign, noise_model, advice)
        _write_lab(tmp, lab)
        plot_self_navigation(selfnav, tmp)
        (tmp / "README.md").write_text(_index(summary), encoding="utf-8")
    log.info("demo written to %s", out)
    return summary


def _csv(path: Path, header: list[str], cols: list[np.ndarray]) -> None:
    data = np.column_stack(cols)
    np.savetxt(path, data, delimiter=",", header=",".join(header), comments="", fmt="%.10g")


def _write_fusion(out: Path, s: FusionStudy) -> None:
    import matplotlib.pyplot as plt

    _csv(
        out / "fusion.csv",
        ["n", "predicted_var_m2", "empirical_var_m2"],
        [s.n, s.predicted, s.empirical],
    )
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot(s.n, s.predicted, "o-", label=r"$\sigma^2/n$ (eq. 14-15)")
    ax.plot(s.n, s.empirical, "x", label="Monte Carlo")
    ax.set_xlabel("number of independent sources n")
    ax.set_ylabel(r"variance of fused estimate (m$^2$)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "fusion.png", dpi=120)
    plt.close(fig)


def _write_scalar(out: Path, s: ScalarKalmanStudy) -> None:
    import matplotlib.pyplot as plt

    t = np.arange(s.K.size)
    _csv(
        out / "scalar_kalman.csv",
        ["t", "K", "P_m2", "C_m2", "mse_prediction_m2", "mse_estimate_m2"],
        [t, s.K, s.P, s.C, s.mse_p, s.mse_e],
    )
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.5))
    a1.plot(t, s.K, label="K(t), eq. 23")
    a1.set_xlabel("step t")
    a1.legend()
    a2.semilogy(t, s.P, "-", label="P(t), eq. 27")
    a2.semilogy(t, s.mse_p, "x", ms=3, label=r"E[$e_p^2$] (MC)")
    a2.semilogy(t, s.C, "-", label="C(t), eq. 24")
    a2.semilogy(t, s.mse_e, "+", ms=3, label=r"E[$e^2$] (MC)")
    a2.axhline(s.filt.Q, ls=":", c="k", lw=0.8)
    a2.axhline(s.filt.R, ls="--", c="k", lw=0.8)
    a2.set_xlabel("step t")
    a2.set_ylabel(r"m$^2$")
    a2.legend(fontsize=7)
    fig.suptitle(f"Scalar Kalman filter, {s.n_runs} Monte Carlo runs (Q dotted, R dashed)")
    fig.tight_layout()
    fig.savefig(out / "scalar_kalman.png", dpi=120)
    plt.close(fig)


def _write_calibration(out: Path, cal: Any, table: Any, noise_model: Any, advice: Any) -> None:
    from roboloc.calibrate.figures import save_calibration_figures

    noise_model.save(out / "noise.toml")
    with (out / "calibration_uwb.csv").open("w", encoding="utf-8", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["anchor_id", "bias_m", "bias_ci_low_m", "bias_ci_high_m", "sigma_m", "n"])
        for a, st in cal.per_anchor.items():
            ci = st.mean_ci_t
            w.writerow(
                [a, f"{st.mean:.6g}", f"{ci.low:.6g}", f"{ci.high:.6g}", f"{st.std:.6g}", st.n]
            )
    lines = [f"recommended technique: {advice.technique}", "", "reasons:"]
    lines += [f"- {r}" for r in advice.reasons]
    lines += ["", "actions:"] + [f"- {a}" for a in advice.actions]
    (out / "advice.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
    # histogram with fitted pdf, QQ plot, spatial bias / spread maps (uwb_*.png)
    save_calibration_figures("uwb", cal, table, out)


def _write_lab(out: Path, s: LabUwbStudy) -> None:
    import matplotlib.pyplot as plt

    rows = [
        (name, r.rmse_m, r.nees_mean, r.nees_in_bounds_frac, r.runtime_s)
        for name, r in s.runs.items()
    ]
    with (out / "lab_uwb.csv").open("w", encoding="utf-8", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["technique", "rmse_m", "nees_mean", "nees_in_bounds_frac", "runtime_s"])
        for row in rows:
            w.writerow([row[0], *(f"{v:.6g}" for v in row[1:])])
    fig, ax = plt.subplots(figsize=(7, 5))
    ax.plot(s.truth[:, 0], s.truth[:, 1], "k-", lw=2, label="truth")
    for name, r in s.runs.items():
        if "SIS" in name:
            continue
        ax.plot(r.position[:, 0], r.position[:, 1], lw=0.8, label=f"{name}: RMSE {r.rmse_m:.3f} m")
    ax.plot(LAB_ANCHORS[:, 0], LAB_ANCHORS[:, 1], "r^", ms=9, label="UWB anchors")
    ax.set_xlim(-0.2, LAB_SIZE[0] + 0.2)
    ax.set_ylim(-0.2, LAB_SIZE[1] + 0.2)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(fontsize=7, loc="upper right")
    ax.set_title("UWB ranging in the paper's lab (8.692 m x 5.866 m)")
    fig.tight_layout()
    fig.savefig(out / "lab_uwb.png", dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for name, r in s.runs.items():
        if r.ess is not None:
            ax.semilogy(r.t, r.ess, lw=0.8, label=name)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("effective sample size")
    ax.set_title("SIS degenerates without resampling (eq. 49-51)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "pf_ess.png", dpi=120)
    plt.close(fig)


def _index(summary: dict[str, Any]) -> str:
    lines = [
        "# roboloc demo",
        "",
        f"roboloc {summary['roboloc_version']}, seed {summary['seed']}.",
        "",
        "| file | what |",
        "|---|---|",
        "| `summary.json` | the headline numbers below |",
        "| `fusion.csv`, `fusion.png` | variance of n fused sources vs sigma^2/n (eq. 14-15) |",
        "| `scalar_kalman.csv`, `scalar_kalman.png` |"
        " K(t), P(t), C(t) vs Monte Carlo E[e_p^2], E[e^2] |",
        "| `lab_uwb.csv`, `lab_uwb.png` | EKF / UKF / PF / grid on UWB ranges in the paper's lab |",
        "| `pf_ess.png` | effective sample size: SIR vs pure SIS |",
        "| `noise.toml`, `calibration_uwb.csv`, `uwb_*.png` |"
        " UWB calibration (Section V-D): per-anchor bias, noise model |",
        "| `advice.txt` | the technique advisor's recommendation and its reasons |",
        "| `self_nav_trajectories.png`, `self_nav_error_vs_speed.png` |"
        " self-navigation (Section VI, Fig. 8) at 1.0 and 0.5 m/s |",
        "",
        "| result | value |",
        "|---|---|",
    ]
    for k, v in summary.items():
        lines.append(f"| {k} | {v:.4g} |" if isinstance(v, float) else f"| {k} | {v} |")
    return "\n".join(lines) + "\n"
