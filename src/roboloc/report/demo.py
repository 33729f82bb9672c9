"""The demo report page: every section's table, figure and conclusion, from the numbers.

:func:`demo_report_html` turns the demo's summary (the content of ``summary.json``) and its
figures (PNG bytes) into one self-contained HTML page. Each conclusion sentence is computed
from the summary values it cites (each cited number is a ``data-key`` span into the summary),
so a sentence changes when the numbers do: "the interval excludes 0" is only written when it
does.
"""

from __future__ import annotations

import html
from collections.abc import Mapping
from typing import Any

from roboloc.report.html import Cell, Page, lookup

__all__ = ["demo_report_html"]

_TECH = {
    "kf": "KF",
    "ekf": "EKF",
    "ukf": "UKF",
    "grid": "grid",
    "particle": "PF",
}


def _ci_word(ci: list[float | None], value: float = 0.0) -> str:
    lo, hi = ci
    if lo is None or hi is None:
        return "is undetermined for"
    return "excludes" if not (lo <= value <= hi) else "includes"


def _contains(ci: list[float | None], value: float) -> bool:
    lo, hi = ci
    return lo is not None and hi is not None and lo <= value <= hi


def _stats_rows(prefix: str, label: str) -> list[Cell]:
    return [
        Cell(label=label),
        Cell(f"{prefix}.n"),
        Cell(f"{prefix}.mean"),
        Cell(f"{prefix}.mean_ci"),
        Cell(f"{prefix}.std"),
        Cell(f"{prefix}.std_ci"),
        Cell(f"{prefix}.shapiro_p", 3),
        Cell(f"{prefix}.normal"),
        Cell(label=""),
    ]


_STATS_HEADER = [
    "sample",
    "n",
    "mean",
    "95 % CI of the mean",
    "std",
    "95 % CI of the std",
    "Shapiro-Wilk p",
    "normal?",
    "BIC family",
]


def _stats_table(p: Page, items: list[tuple[str, str]]) -> None:
    rows = []
    for prefix, label in items:
        r = _stats_rows(prefix, label)
        fam = lookup(p.summary, prefix).get("family_bic", "")
        r[-1] = Cell(label=fam)
        rows.append(r)
    p.table(_STATS_HEADER, rows)


def _normal_sentence(p: Page, key: str, what: str) -> str:
    st = lookup(p.summary, key)
    verdict = (
        "consistent with a normal distribution"
        if st["normal"]
        else "not normal (Shapiro-Wilk rejects at the 5 % level)"
    )
    return (
        f"The {what} has Shapiro-Wilk p = {p.num(key + '.shapiro_p', 3)}: {verdict}; "
        f"BIC selects the {html.escape(str(st.get('family_bic', 'normal')))} family."
    )


def _process(p: Page, figs: Mapping[str, bytes]) -> None:
    S = p.summary["process"]
    p.section("Process error (Section V-A, Fig. 3)", "process")
    p.plain(
        f"Straight runs at {len(S['speeds'])} speeds x {S['repetitions']} repetitions, errors "
        "against the laser reference."
    )
    items = [("process.x", "x (along-track), m")]
    if S.get("y") is not None:
        items.append(("process.y", "y (lateral), m"))
    _stats_table(p, items)
    p.figure(figs["fig3_process_x"], "Process error along x with the fitted densities.", "fig3")
    x = S["x"]
    word = _ci_word(x["mean_ci"])
    if word == "excludes":
        way = "overshoots" if (x["mean"] or 0.0) > 0 else "undershoots"
        bias = (
            f"its 95 % interval {p.num('process.x.mean_ci')} excludes 0, so the drive {way} "
            f"(by {p.num('process.x.mean_mm', 3, 'mm')} per run of "
            f"{p.num('process.mean_distance_m', 3, 'm')} on average) and the commanded distance "
            "must be corrected for it"
        )
    else:
        bias = f"its 95 % interval {p.num('process.x.mean_ci')} includes 0: no significant bias"
    p.text(
        f"The along-track error has mean {p.num('process.x.mean', 3, 'm')} and standard "
        f"deviation {p.num('process.x.std', 3, 'm')}; {bias}. "
        + _normal_sentence(p, "process.x", "along-track error")
    )
    p.figure(
        figs["process_vs_speed"],
        "Standard deviation of the x error per speed with chi-square intervals and the "
        "AIC-selected variance relation.",
        "process_speed",
    )
    p.text(
        f"The AIC selects the variance relation '{html.escape(S['relation_x'])}'; evaluated at "
        f"{p.num('process.v_ref', 3, 'm/s')} over {p.num('process.dt_ref', 3, 's')} it gives "
        f"the driving error sigma_r = {p.num('process.paper_sigma_r', 3, 'm')} per interval "
        f"(random-walk rate {p.num('process.random_walk_sigma_rate', 3, 'm/sqrt(s)')}), the "
        "process noise the filters use."
    )


def _imu(p: Page, figs: Mapping[str, bytes]) -> None:
    S = p.summary["imu"]
    p.section("IMU errors on the polar pattern (Section V-C, Fig. 5)", "imu")
    _stats_table(
        p, [("imu.accel_along", "accel: displacement error, m"), ("imu.gyro", "gyro: angle, rad")]
    )
    p.figure(figs["fig5_accel"], "Accelerometer displacement error with fitted densities.", "fig5a")
    p.figure(figs["fig5_gyro"], "Gyroscope angle error with fitted densities.", "fig5b")
    params = [
        ("accel white noise (m/s^2 per sample)", "accel_sigma"),
        ("accel bias x (m/s^2)", "accel_bias_x"),
        ("gyro white noise (rad/s per sample)", "gyro_sigma"),
        ("gyro bias z (rad/s)", "gyro_bias"),
    ]
    rows = [
        [
            Cell(label=lab),
            Cell(f"imu.{k}"),
            Cell(f"imu.{k}_ci"),
            Cell(f"imu.{k}_true"),
        ]
        for lab, k in params
    ]
    p.table(["IMU parameter", "estimate", "95 % CI", "simulated truth"], rows)
    hit = [lab for lab, k in params if _contains(S[f"{k}_ci"], S[f"{k}_true"])]
    miss = [lab for lab, k in params if not _contains(S[f"{k}_ci"], S[f"{k}_true"])]
    tail = (
        "every parameter's interval contains the simulated value, so the protocol recovers the IMU"
        if not miss
        else f"{len(hit)} of {len(params)} intervals contain the simulated value; not: "
        + html.escape("; ".join(miss))
    )
    acc = S["accel_along"]
    p.text(
        f"Over one 0.5 m ray the accelerometer's displacement error has mean "
        f"{p.num('imu.accel_along.mean', 3, 'm')} and standard deviation "
        f"{p.num('imu.accel_along.std', 3, 'm')} "
        f"({p.num('imu.accel_rel_error_percent', 3, '%')} of the distance); the gyro angle error "
        f"has standard deviation {p.num('imu.gyro.std', 3, 'rad')}. Converted to per-sample "
        f"parameters, {tail}."
    )
    del acc


def _uwb(p: Page, figs: Mapping[str, bytes]) -> None:
    S = p.summary["uwb"]
    p.section("UWB ranging (Section V-D, Fig. 6)", "uwb")
    p.plain(
        f"{S['grid'][0]} x {S['grid'][1]} grid points, {S['n_per_point']} ranges per point and "
        f"anchor ({S['n_ranges']} ranges)."
    )
    _stats_table(
        p,
        [
            ("uwb.pooled", "all ranges, m"),
            ("uwb.residual", "after per-anchor bias removal, m"),
        ],
    )
    p.figure(figs["fig6_uwb"], "Pooled UWB range error with the fitted densities.", "fig6")
    rows = [
        [
            Cell(label=a),
            Cell(f"uwb.per_anchor.{a}.bias"),
            Cell(f"uwb.per_anchor.{a}.bias_ci"),
            Cell(f"uwb.per_anchor.{a}.bias_true"),
            Cell(f"uwb.per_anchor.{a}.sigma"),
            Cell(f"uwb.per_anchor.{a}.n"),
            Cell(f"uwb.per_anchor.{a}.nlos_flagged"),
        ]
        for a in S["per_anchor"]
    ]
    p.table(
        [
            "anchor",
            "bias (m)",
            "95 % CI",
            "simulated bias (m)",
            "sigma (m)",
            "n (LOS)",
            "NLOS flagged",
        ],
        rows,
    )
    pooled = S["pooled"]
    cover = [a for a, d in S["per_anchor"].items() if _contains(d["bias_ci"], d["bias_true"])]
    p.text(
        f"The pooled error has mean {p.num('uwb.pooled.mean', 3, 'm')} (95 % CI "
        f"{p.num('uwb.pooled.mean_ci', 3)}, which {_ci_word(pooled['mean_ci'])} 0): "
        + (
            "the density is not centred at zero, as in the paper's Fig. 6"
            if _ci_word(pooled["mean_ci"]) == "excludes"
            else "no significant offset"
        )
        + f". Per anchor, {len(cover)} of {len(S['per_anchor'])} bias intervals contain the "
        f"simulated bias; after removing them the residual sigma is "
        f"{p.num('uwb.residual.std', 3, 'm')} (simulated {p.num('uwb.sigma_true', 3, 'm')}). "
        + _normal_sentence(p, "uwb.residual", "residual")
    )
    p.figure(figs["uwb_bias_map"], "Mean range error per grid point, with the anchors.", "uwbmap")


def _advisor(p: Page) -> None:
    S = p.summary["advisor"]
    p.section("Technique advisor (Sections II, IV, V)", "advisor")
    techs = list(S["uwb"]["scores"])
    rows = []
    for key in ("uwb", "imu"):
        rows.append(
            [Cell(label=S[key]["model"])]
            + [Cell(f"advisor.{key}.scores.{t}", 3) for t in techs]
            + [Cell(label=_TECH.get(S[key]["technique"], S[key]["technique"]))]
        )
    p.table(["set-up", *[_TECH.get(t, t) for t in techs], "recommended"], rows)
    p.plain("Scores: higher is better; n/a: not applicable (e.g. a linear KF on ranges).")
    for key in ("uwb", "imu"):
        a = S[key]
        sc = a["scores"]
        best = a["technique"]
        nxt = a["alternatives"][0] if a["alternatives"] else None
        margin = (
            f", ahead of the {_TECH.get(nxt, nxt)} ({p.num(f'advisor.{key}.scores.{nxt}', 3)})"
            if nxt is not None
            else ""
        )
        p.text(
            f"{html.escape(a['model'])}: the advisor recommends the {html.escape(a['name'])} "
            f"(score {p.num(f'advisor.{key}.scores.{best}', 3)}{margin}). "
            + html.escape(a["reasons"][1] if len(a["reasons"]) > 1 else a["reasons"][0])
        )
        del sc
        p.bullets(a["reasons"][2:] + [f"Action: {x}" for x in a["actions"]])


def _selfnav(p: Page, figs: Mapping[str, bytes]) -> None:
    S = p.summary["self_navigation"]
    p.section("Self-navigation at 1.0 and 0.5 m/s (Section VI, Fig. 7, 8)", "selfnav")
    p.plain(
        f"{S['n_seeds']} runs per speed; the EKF uses the calibrated IMU noise (accel, gyro "
        "sigma) and is reset at every QR decision point."
    )
    rows = []
    for i, d in enumerate(S["speeds"]):
        k = f"self_navigation.speeds.{i}"
        rows.append(
            [
                Cell(label=f"{d['speed']:g} m/s"),
                Cell(f"{k}.imu_only_time_s", 3),
                Cell(f"{k}.mean_error_mm", 3),
                Cell(f"{k}.ci_t_mm", 3),
                Cell(f"{k}.ci_boot_mm", 3),
                Cell(f"{k}.rms_mm", 3),
                Cell(f"{k}.nees_mean", 3),
                Cell(f"{k}.nees_points_in_bounds"),
                Cell(f"{k}.n_points"),
            ]
        )
    p.table(
        [
            "speed",
            "IMU-only time per segment (s)",
            "mean decision-point error (mm)",
            "95 % CI (t)",
            "95 % CI (bootstrap)",
            "RMS (mm)",
            "mean NEES",
            "points with NEES in bounds",
            "decision points",
        ],
        rows,
    )
    p.figure(
        figs["fig8_self_navigation"],
        "Planned vs estimated trajectory per speed (first seed): errors at the decision points "
        "and the 95 % predicted-covariance ellipses magnified; right: error over time with the "
        "filter's 3-sigma envelope.",
        "fig8",
    )
    fd, sd = S["speeds"][0], S["speeds"][1]
    fast, slow = f"{fd['speed']:g}", f"{sd['speed']:g}"
    sig = (S["welch_p"] or 1.0) < 0.05 and (S["perm_p"] or 1.0) < 0.05
    if sig:
        better = fast if fd["mean_error_mm"] < sd["mean_error_mm"] else slow
        verdict = f"the difference is significant and {better} m/s is better" + (
            ", as the paper observes (fast movements are better for estimation)"
            if better == fast
            else ", the opposite of the paper's observation for this IMU model"
        )
    else:
        verdict = "the difference is not significant: the paper's observation is not reproduced"
    k0, k1 = "self_navigation.speeds.0", "self_navigation.speeds.1"
    p.text(
        f"The mean decision-point error is {p.num(f'{k0}.mean_error_mm', 3, 'mm')} "
        f"at {fast} m/s and {p.num(f'{k1}.mean_error_mm', 3, 'mm')} at "
        f"{slow} m/s (difference {p.num('self_navigation.diff_mm', 3, 'mm')}, Welch p = "
        f"{p.num('self_navigation.welch_p', 2)}, permutation p = "
        f"{p.num('self_navigation.perm_p', 2)}): {verdict}. The slower run spends "
        f"{p.num(f'{k1}.imu_only_time_s', 3, 's')} per segment on the IMU "
        f"alone against {p.num(f'{k0}.imu_only_time_s', 3, 's')}."
    )
    p.figure(
        figs["selfnav_nees"],
        "Run-averaged NEES of the position just before each QR fix, with the 95 % bounds.",
        "selfnav_nees",
    )
    lo, hi = S["nees_bounds"]
    parts = []
    for i, d in enumerate(S["speeds"]):
        m = d["nees_mean"] or 0.0
        k = f"self_navigation.speeds.{i}"
        state = (
            "over-confident (errors larger than its covariance claims)"
            if m > hi
            else ("conservative (covariance larger than the errors)" if m < lo else "consistent")
        )
        parts.append(
            f"at {d['speed']:g} m/s {p.num(f'{k}.nees_points_in_bounds')} of "
            f"{p.num(f'{k}.n_points')} decision points lie inside "
            f"the bounds and the mean NEES {p.num(f'{k}.nees_mean', 3)} "
            f"says the filter is {state}"
        )
    p.text(
        f"Against the 95 % bounds {p.num('self_navigation.nees_bounds', 3)} of an average of "
        f"{S['n_seeds']} chi-square(2) values: " + "; ".join(parts) + "."
    )
    p.text(
        f"The mean along-track error at the arrivals is {p.num(f'{k0}.along_mean_mm', 3, 'mm')} "
        f"at {fast} m/s and {p.num(f'{k1}.along_mean_mm', 3, 'mm')} at {slow} m/s; the "
        f"simulated accelerometer bias b alone gives 0.5 b T^2 = "
        f"{p.num(f'{k0}.along_closed_form_mm', 3, 'mm')} and "
        f"{p.num(f'{k1}.along_closed_form_mm', 3, 'mm')} over the IMU-only time T. The filter "
        "has no bias state, so its covariance carries the white noise only, not this "
        "deterministic drift."
    )


def _table1(p: Page, figs: Mapping[str, bytes]) -> None:
    S = p.summary["table1"]
    p.section("Table I: where the error comes from", "table1")
    p.plain(
        f"The paper's scalar Kalman filter (eq. 18-27) with the calibrated driving error "
        f"sigma_r and the UWB residual sigma as e_m, {S['n_runs']} Monte Carlo runs."
    )
    rows = [
        [Cell(label="e_r"), Cell(label="driving set-up"), Cell("table1.Q"), Cell("table1.mse_r")],
        [
            Cell(label="e_m"),
            Cell(label="measurement set-up"),
            Cell("table1.R"),
            Cell("table1.mse_m"),
        ],
        [
            Cell(label="e_p(t)"),
            Cell(label="prediction (final step)"),
            Cell("table1.P_final"),
            Cell("table1.mse_p_final"),
        ],
        [
            Cell(label="e(t)"),
            Cell(label="overall estimate (final step)"),
            Cell("table1.C_final"),
            Cell("table1.mse_e_final"),
        ],
    ]
    p.table(["error", "source", "model variance (m^2)", "Monte Carlo mean square (m^2)"], rows)
    p.figure(figs["table1_scalar"], "P(t), C(t) of the recursion against the Monte Carlo.", "t1")
    ratios = [
        (S["mse_r"] / S["Q"]),
        (S["mse_m"] / S["R"]),
        (S["mse_p_final"] / S["P_final"]),
        (S["mse_e_final"] / S["C_final"]),
    ]
    worst = max(abs(r - 1.0) for r in ratios)
    p.text(
        f"Every Monte Carlo mean square is within {100 * worst:.1f} % of the variance the "
        f"recursion predicts, so P and C are the filter's true error variances. The fusion step "
        f"reduces the prediction error's mean square to {p.num('table1.reduction', 3)} of it "
        f"(predicted C/P = 1 - K = {p.num('table1.reduction_predicted', 3)}, K = "
        f"{p.num('table1.K_final', 3)}): e_r and e_m belong to the robot and its sensors, e_p and "
        "e are what the estimator makes of them."
    )


def _lab(p: Page, figs: Mapping[str, bytes]) -> None:
    S = p.summary["lab"]
    p.section("Techniques in the lab (one run each)", "lab")
    p.plain(
        f"{S['duration_s']:g} s of UWB ranging in the lab with the calibrated sigma and bias; "
        f"particle filters with {S['n_particles']} particles."
    )
    rows = []
    for name in S["techniques"]:
        k = f"lab.techniques.{name}"
        rows.append(
            [
                Cell(label=name),
                Cell(f"{k}.rmse_m", 3),
                Cell(f"{k}.nees_mean", 3),
                Cell(f"{k}.nees_in_bounds_frac", 3),
                Cell(f"{k}.ess_final", 3),
                Cell(f"{k}.runtime_s", 3),
            ]
        )
    p.table(
        [
            "technique",
            "RMSE (m)",
            "mean NEES",
            "NEES in 95 % interval",
            "final ESS",
            "run time (s)",
        ],
        rows,
    )
    tech = S["techniques"]
    ok = {n: d for n, d in tech.items() if not d["degenerate"] and d["rmse_m"] is not None}
    best = min(ok, key=lambda n: ok[n]["rmse_m"])
    rm = p.num(f"lab.techniques.{best}.rmse_m", 3, "m")
    sent = f"The lowest RMSE is the {html.escape(best)}'s ({rm})."
    for n, d in tech.items():
        if d["degenerate"]:
            sent += (
                f" {html.escape(n)} ends with an effective sample size of "
                f"{p.num(f'lab.techniques.{n}.ess_final', 3)} of {S['n_particles']} particles: "
                "without resampling the weights collapse onto one particle (eq. 49-51), its "
                "covariance shrinks to nearly zero, so its NEES "
                f"({p.num(f'lab.techniques.{n}.nees_mean', 3)}) measures that collapse, not "
                "a usable consistency; resampling (SIR) cures it."
            )
    p.text(sent)
    p.figure(
        figs["lab_nees"],
        "NEES over time of the non-degenerate techniques with the single-run 95 % interval.",
        "lab_nees",
    )
    p.figure(figs["lab_ess"], "Effective sample size: SIR against pure SIS.", "lab_ess")


def _run(p: Page, figs: Mapping[str, bytes]) -> None:
    S = p.summary["calibrated_run"]
    p.section("The calibrated noise file in roboloc run: NEES and NIS", "run")
    p.plain(
        f"A fresh {S['duration_s']:g} s lab log run through the library path of roboloc run "
        "(default EKF), once with the calibrated noise.toml and once with the defaults."
    )
    rows = [
        [
            Cell(label=lab),
            Cell(f"calibrated_run.{lab}.rmse_m", 3),
            Cell(f"calibrated_run.{lab}.nees_mean", 3),
            Cell(f"calibrated_run.{lab}.nees_in_bounds_frac", 3),
        ]
        for lab in ("calibrated", "uncalibrated")
    ]
    p.table(["noise model", "RMSE (m)", "mean NEES (2 dof)", "NEES in 95 % interval"], rows)
    c, u = S["calibrated"], S["uncalibrated"]
    ratio = u["rmse_m"] / c["rmse_m"] if c["rmse_m"] else float("nan")
    p.text(
        "With the calibrated noise the RMSE is "
        f"{p.num('calibrated_run.calibrated.rmse_m', 3, 'm')} "
        f"against {p.num('calibrated_run.uncalibrated.rmse_m', 3, 'm')} without it ("
        + (
            f"calibration lowers it by a factor {ratio:.2g}"
            if ratio > 1.05
            else ("calibration makes it worse" if ratio < 0.95 else "about the same")
        )
        + "); the calibrated filter's NEES lies inside its 95 % interval "
        f"{p.num('calibrated_run.calibrated.nees_in_bounds_frac', 3)} of the time (0.95 expected)."
    )
    nis = c["nis"]
    rows = [
        [
            Cell(label=k),
            Cell(f"calibrated_run.calibrated.nis.{k}.n"),
            Cell(f"calibrated_run.calibrated.nis.{k}.mean", 3),
            Cell(f"calibrated_run.calibrated.nis.{k}.bounds", 3),
            Cell(f"calibrated_run.calibrated.nis.{k}.in_bounds_frac", 3),
        ]
        for k in nis
    ]
    p.table(
        ["sensor", "updates", "mean NIS", "95 % bounds of the mean", "NIS in 95 % interval"], rows
    )
    inside = [k for k, d in nis.items() if d["mean_in_bounds"]]
    low = [
        k for k, d in nis.items() if not d["mean_in_bounds"] and (d["mean"] or 0) < d["bounds"][0]
    ]
    high = [
        k for k, d in nis.items() if not d["mean_in_bounds"] and (d["mean"] or 0) > d["bounds"][1]
    ]
    msg = f"{len(inside)} of {len(nis)} sensors have a mean NIS inside its 95 % bounds"
    if low:
        msg += (
            f"; below for {html.escape(', '.join(low))}: the innovations are smaller than "
            "predicted, the filter is conservative there (R or Q too large)"
        )
    if high:
        msg += (
            f"; above for {html.escape(', '.join(high))}: innovations larger than predicted "
            "(an unmodelled error, e.g. NLOS, or R too small)"
        )
    p.text(msg + ".")
    p.figure(figs["run_nis"], "NIS of each anchor against the chi-square(1) density.", "nis")
    p.figure(figs["run_nees"], "NEES over time, calibrated against default noise.", "run_nees")


def _comparison(p: Page, figs: Mapping[str, bytes]) -> None:
    S = p.summary["comparison"]
    p.section("Comparison campaign (Section VIII's future work)", "comparison")
    if S["status"] != "done":
        p.text(f"Not run: {html.escape(S['reason'])}.", cls="notrun")
        return
    ax = S["axes"]
    p.plain(
        f"roboloc.compare on the lab with the anchors at two heights ({S['scenario']}): filters "
        f"{', '.join(ax['filters'])} x sensor sets {', '.join(ax['sensors'])} x "
        f"{' / '.join(f'{d}-D' for d in ax['dims'])}, {S['n_seeds']} seeds each, logs cut to "
        f"{S['duration_s']:g} s, particle filters with {S['pf_particles']} particles; "
        f"{S['n_runs']} runs. Mean RMSE with its 95 % bootstrap interval over the seeds."
    )
    rows = []
    for i, r in enumerate(S["rows"]):
        k = f"comparison.rows.{i}"
        rows.append(
            [
                Cell(label=r["label"]),
                Cell(f"{k}.n"),
                Cell(f"{k}.rmse_mean", 3),
                Cell(f"{k}.rmse_ci", 3),
                Cell(f"{k}.rmse_median", 3),
                Cell(f"{k}.nees_in_bounds", 3),
                Cell(f"{k}.runtime_s", 3),
            ]
        )
    p.table(
        [
            "filter / sensors / dims",
            "seeds",
            "mean RMSE (m)",
            "95 % CI",
            "median RMSE (m)",
            "NEES in 95 % interval",
            "run time (s)",
        ],
        rows,
    )
    if "comparison" in figs:
        p.figure(figs["comparison"], "Mean RMSE per configuration with its 95 % CI.", "cmp")
    idx = {i: r for i, r in enumerate(S["rows"]) if r["rmse_mean"] is not None}
    parts = []
    for dims in sorted({r["dims"] for r in idx.values()}):
        ranked = [i for i, r in idx.items() if r["dims"] == dims]
        best = min(ranked, key=lambda i: idx[i]["rmse_mean"])
        b = idx[best]
        lo, hi = b["rmse_ci"]
        # configurations whose interval overlaps the best one's: not separable with these seeds
        tied = [
            idx[i]["label"]
            for i in ranked
            if i != best
            and idx[i]["rmse_ci"][0] is not None
            and hi is not None
            and idx[i]["rmse_ci"][0] <= hi
        ]
        tie = (
            f"; its interval overlaps those of {html.escape(', '.join(tied))}, so with "
            f"{S['n_seeds']} seeds they are not separated"
            if tied
            else "; no other interval overlaps it"
        )
        parts.append(
            f"in {dims}-D the lowest mean RMSE is {html.escape(b['label'])}'s "
            f"({p.num(f'comparison.rows.{best}.rmse_mean', 3, 'm')}, 95 % CI "
            f"{p.num(f'comparison.rows.{best}.rmse_ci', 3)}){tie}"
        )
        del lo
    if parts:
        p.text(
            parts[0][0].upper()
            + parts[0][1:]
            + ("; " + "; ".join(parts[1:]) if parts[1:] else "")
            + "."
        )
    adv = p.summary["advisor"]["uwb"]["technique"]
    name = {"particle": "pf"}.get(adv, adv)
    uwb2 = {i: r for i, r in idx.items() if r["sensors"] == "uwb_range" and r["dims"] == 2}
    if uwb2:
        best = min(uwb2, key=lambda i: uwb2[i]["rmse_mean"])
        mine = [i for i, r in uwb2.items() if r["filter"] == name]
        if mine:
            m = mine[0]
            verdict = (
                "the advisor's choice is also the campaign's best"
                if m == best
                else f"the campaign's best is the {html.escape(uwb2[best]['filter'])}"
            )
            p.text(
                f"The advisor recommended the {_TECH.get(adv, adv)} for UWB ranging; on UWB "
                f"ranges in 2-D it reaches {p.num(f'comparison.rows.{m}.rmse_mean', 3, 'm')} "
                f"against {p.num(f'comparison.rows.{best}.rmse_mean', 3, 'm')} for the best: "
                f"{verdict}."
            )
    p.text(
        f"Of {p.num('comparison.n_tests')} paired Wilcoxon tests on the RMSE, "
        f"{p.num('comparison.n_significant')} are significant after Holm's correction"
        + (
            f" (with {S['n_seeds']} seeds a paired test cannot reach p < 0.05; "
            "roboloc compare with more seeds can)"
            if S["n_seeds"] < 6
            else ""
        )
        + "."
    )
    if S.get("not_applicable"):
        p.heading("Not applicable")
        p.bullets(S["not_applicable"])


def demo_report_html(summary: Mapping[str, Any], figures: Mapping[str, bytes]) -> str:
    """The demo's report page (one self-contained HTML document).

    Parameters
    ----------
    summary : mapping
        The demo summary (what ``summary.json`` holds); every number on the page is read from it.
    figures : mapping of str to bytes
        PNG figures by name (embedded as data URIs).
    """
    p = Page("roboloc demo: the paper end to end", summary)
    mode = "quick (small Monte Carlo sizes)" if summary.get("quick") else "full"
    intro = (
        "<p>The workflow of <em>Examination of Indoor Localization Techniques and Their Model "
        "Parameters</em> (Dargie and Wen) on roboloc's simulated copy of the paper's lab "
        "(8.692 m x 5.866 m, four UWB anchors, an IMU, QR codes at the decision points): "
        "calibrate the model parameters, choose a technique, filter, evaluate, compare. "
        f"roboloc {html.escape(str(summary.get('roboloc_version', '')))}, seed "
        f"{p.num('seed')}, {mode} run. Every number on this page is in "
        "<code>summary.json</code> under the key its element carries.</p>"
    )
    _process(p, figures)
    _imu(p, figures)
    _uwb(p, figures)
    _advisor(p)
    _selfnav(p, figures)
    _table1(p, figures)
    _lab(p, figures)
    _run(p, figures)
    _comparison(p, figures)
    if "timings_s" in summary:
        p.section("Time per stage", "timings")
        p.table(
            ["stage", "wall time (s)", "CPU time of this process (s)"],
            [
                [Cell(label=k), Cell(f"timings_s.{k}", 3), Cell(f"cpu_s.{k}", 3)]
                for k in summary["timings_s"]
            ],
        )
    return p.render(intro)
