"""``roboloc evaluate``: an estimate folder against the truth of a log.

The estimate folder (``roboloc run``) stores the resolved model of the run as data (motion,
sensor models with their noise families, prior; ``model.json``) and the measurements it
processed (``stream.npz``), so the evaluation rebuilds the very model and measurement schedule
of the run from the folder alone -- without the config, the noise file or any filter. The
posterior Cramer-Rao bound comes from the log's true generative model (``truth_model.json``,
written by the simulator; :mod:`roboloc.eval.truth`), never from the estimator's settings, and
``details["bound"]`` says which bound it is; a recorded log has no true model, so its bound is
left out with the reason.

Beside that, :func:`compare` scores any estimate against any reference -- TUM files, CSV files
(``t, x, y[, z]``), roboloc estimates and logs (:mod:`roboloc.eval.trajectory`) -- with
evo's nearest-timestamp association (``--t-offset``, ``--t-max-diff``), the ATE, the RPE
(:mod:`roboloc.eval.rpe`) and, where the estimate has covariances, the NEES; its headline
(:meth:`Comparison.headline`) is the table ``roboloc evaluate`` prints.
"""

from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from roboloc.errors import ConfigError, DataError
from roboloc.eval.association import ALIGN_KINDS, match_nearest
from roboloc.eval.consistency import chi2_bounds
from roboloc.eval.metrics import Evaluation, evaluate
from roboloc.eval.rpe import Delta, RelativePoseError, parse_delta, relative_pose_error
from roboloc.eval.trajectory import Trajectory, quat_from_yaw, read_trajectory, write_tum
from roboloc.eval.truth import given_prior, pcrlb_for_estimate
from roboloc.io import read_log
from roboloc.io.atomic import atomic_directory, atomic_write_text
from roboloc.io.estimate import read_estimate
from roboloc.io.log import read_meta
from roboloc.io.modelspec import StoredModel, model_from_dict

__all__ = [
    "Comparison",
    "HeadlineRow",
    "compare",
    "evaluate_estimate",
    "evaluate_from_cli",
    "run_evaluate",
]

log = logging.getLogger(__name__)


def _release_arrow_memory() -> None:
    """Return pyarrow's freed buffers (the log's string columns) to the OS."""
    try:
        import pyarrow as pa

        pa.default_memory_pool().release_unused()
    except (ImportError, AttributeError):  # pragma: no cover - older pyarrow
        pass


def _truth_states(
    truth: Any,
    est_t: np.ndarray,
    est_mean: np.ndarray,
    names: tuple[str, ...],
    *,
    clip: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """True states at the truth times: x, y, z, yaw from the truth table, every other state
    (velocities, biases) from the estimate interpolated to those times (the PCRLB's
    linearisation point; documented approximation). ``clip`` keeps only the truth rows inside
    the estimate's time span."""
    tt = np.asarray(truth["t"], dtype=np.float64)
    lo, hi = (max(tt[0], est_t[0]), min(tt[-1], est_t[-1])) if clip else (tt[0], tt[-1])
    keep = (tt >= lo) & (tt <= hi)
    tt = tt[keep]
    states = np.empty((tt.size, len(names)))
    for j, name in enumerate(names):
        if name in truth.columns and name in ("x", "y", "z", "yaw"):
            states[:, j] = np.asarray(truth[name], dtype=np.float64)[keep]
        elif name == "yaw":
            states[:, j] = np.interp(tt, est_t, np.unwrap(est_mean[:, j]))
        else:
            states[:, j] = np.interp(tt, est_t, est_mean[:, j])
    return tt, states


def evaluate_estimate(
    est_dir: str | os.PathLike[str],
    log_dir: str | os.PathLike[str],
    *,
    align: str = "none",
    bound: bool = True,
    t_offset: float = 0.0,
    t_max_diff: float | None = None,
    estimate: Any = None,
    error_split: bool = True,
    window: tuple[float, float] | None = None,
) -> Evaluation:
    """Evaluate the estimate folder ``est_dir`` against the truth in the log ``log_dir``.

    Parameters
    ----------
    align : {"none", "translation", "se", "sim"}
        Alignment for the ATE.
    bound : bool
        Compute the PCRLB (``pcrlb_rmse_m``, ``rmse_over_pcrlb``).
    t_offset : float
        Seconds added to the estimate's times for the association with the truth (the bound
        and the error split stay on the estimate's own clock).
    t_max_diff : float, optional
        Associate each estimate epoch with the nearest truth sample within this many seconds
        (evo's rule, :func:`~roboloc.eval.association.match_nearest`); default: the truth is
        interpolated to the estimate's epochs.
    estimate : Estimate, optional
        ``est_dir`` already read (:func:`~roboloc.io.estimate.read_estimate`), to read it once
        (or an in-memory ``Estimate`` never written; ``est_dir`` then only names it in errors).
    error_split : bool
        Compute the Table I split when the log has ``truth_clean.csv`` (the costliest part).
    window : (float, float), optional
        Score only [t0, t1] (s, the truth's clock): the truth outside it is dropped before
        the association, so the accuracy, NEES, bound and RPE are over the epochs inside it,
        and the NIS over the updates inside it (:func:`scoring_window`). The error split stays
        over the whole run.

    Raises
    ------
    DataError
        The log has no truth, or the truth does not overlap the estimate in time (or the
        window); the estimate folder lacks the stored model / stream the bound and the error
        split need.
    """
    est = read_estimate(Path(est_dir)) if estimate is None else estimate
    lg = read_log(Path(log_dir))
    point_note = None
    if estimate is None:
        est, point_note = at_truth_point(est, lg.meta)
        est = _position_moments_only(est)
    truth = lg.truth
    if truth is None or len(truth) == 0:
        raise DataError(f"{log_dir}: the log has no truth.csv rows; nothing to evaluate against")
    cols = [c for c in ("x", "y", "z") if c in truth.columns]
    pos_cols = list(est.position_columns)
    d = min(len(pos_cols), len(cols))
    pos_cols = pos_cols[:d]
    tt = np.asarray(truth["t"], dtype=np.float64)
    tpos = np.asarray(truth[cols[:d]], dtype=np.float64)
    tyaw = np.asarray(truth["yaw"], dtype=np.float64) if "yaw" in truth.columns else None
    if window is not None:
        keep = scoring_window(tt, window, f"{log_dir}: truth")
        tt, tpos = tt[keep], tpos[keep]
        tyaw = None if tyaw is None else tyaw[keep]
    # The bound comes from the log's true generative model (truth_model.json, written by the
    # simulator), never from the estimator's configuration; a recorded log has none, so its
    # bound is left out with the reason.
    pcrlb = None
    bound_label = "not computed (--no-bound)"
    clean = lg.tables.get("truth_clean")
    has_clean = error_split and clean is not None and len(clean) > 0
    del lg, truth  # the measurement tables (10^6 rows) are not needed past this point
    _release_arrow_memory()
    # The stored model is rebuilt once (model.json) and shared by the bound's check and the
    # error split (rebuilding it twice cost a second model and a schedule cache miss).
    stored = _stored(est, est_dir) if (bound or has_clean) else None
    if bound:
        assert est.stream is not None  # checked by _stored
        pcrlb, bound_label = pcrlb_for_estimate(
            Path(log_dir),
            est.stream,
            est.t,
            len(est.state_names),
            list(pos_cols),
            given=given_prior(est.config, est.resolved, est.state_names),
        )
        if pcrlb is not None and d != len(est.position_columns):
            pcrlb, bound_label = (
                None,
                (
                    f"no bound: the truth has {d} position coordinates, the estimate "
                    f"{len(est.position_columns)}"
                ),
            )
    angle = () if est.yaw_column is None else (est.yaw_column,)
    t_truth, method, max_dt = tt - float(t_offset), "interpolate", None
    if t_max_diff is not None:
        ie, ir = _unique_pairs(*match_nearest(est.t + float(t_offset), tt, float(t_max_diff)))
        t_truth, tpos, method, max_dt = est.t[ie], tpos[ir], "nearest", 0.0
        tyaw = None if tyaw is None else tyaw[ir]
    result = est.result
    if window is not None:
        result = replace(result, traces=_traces_in(result.traces, window, float(t_offset)))
    ev = evaluate(
        result,
        t_truth,
        tpos,
        truth_yaw=tyaw if est.yaw_column is not None else None,
        pos_idx=np.asarray(pos_cols),
        angle_indices=angle,
        align=align,
        method=method,
        max_dt=max_dt,
        pcrlb=pcrlb,
    )
    ev.details["bound"] = bound_label
    if point_note is not None:
        ev.details["truth_point"] = point_note
    if window is not None:
        ev.details["window_s"] = [float(window[0]), float(window[1])]
    del pcrlb  # (T, n, n); the evaluation keeps what it needs from it, the split does not use it
    if has_clean:
        assert stored is not None
        ev.details["error_split"] = _table_one(est, clean, pos_cols, stored)
    return ev


def at_truth_point(est: Any, meta: Mapping[str, Any]) -> tuple[Any, str | None]:
    """``est`` with its position moved to the log's truth point, and a note saying so.

    A 3-D inertial run estimates the body origin p and its attitude phi; its antenna, which
    the ranges and TDOA measure, sits at the lever arm l (``motion_details.lever_arm``) and
    is q = p + R(phi) l. A log whose truth is that antenna (``meta.toml: truth_point =
    "antenna"``, the UTIL flight) is compared with q and its covariance J P J^T
    (:func:`~roboloc.models.inertial3d.antenna_moments`; the position block of ``mean`` and
    ``cov``, and of the result's, replaced). Any other estimate or log: ``est`` unchanged
    and None.
    """
    details = dict(est.resolved.get("motion_details", {}) or {})
    lever = details.get("lever_arm")
    names = list(est.state_names)
    if (
        meta.get("truth_point") != "antenna"
        or lever is None
        or not np.any(np.asarray(lever, dtype=np.float64))
        or names[6:9] != ["phix", "phiy", "phiz"]
        or list(est.position_columns) != [0, 1, 2]
    ):
        return est, None
    from roboloc.models.inertial3d import antenna_moments

    es = bool(details.get("error_state", False))
    q, Pq = antenna_moments(est.mean, est.cov, lever, error_state=es)
    mean = np.array(est.mean, dtype=np.float64)
    cov = np.array(est.cov, dtype=np.float64)
    mean[:, 0:3] = q
    cov[:, 0:3, 0:3] = Pq
    res = replace(est.result, mean=mean, cov=cov)
    note = (
        "position: the antenna q = p + R(phi) l, l = "
        f"({', '.join(f'{float(v):g}' for v in lever)}) m in the body frame (the log's truth "
        "point; the run's state is the body origin)"
    )
    return replace(est, mean=mean, cov=cov, result=res), note


def parse_window(text: str) -> tuple[float, float]:
    """``"T0:T1"`` (s) -> (T0, T1); a one-line ConfigError naming ``--window`` otherwise."""
    parts = str(text).replace(",", ":").split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        t0, t1 = float(parts[0]), float(parts[1])
    except ValueError:
        raise ConfigError(
            f"--window: expected T0:T1 in seconds (e.g. 6.4:60), got {text!r}"
        ) from None
    if not (math.isfinite(t0) and math.isfinite(t1) and t0 < t1):
        raise ConfigError(f"--window: expected finite T0 < T1, got {text!r}")
    return t0, t1


def scoring_window(
    t: NDArray[np.float64], window: tuple[float, float], what: str
) -> NDArray[np.bool_]:
    """The rows of the times ``t`` inside ``window`` = (t0, t1), both ends included; a
    DataError naming ``what`` when none is."""
    t0, t1 = float(window[0]), float(window[1])
    keep = (t >= t0) & (t <= t1)
    if not np.any(keep):
        span = f"{float(t[0]):.6g} .. {float(t[-1]):.6g} s" if t.size else "no rows"
        raise DataError(f"{what}: no row inside --window {t0:g}:{t1:g} s (it spans {span})")
    return keep


def _traces_in(traces: Any, window: tuple[float, float], t_offset: float) -> dict[str, Any]:
    """Each sensor's updates whose time (plus ``t_offset``, the truth's clock) lies in
    ``window``; a sensor with none is left out."""
    out = {}
    for name, tr in dict(traces or {}).items():
        tt = np.asarray(tr.t, dtype=np.float64) + t_offset
        k = (tt >= window[0]) & (tt <= window[1])
        if not np.any(k):
            continue
        out[name] = tr.select(k)
    return out


def _position_moments_only(est: Any) -> Any:
    """``est`` with its filtered and predicted covariances cut to the position block.

    Evaluation reads no other block of them (the NEES and the error split are on the
    position), and the full (T, n, n) stacks of a long run with bias states are most of the
    memory evaluation holds (2 x 128 MB for 250,000 epochs and 8 states). Done only when the
    position is the leading ``d`` states (as :func:`~roboloc.pipeline.localize` lays it
    out), where indexing the cut stacks with the position columns selects what the full
    stacks would: the metrics are unchanged, bit for bit.
    """
    pos = [int(i) for i in est.position_columns]
    res = est.result
    cov, cov_p = np.asarray(res.cov), np.asarray(res.cov_pred)
    if pos != list(range(len(pos))) or cov.ndim != 3 or cov.shape[1] <= len(pos):
        return est
    d = len(pos)
    small = np.ascontiguousarray(cov[:, :d, :d])
    small_p = np.ascontiguousarray(cov_p[:, :d, :d]) if cov_p.shape[0] else cov_p
    res = replace(res, cov=small, cov_pred=small_p)
    return replace(est, cov=small, result=res)


def _unique_pairs(
    ie: NDArray[np.int64], ir: NDArray[np.int64]
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Keep the first pair of each estimate row (a sparse reference may pair twice)."""
    first = np.concatenate([[True], np.diff(ie) > 0]) if ie.size else np.zeros(0, dtype=bool)
    return ie[first], ir[first]


def _stored(est: Any, est_dir: Any) -> StoredModel:
    """The run's model rebuilt from the folder's ``model.json`` (never from the config)."""
    if est.model is None or est.stream is None:
        raise DataError(
            f"{est_dir}: the estimate folder has no model.json / stream.npz (written by an "
            "older roboloc run); re-run roboloc run, or evaluate with --no-bound"
        )
    return model_from_dict(est.model, where=f"{est_dir}/model.json")


def _table_one(est: Any, clean: Any, pos_cols: list[int], stored: StoredModel) -> dict[str, Any]:
    """The error split of Table I on the position (simulated logs hold the noise-free truth):
    e_r per step, e_m per sensor, e_p and e per epoch, and the variance reduction achieved
    by the fusion (E[e^2] / E[e_p^2]) next to the filter's own prediction (C / P)."""
    from roboloc.eval.errorsplit import error_split_from_run

    t_c, states = _truth_states(clean, est.t, est.mean, est.state_names, clip=False)
    if t_c[0] > est.t[0] or t_c[-1] < est.t[-1]:
        return {"skipped": "truth_clean does not cover every epoch of the run"}
    split = error_split_from_run(
        est.result,
        stored.model,
        est.stream,
        t_c,
        states,
        state_slice=np.asarray(pos_cols),
        t0=stored.t0,
        u0=stored.u0,
    )
    st = split.statistics()

    def one(e: Any) -> dict[str, Any] | None:
        if e is None:
            return None
        return {"n": e.n, "mean": e.mean, "var": e.var, "mean_square": e.mean_square}

    return {
        "convention": split.convention,
        "components": [est.state_names[i] for i in pos_cols],
        "e_r": one(st.e_r),
        "e_m": {k: one(v) for k, v in st.e_m.items()},
        "e_p": one(st.e_p),
        "e": one(st.e),
        "variance_reduction": st.reduction,
        "predicted_variance_reduction": st.predicted_reduction,
    }


#: Default ``--t-max-diff`` for a plain reference (TUM / CSV), s: evo's default.
DEFAULT_T_MAX_DIFF = 0.01

#: A NEES / NIS row is out of bounds when fewer epochs than this lie inside the per-epoch 95 %
#: chi-square interval (the project's consistency target, docs/accuracy.md).
IN_BOUNDS_TARGET = 0.85

_KIND_WORDS = {
    "tum": "a TUM file",
    "csv": "a CSV file",
    "estimate": "a roboloc estimate",
    "log": "a roboloc log",
}


@dataclass(frozen=True, eq=False)
class _PlainResult:
    """What :func:`~roboloc.eval.metrics.evaluate` reads of a run, for a plain trajectory."""

    t: np.ndarray
    mean: np.ndarray
    cov: None = None
    traces: dict[str, Any] = field(default_factory=dict)
    filter_name: str = ""
    runtime_s: float = float("nan")


@dataclass(frozen=True)
class HeadlineRow:
    """One row of the table ``roboloc evaluate`` prints.

    ``out`` is True when the value is outside its bound (what the summary lists).
    """

    metric: str
    value: str
    bound: str = ""
    status: str = ""
    out: bool = False


@dataclass(frozen=True, eq=False)
class Comparison:
    """An estimate scored against a reference.

    Attributes
    ----------
    evaluation : Evaluation
        Accuracy, ATE, NEES / NIS, bound (``evaluation.details`` says what was left out).
    estimate, reference : Trajectory
        The associated trajectories: the same times (the reference's clock, i.e. the
        estimate's times plus ``t_offset``), positions in the compared dimension, headings on
        both or on neither. What ``--export-tum`` writes and the figures draw.
    rpe : RelativePoseError or None
    notes : tuple of str
        One line per thing left out, with the reason.
    """

    evaluation: Evaluation
    estimate: Trajectory
    reference: Trajectory
    rpe: RelativePoseError | None
    notes: tuple[str, ...] = ()

    def to_json_dict(self) -> dict[str, Any]:
        """``metrics.json``: the evaluation's stable keys and details, the headline table."""
        d = self.evaluation.to_json_dict()
        d["headline"] = [row.__dict__ for row in self.headline()]
        d["notes"] = list(self.notes)
        return d

    def headline(self) -> list[HeadlineRow]:
        """The headline metrics with their bound and whether they are inside it."""
        ev = self.evaluation
        m, det = ev.metrics, ev.details
        rows = [HeadlineRow("RMSE", f"{m['rmse_m']:.4g} m", *self._bound_cells())]
        rows.append(HeadlineRow(f"ATE (align {det['align']})", f"{m['ate_m']:.4g} m"))
        if self.rpe is not None:
            dl = f"delta {self.rpe.delta}"
            rows.append(HeadlineRow(f"RPE translation ({dl})", f"{m['rpe_trans_m']:.4g} m"))
            if self.rpe.rot_deg is not None:
                rows.append(HeadlineRow(f"RPE rotation ({dl})", f"{m['rpe_rot_deg']:.4g} deg"))
        nd = det.get("nees", {})
        if "skipped" not in nd and np.isfinite(nd.get("mean", float("nan"))):
            frac, dof = float(nd["in_bounds_frac"]), int(nd["dof"])
            out = frac < IN_BOUNDS_TARGET
            why = (" (overconfident)" if nd["mean"] > dof else " (underconfident)") if out else ""
            rows.append(
                HeadlineRow(
                    f"NEES ({nd['kind']}, dof {dof})",
                    f"{nd['mean']:.3g}",
                    f"[{nd['lower']:.3g}, {nd['upper']:.3g}] per epoch (95 %)",
                    f"{100 * frac:.1f} % of epochs inside{why}",
                    out,
                )
            )
        if int(nd.get("n_degenerate", 0)):
            t0 = np.asarray(nd["degenerate_t"], dtype=float)
            rows.append(
                HeadlineRow(
                    "degenerate covariance",
                    f"{nd['n_degenerate']} of {nd['n_steps']} epochs",
                    "0",
                    f"NEES left out there (first at t = {t0[0]:.3f} s)",
                    True,
                )
            )
        for name, v in ev.nis.items():
            if v.n == 0:
                continue
            lo, hi = chi2_bounds(v.dof, 1, float(det.get("prob", 0.95)))
            out = v.in_bounds_frac < IN_BOUNDS_TARGET
            gated = int(m["n_gated"].get(name, 0))
            rows.append(
                HeadlineRow(
                    f"NIS {name} (dof {v.dof})",
                    f"{v.mean:.3g}",
                    f"[{lo:.3g}, {hi:.3g}] per update (95 %)",
                    f"{100 * v.in_bounds_frac:.1f} % inside, {gated} gated",
                    out,
                )
            )
        split = det.get("error_split")
        if isinstance(split, dict) and "variance_reduction" in split:
            comps = split.get("components", [])
            got = np.atleast_1d(np.asarray(split["variance_reduction"], dtype=float))
            want = np.atleast_1d(np.asarray(split["predicted_variance_reduction"], dtype=float))
            rows.append(
                HeadlineRow(
                    "Table I: E[e^2]/E[e_p^2]",
                    ", ".join(f"{c} {g:.3g}" for c, g in zip(comps, got, strict=False)),
                    "filter predicts "
                    + ", ".join(f"{c} {w:.3g}" for c, w in zip(comps, want, strict=False)),
                )
            )
        return rows

    def _bound_cells(self) -> tuple[str, str, bool]:
        m = self.evaluation.metrics
        b, r = m["pcrlb_rmse_m"], m["rmse_over_pcrlb"]
        if not np.isfinite(b):
            return "-", "no bound (see the notes)", False
        if r < 1.0:
            return f"PCRLB {b:.4g} m", f"{r:.2f} x bound: below the bound", True
        return f"PCRLB {b:.4g} m", f"{r:.2f} x bound", False

    def out_of_bounds(self) -> list[HeadlineRow]:
        """The headline rows outside their bound."""
        return [r for r in self.headline() if r.out]


def _yaw(quat: np.ndarray) -> np.ndarray:
    x, y, z, w = quat.T
    return np.asarray(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def compare(
    estimate: str | os.PathLike[str],
    reference: str | os.PathLike[str],
    *,
    align: str = "none",
    bound: bool = True,
    t_offset: float = 0.0,
    t_max_diff: float | None = None,
    delta: Delta | str = "1m",
    window: tuple[float, float] | None = None,
) -> Comparison:
    """Score ``estimate`` against ``reference`` (each a TUM file, a CSV file, a roboloc
    estimate folder or a roboloc log folder).

    Parameters
    ----------
    align : {"none", "translation", "se", "sim"}
        Alignment of the ATE (evo's ``-a`` is "se", ``-as`` is "sim").
    bound : bool
        Compute the true-model PCRLB (a roboloc estimate against a simulated roboloc log only).
    t_offset : float
        Seconds added to the estimate's times before the association (evo's ``--t_offset``).
    t_max_diff : float, optional
        Nearest-timestamp association within this many seconds (evo's ``--t_max_diff``).
        Default: a roboloc log's truth is interpolated to the estimate's epochs; any other
        reference is matched within :data:`DEFAULT_T_MAX_DIFF`.
    delta : Delta or str
        RPE pair spacing, ``"1m"`` (metres along the reference) or ``"0.5s"``.
    window : (float, float), optional
        Score only the reference's times in [t0, t1] (s; ``--window T0:T1``): the reference
        rows outside it are dropped before the association (see :func:`evaluate_estimate`).

    Returns
    -------
    Comparison

    Raises
    ------
    DataError
        An unreadable or malformed input (the message names the file and the row), or no
        estimate time within ``t_max_diff`` of a reference time.
    """
    if align not in ALIGN_KINDS:
        raise ConfigError(
            f"--align: expected one of none, translation, se, sim (or se2, se3, sim3); "
            f"got {align!r}"
        )
    dl = parse_delta(delta) if isinstance(delta, str) else delta
    est = read_trajectory(estimate)
    ref_path = Path(reference)
    notes: list[str] = []
    if est.kind == "estimate" and ref_path.is_dir() and (ref_path / "meta.toml").is_file():
        moved, point_note = at_truth_point(est.estimate, read_meta(ref_path))
        if point_note is not None:
            notes.append(point_note)
            est = replace(est, position=moved.position, cov=moved.position_cov, estimate=moved)
        # only the position block of the covariance stacks is read from here on: drop the
        # rest before the bound allocates its own (see _position_moments_only)
        est = replace(est, estimate=_position_moments_only(est.estimate))
        ev = evaluate_estimate(
            estimate,
            reference,
            align=align,
            bound=bound,
            t_offset=t_offset,
            t_max_diff=t_max_diff,
            estimate=est.estimate,
            window=window,
        )
        rows = ev.truth.index
        d = ev.truth.position.shape[1]
        t_ref = ev.truth.t + float(t_offset)
        ref_quat = None
        if ev.truth.yaw is not None:
            ref_quat = quat_from_yaw(ev.truth.yaw)
        est_a = replace(
            est.in_dims(d),
            t=t_ref,
            position=est.position[rows, :d],
            quat=None if est.quat is None else est.quat[rows],
            cov=None if est.cov is None else est.cov[rows, :d, :d],
        )
        ref_a = Trajectory(t_ref, ev.truth.position, ref_quat, None, "log", str(ref_path))
        label = str(ev.details.get("bound", ""))
        if not np.isfinite(ev.metrics["pcrlb_rmse_m"]):
            notes.append(label if label.startswith("no bound") else f"no bound: {label}")
    else:
        ref = read_trajectory(reference)
        if window is not None:
            k = scoring_window(ref.t, window, f"{reference}")
            ref = replace(
                ref,
                t=ref.t[k],
                position=ref.position[k],
                quat=None if ref.quat is None else ref.quat[k],
                cov=None if ref.cov is None else ref.cov[k],
            )
        ev, est_a, ref_a = _compare_plain(est, ref, align, t_offset, t_max_diff, notes)
        if window is not None:
            ev.details["window_s"] = [float(window[0]), float(window[1])]
    ev.details["inputs"] = {
        "estimate": {"path": str(estimate), "kind": est.kind, "n": len(est)},
        "reference": {"path": str(reference), "kind": ref_a.kind, "n_associated": len(ref_a)},
    }
    ev.details["association"] = {
        "method": "interpolate"
        if (est.kind == "estimate" and ref_a.kind == "log" and t_max_diff is None)
        else "nearest",
        "t_offset_s": float(t_offset),
        "t_max_diff_s": t_max_diff,
        "n_pairs": len(ref_a),
    }
    if est_a.quat is None or ref_a.quat is None:
        est_a, ref_a = replace(est_a, quat=None), replace(ref_a, quat=None)
        notes.append("no rotation RPE: the estimate or the reference has no heading")
    got = relative_pose_error(
        ref_a.t, ref_a.position, est_a.position, dl, ref_quat=ref_a.quat, est_quat=est_a.quat
    )
    rpe: RelativePoseError | None = None
    if isinstance(got, str):
        notes.append(got)
        ev.details["rpe"] = {"skipped": got}
    else:
        rpe = got
        ev.details["rpe"] = rpe.to_dict()
        ev.metrics["rpe_trans_m"] = rpe.trans_rmse_m
        ev.metrics["rpe_rot_deg"] = rpe.rot_rmse_deg
    return Comparison(ev, est_a, ref_a, rpe, tuple(notes))


def _compare_plain(
    est: Trajectory,
    ref: Trajectory,
    align: str,
    t_offset: float,
    t_max_diff: float | None,
    notes: list[str],
) -> tuple[Evaluation, Trajectory, Trajectory]:
    """A plain reference (or a plain estimate): nearest-timestamp association, no bound."""
    d = min(est.dims, ref.dims)
    if est.dims != ref.dims:
        notes.append(f"compared in {d}-D: the estimate has {est.dims}, the reference {ref.dims}")
    e = est.estimate
    if e is not None:
        result: Any = e.result
        pos_idx = np.asarray(e.position_columns[:d])
        angle: tuple[int, ...] = () if e.yaw_column is None else (e.yaw_column,)
        t_res = np.asarray(result.t, dtype=np.float64)
    else:
        result = _PlainResult(est.t, est.position[:, :d])
        pos_idx, angle, t_res = np.arange(d), (), est.t
    max_diff = DEFAULT_T_MAX_DIFF if t_max_diff is None else float(t_max_diff)
    ie, ir = _unique_pairs(*match_nearest(t_res + float(t_offset), ref.t, max_diff))
    if ie.size < 2:
        raise DataError(
            f"--t-max-diff {max_diff:g} s: only {ie.size} estimate time(s) within it of a "
            f"reference time ({ref.source}); need at least 2"
        )
    ev = evaluate(
        result,
        t_res[ie],
        ref.position[ir, :d],
        pos_idx=pos_idx,
        angle_indices=angle,
        align=align,
        method="nearest",
        max_dt=0.0,
    )
    what = _KIND_WORDS[ref.kind]
    if e is None:
        why = f"no bound and no NEES: the estimate is {_KIND_WORDS[est.kind]} without covariances"
        notes.append(why)
        ev.details["bound"] = why
    else:
        why = f"no bound: the reference is {what}, not a simulated roboloc log with its true model"
        notes.append(why)
        ev.details["bound"] = why
    t_ref = ref.t[ir]
    est_a = Trajectory(
        t_ref,
        est.position[ie, :d],
        None if est.quat is None else est.quat[ie],
        None if est.cov is None else est.cov[ie, :d, :d],
        est.kind,
        est.source,
    )
    ref_a = Trajectory(
        t_ref,
        ref.position[ir, :d],
        None if ref.quat is None else ref.quat[ir],
        None,
        ref.kind,
        ref.source,
    )
    return ev, est_a, ref_a


def _check_out(path: Path | None, overwrite: bool, what: str) -> None:
    if path is not None and path.exists() and not overwrite:
        raise ConfigError(f"{path}: {what} already exists; pass --overwrite to replace it")


def run_evaluate(
    estimate: str | os.PathLike[str],
    reference: str | os.PathLike[str],
    out: str | os.PathLike[str] | None,
    *,
    align: str = "none",
    bound: bool = True,
    t_offset: float = 0.0,
    t_max_diff: float | None = None,
    delta: str = "1m",
    plot_dir: str | os.PathLike[str] | None = None,
    export_tum: str | os.PathLike[str] | None = None,
    overwrite: bool = False,
    window: tuple[float, float] | None = None,
) -> tuple[Comparison, dict[str, Path]]:
    """``roboloc evaluate``: :func:`compare`, then write ``metrics.json`` (``out``), the
    figures (``plot_dir``) and the associated TUM trajectories (``export_tum``).

    Every output is checked before any work: an existing one is refused unless ``overwrite``
    (the message names ``--overwrite``). Files are written atomically, mode 0644; the figure
    and export folders appear complete or not at all.

    Returns
    -------
    (Comparison, dict of what was written: "metrics", "plots", "tum")
    """
    outs = {
        "metrics": None if out is None else Path(out),
        "plots": None if plot_dir is None else Path(plot_dir),
        "tum": None if export_tum is None else Path(export_tum),
    }
    for key, what in (
        ("metrics", "the metrics file"),
        ("plots", "--plot"),
        ("tum", "--export-tum"),
    ):
        _check_out(outs[key], overwrite, what)
    comp = compare(
        estimate,
        reference,
        align=align,
        bound=bound,
        t_offset=t_offset,
        t_max_diff=t_max_diff,
        delta=delta,
        window=window,
    )
    written: dict[str, Path] = {}
    if outs["metrics"] is not None:
        text = json.dumps(_finite(comp.to_json_dict()), indent=2, allow_nan=False) + "\n"
        p = atomic_write_text(outs["metrics"], text)
        os.chmod(p, 0o644)
        written["metrics"] = p
    if outs["plots"] is not None:
        from roboloc.eval.plots import write_plots

        written["plots"] = write_plots(comp, outs["plots"], overwrite=overwrite)
    if outs["tum"] is not None:
        with atomic_directory(outs["tum"], overwrite=overwrite) as tmp:
            write_tum(comp.estimate, tmp / "estimate.tum")
            write_tum(comp.reference, tmp / "reference.tum")
        written["tum"] = outs["tum"]
    return comp, written


def _finite(v: Any) -> Any:
    from roboloc.eval.metrics import _json_value

    return _json_value(v)


def evaluate_from_cli(
    est_dir: str | os.PathLike[str],
    truth: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    align: str = "none",
    bound: bool = True,
    overwrite: bool = False,
) -> Path:
    """``roboloc evaluate EST --truth REF --out metrics.json`` without figures: write
    ``metrics.json`` atomically (stable keys, docs/metrics.md) and return its path."""
    _, written = run_evaluate(est_dir, truth, out, align=align, bound=bound, overwrite=overwrite)
    return written["metrics"]
