"""``roboloc evaluate``: an estimate folder against the truth of a log.

The estimate folder (``roboloc run``) stores the resolved model of the run as data (motion,
sensor models with their noise families, prior; ``model.json``) and the measurements it
processed (``stream.npz``), so the evaluation rebuilds the very model and measurement schedule
of the run from the folder alone -- without the config, the noise file or any filter. The
posterior Cramer-Rao bound comes from the log's true generative model (``truth_model.json``,
written by the simulator; :mod:`roboloc.eval.truth`), never from the estimator's settings, and
``details["bound"]`` says which bound it is; a recorded log has no true model, so its bound is
left out with the reason.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from roboloc.errors import DataError
from roboloc.eval.metrics import Evaluation, evaluate
from roboloc.eval.report import write_evaluation
from roboloc.eval.truth import pcrlb_for_estimate
from roboloc.io import read_log
from roboloc.io.estimate import read_estimate
from roboloc.io.modelspec import StoredModel, model_from_dict

__all__ = ["evaluate_estimate", "evaluate_from_cli"]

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
) -> Evaluation:
    """Evaluate the estimate folder ``est_dir`` against the truth in the log ``log_dir``.

    Parameters
    ----------
    align : {"none", "translation", "se", "sim"}
        Alignment for the ATE.
    bound : bool
        Compute the PCRLB (``pcrlb_rmse_m``, ``rmse_over_pcrlb``).

    Raises
    ------
    DataError
        The log has no truth, or the truth does not overlap the estimate in time; the estimate
        folder lacks the stored model / stream the bound and the error split need.
    """
    est = read_estimate(Path(est_dir))
    lg = read_log(Path(log_dir))
    truth = lg.truth
    if truth is None or len(truth) == 0:
        raise DataError(f"{log_dir}: the log has no truth.csv rows; nothing to evaluate against")
    cols = [c for c in ("x", "y", "z") if c in truth.columns]
    pos_cols = list(est.position_columns)
    d = len(pos_cols)
    tt = np.asarray(truth["t"], dtype=np.float64)
    tpos = np.asarray(truth[cols[:d]], dtype=np.float64)
    tyaw = np.asarray(truth["yaw"], dtype=np.float64) if "yaw" in truth.columns else None
    # The bound comes from the log's true generative model (truth_model.json, written by the
    # simulator), never from the estimator's configuration; a recorded log has none, so its
    # bound is left out with the reason.
    pcrlb = None
    bound_label = "not computed (--no-bound)"
    clean = lg.tables.get("truth_clean")
    has_clean = clean is not None and len(clean) > 0
    del lg, truth  # the measurement tables (10^6 rows) are not needed past this point
    _release_arrow_memory()
    # The stored model is rebuilt once (model.json) and shared by the bound's check and the
    # error split (rebuilding it twice cost a second model and a schedule cache miss).
    stored = _stored(est, est_dir) if (bound or has_clean) else None
    if bound:
        assert est.stream is not None  # checked by _stored
        pcrlb, bound_label = pcrlb_for_estimate(
            Path(log_dir), est.stream, est.t, len(est.state_names), list(pos_cols)
        )
    angle = () if est.yaw_column is None else (est.yaw_column,)
    ev = evaluate(
        est.result,
        tt,
        tpos,
        truth_yaw=tyaw if est.yaw_column is not None else None,
        pos_idx=np.asarray(pos_cols),
        angle_indices=angle,
        align=align,
        pcrlb=pcrlb,
    )
    ev.details["bound"] = bound_label
    del pcrlb  # (T, n, n); the evaluation keeps what it needs from it, the split does not use it
    if has_clean:
        assert stored is not None
        ev.details["error_split"] = _table_one(est, clean, pos_cols, stored)
    return ev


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


def evaluate_from_cli(
    est_dir: str | os.PathLike[str],
    truth: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    align: str = "none",
    bound: bool = True,
) -> Path:
    """``roboloc evaluate EST_DIR --truth LOG_DIR --out metrics.json``: write ``metrics.json``
    atomically (stable keys, docs/metrics.md)."""
    ev = evaluate_estimate(est_dir, truth, align=align, bound=bound)
    return write_evaluation(ev, out)
