"""Running a campaign: one pure run, the local and Dask executors, resume and the outputs.

:func:`run_one` is the whole of one run -- simulate the log (``roboloc.sim``), localize it
(``roboloc.pipeline.localize``), write the estimate and evaluate it against the log's truth
and its true-model PCRLB (``roboloc.eval.run.evaluate_estimate``) -- in a temporary folder,
returning one row. :func:`run_campaign` runs the rows of :func:`~roboloc.compare.campaign.plan`
on local processes or a Dask cluster, writes each finished row as ``DIR/runs/<run_id>.parquet``
(atomically, so a SIGKILL loses only the runs in flight), and when all are done assembles
``runs.parquet``, the summary, the paired comparisons, the not-applicable list and the figures.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from roboloc.compare.campaign import AXES, Campaign, Configuration, RunSpec, plan
from roboloc.core.result import EVENT_KINDS
from roboloc.errors import ConfigError, RobolocError

__all__ = [
    "EXECUTORS",
    "ROW_METRICS",
    "TIMING_COLUMNS",
    "CampaignResult",
    "evaluate_in_memory",
    "run_campaign",
    "run_one",
]

logger = logging.getLogger(__name__)

EXECUTORS = ("local", "dask")
"""Valid ``executor`` values."""

ROW_METRICS = (
    "rmse_m",
    "mean_m",
    "median_m",
    "p95_m",
    "max_m",
    "cep50_m",
    "cep95_m",
    "ate_m",
    "nees_mean",
    "nees_in_bounds_frac",
    "pcrlb_rmse_m",
    "rmse_over_pcrlb",
    "n_gated_total",
    "runtime_s",
    "wall_s",
)
"""Scalar metric columns of ``runs.parquet`` (``roboloc evaluate``'s plus totals / wall time)."""
TIMING_COLUMNS = ("runtime_s", "wall_s", "build_s")
"""Columns that measure time: they vary between executions; everything else is reproducible."""

_EVENTS = EVENT_KINDS  # one n_<kind> column per run-event kind
_N_QUANTILES = 101
_DASK_CONNECT_TIMEOUT = 10.0


def _quantiles(x: np.ndarray) -> list[float]:
    return [float(v) for v in np.quantile(x, np.linspace(0.0, 1.0, _N_QUANTILES))]


def _base_row(spec: RunSpec) -> dict[str, Any]:
    return {
        "run_id": spec.run_id,
        "configuration": spec.config.label,
        **spec.config.as_dict(),
        "replicate": spec.replicate,
        "sim_seed": spec.sim_seed,
        "run_seed": spec.run_seed,
    }


def _empty_metrics() -> dict[str, Any]:
    row: dict[str, Any] = {m: float("nan") for m in ROW_METRICS}
    row["n_gated_total"] = -1
    row.update(
        {
            "backend": "",
            "motion": "",
            "bound": "",
            "n_gated_json": "{}",
            "nis_mean_json": "{}",
            "error_quantiles": [],
            "n_epochs": 0,
            "build_s": float("nan"),
        }
    )
    for e in _EVENTS:
        row[f"n_{e}"] = 0
    return row


def evaluate_in_memory(est: Any, log_dir: Path) -> Any:
    """``roboloc evaluate``'s metrics of an in-memory estimate against the log ``log_dir``.

    The same steps as :func:`roboloc.eval.run.evaluate_estimate` (truth association, the
    log's true-model PCRLB from ``truth_model.json``, :func:`roboloc.eval.metrics.evaluate`
    with ``align = "none"``) without writing the estimate folder and reading it back, which
    took half of a run's time; the Table-I error split is not computed (``details`` has no
    ``error_split``). ``tests/test_compare_run.py`` checks that the metrics equal
    ``evaluate_estimate``'s on the written folder. A local adapter: it belongs in
    :mod:`roboloc.eval.run` as ``evaluate_estimate`` on an ``Estimate`` object.
    """
    from roboloc.eval.metrics import evaluate
    from roboloc.eval.truth import given_prior, pcrlb_for_estimate
    from roboloc.io import read_log

    lg = read_log(log_dir)
    truth = lg.truth
    if truth is None or len(truth) == 0:
        raise RobolocError(f"{log_dir}: the log has no truth rows")
    cols = [c for c in ("x", "y", "z") if c in truth.columns]
    pos_cols = list(est.position_columns)
    tt = np.asarray(truth["t"], dtype=np.float64)
    tpos = np.asarray(truth[cols[: len(pos_cols)]], dtype=np.float64)
    tyaw = np.asarray(truth["yaw"], dtype=np.float64) if "yaw" in truth.columns else None
    del lg, truth
    pcrlb, label = pcrlb_for_estimate(
        log_dir,
        est.stream,
        est.t,
        len(est.state_names),
        list(pos_cols),
        given=given_prior(est.config, est.resolved, est.state_names),
    )
    angle = () if est.yaw_column is None else (est.yaw_column,)
    ev = evaluate(
        est.result,
        tt,
        tpos,
        truth_yaw=tyaw if est.yaw_column is not None else None,
        pos_idx=np.asarray(pos_cols),
        angle_indices=angle,
        align="none",
        pcrlb=pcrlb,
    )
    ev.details["bound"] = label
    return ev


def run_one(spec: RunSpec) -> dict[str, Any]:
    """Run one configuration on one replicate and return its row (a pure function of
    ``spec`` apart from the timing columns :data:`TIMING_COLUMNS`).

    A run the library refuses or that fails numerically (a :class:`RobolocError`, or any
    other exception) is returned with ``status = "failed"`` and the reason; it is a result,
    not an executor error.
    """
    from roboloc.pipeline import RunConfig, localize
    from roboloc.sim import parse_scenario, simulate_to_dir

    row = {**_base_row(spec), **_empty_metrics(), "status": "ok", "reason": ""}
    start = time.perf_counter()
    tmp = Path(tempfile.mkdtemp(prefix=f"roboloc-run-{spec.run_id}-"))
    # the run's warnings (divergence reports ...) are counted in the row, not printed by
    # every worker over the progress bar
    lib_log = logging.getLogger("roboloc")
    old_level = lib_log.level
    if not lib_log.isEnabledFor(logging.DEBUG):
        lib_log.setLevel(logging.ERROR)
    try:
        sf = Path(spec.scenario_file)
        base = sf.parent if sf.is_absolute() else None
        sc = parse_scenario(spec.scenario_data, file=spec.scenario_file, base_dir=base)
        simulate_to_dir(sc, tmp / "log", spec.sim_seed, fmt="parquet")
        cfg = RunConfig.from_dict(None, overrides=spec.run_overrides)
        est = localize(tmp / "log", cfg)
        counts = {e: 0 for e in _EVENTS}
        for ev in getattr(est.result, "events", ()):
            counts[ev.kind] = counts.get(ev.kind, 0) + 1
        ev_ = evaluate_in_memory(est, tmp / "log")
        m = ev_.metrics
        for k in ROW_METRICS:
            if k in m and k not in ("n_gated_total",):
                v = m[k]
                row[k] = float("nan") if v is None else float(v)
        gated = {str(k): int(v) for k, v in dict(m.get("n_gated") or {}).items()}
        nis = {
            str(k): (None if v is None else float(v))
            for k, v in dict(m.get("nis_mean") or {}).items()
        }
        row.update(
            {
                "backend": str(est.resolved.get("backend", "")),
                "motion": str(est.resolved.get("motion", "")),
                "bound": str(ev_.details.get("bound", "")),
                "n_gated_total": int(sum(gated.values())),
                "n_gated_json": json.dumps(gated, sort_keys=True),
                "nis_mean_json": json.dumps(nis, sort_keys=True, allow_nan=True),
                "error_quantiles": _quantiles(np.asarray(ev_.error_over_time)),
                "n_epochs": int(np.asarray(ev_.error_over_time).size),
                "build_s": float(est.resolved.get("build_s", float("nan"))),
                "runtime_s": float(est.runtime_s),
                **{f"n_{k}": int(v) for k, v in counts.items() if k in _EVENTS},
            }
        )
    except Exception as exc:  # a failed run is a result (its row says why)
        msg = str(exc).splitlines()[0] if str(exc) else ""
        row["status"] = "failed"
        row["reason"] = f"{type(exc).__name__}: {msg}"
        if not isinstance(exc, RobolocError):
            logger.debug("run %s failed:\n%s", spec.run_id, traceback.format_exc())
    finally:
        lib_log.setLevel(old_level)
        shutil.rmtree(tmp, ignore_errors=True)
    row["wall_s"] = time.perf_counter() - start
    return row


def _died_row(spec: RunSpec, reason: str) -> dict[str, Any]:
    return {**_base_row(spec), **_empty_metrics(), "status": "worker_died", "reason": reason}


# --------------------------------------------------------------------------------------------
# per-run files


def _row_frame(rows: Sequence[dict[str, Any]]) -> pd.DataFrame:
    df = pd.DataFrame(list(rows))
    int_cols = ["dims", "replicate", "n_gated_total", "n_epochs", *[f"n_{e}" for e in _EVENTS]]
    for c in int_cols:
        if c in df:
            df[c] = df[c].astype("int64")
    for c in ("sim_seed", "run_seed"):
        if c in df:
            df[c] = df[c].astype("uint64")
    return df


def _write_row(runs_dir: Path, row: dict[str, Any]) -> None:
    target = runs_dir / f"{row['run_id']}.parquet"
    fd, tmp = tempfile.mkstemp(prefix=f".{row['run_id']}.", suffix=".tmp", dir=runs_dir)
    os.close(fd)
    try:
        _row_frame([row]).to_parquet(tmp, index=False)
        os.chmod(tmp, 0o644)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _read_rows(runs_dir: Path, wanted: set[str]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for p in runs_dir.glob("*.parquet"):
        rid = p.stem
        if rid not in wanted:
            continue
        try:
            rec = pd.read_parquet(p).to_dict("records")[0]
        except Exception:  # a torn file cannot exist (atomic rename) but be safe
            logger.warning("ignoring unreadable run file %s", p)
            continue
        if rec.get("status") == "worker_died":
            continue  # retried on resume
        rec["error_quantiles"] = [float(v) for v in rec.get("error_quantiles", [])]
        out[rid] = rec
    return out


# --------------------------------------------------------------------------------------------
# executors


RunFn = Callable[[RunSpec], dict[str, Any]]


WORKER_PRELOAD: tuple[str, ...] = (
    "roboloc.compare.runner",
    "roboloc.pipeline",
    "roboloc.sim",
    "roboloc.eval.metrics",
    "roboloc.eval.truth",
)
"""Modules the fork server imports once, before it forks the pool's workers: each worker
starts with them imported (numba, scipy, pandas, pyarrow and roboloc take seconds to import,
several times one short run) instead of importing them itself."""


def _mp_context() -> Any:
    """The pool's start method: ``forkserver`` with :data:`WORKER_PRELOAD` preloaded (a
    worker is a fork of a clean, single-threaded server that imported them), else ``spawn``.
    """
    import multiprocessing as mp

    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(list(WORKER_PRELOAD))  # applies when the server starts
        return ctx
    return mp.get_context("spawn")


def _run_local(
    specs: list[RunSpec],
    workers: int,
    done: Callable[[dict[str, Any]], None],
    run_fn: RunFn,
) -> None:
    """Processes of a ``forkserver`` (else ``spawn``) pool. A worker that dies breaks the
    pool: the runs in flight are retried once in a new pool; those that break it again are
    run one at a time in a pool of one, and a run that kills its worker alone is reported
    ``worker_died`` with the reason."""
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    ctx = _mp_context()
    pending = list(specs)
    attempt = 0
    while pending:
        attempt += 1
        isolate = attempt >= 3
        broken: list[RunSpec] = []
        if isolate:
            for s in pending:
                with ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
                    try:
                        done(pool.submit(run_fn, s).result())
                    except BrokenProcessPool:
                        done(
                            _died_row(s, "worker process died while running it (twice, then alone)")
                        )
            return
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            futs = {pool.submit(run_fn, s): s for s in pending}
            try:
                while futs:
                    fin, _ = wait(list(futs), return_when=FIRST_COMPLETED)
                    for f in fin:
                        s = futs.pop(f)
                        try:
                            done(f.result())
                        except BrokenProcessPool:
                            broken.append(s)
            except BaseException:  # Ctrl-C: do not start the queued runs
                pool.shutdown(wait=False, cancel_futures=True)
                raise
        if broken:
            logger.warning("a worker process died; retrying %d run(s)", len(broken))
        pending = broken


def _is_killed_worker(exc: BaseException) -> bool:
    """Whether ``exc`` says the task's worker died (Dask's ``KilledWorker``)."""
    try:
        from distributed.scheduler import KilledWorker
    except ImportError:  # pragma: no cover - an optional extra
        return type(exc).__name__ == "KilledWorker"
    return isinstance(exc, KilledWorker)


def _one_line(exc: BaseException) -> str:
    msg = str(exc).splitlines()[0] if str(exc) else ""
    return f"{type(exc).__name__}: {msg}" if msg else type(exc).__name__


def _run_dask(
    specs: list[RunSpec],
    client: Any,
    done: Callable[[dict[str, Any]], None],
    run_fn: RunFn,
) -> None:
    """Every run as a Dask task. A worker that dies takes the tasks it was running with it:
    the scheduler re-runs them elsewhere until one has been on ``allowed-failures`` + 1
    dying workers (``KilledWorker``). Such a run is then retried alone -- so a run that was
    only a bystander of another's crash finishes -- and one that kills its worker alone
    too is reported ``worker_died`` with the reason; every other run is kept."""
    from distributed import as_completed

    def submit(s: RunSpec, attempt: int) -> Any:
        key = f"roboloc-run-{s.run_id}" + (f"-retry{attempt}" if attempt else "")
        return client.submit(run_fn, s, key=key, pure=False, retries=1)

    futs = {submit(s, 0): s for s in specs}
    killed: list[tuple[RunSpec, str]] = []
    for f in as_completed(list(futs)):
        s = futs[f]
        try:
            done(f.result())
        except Exception as exc:  # KilledWorker and friends
            if _is_killed_worker(exc):
                killed.append((s, _one_line(exc)))
            else:
                done(_died_row(s, f"dask: {_one_line(exc)}"))
        finally:
            f.release()
    if killed:
        logger.warning("%d run(s) lost with a dying Dask worker; retrying each alone", len(killed))
    for s, first in killed:
        f = submit(s, 1)
        try:
            done(f.result())
        except Exception as exc:
            done(
                _died_row(
                    s,
                    f"dask: the worker process died while running it, then again when it ran "
                    f"alone ({first}; then {_one_line(exc)})",
                )
            )
        finally:
            f.release()


def _dask_client(
    scheduler: str | None, workers: int | None, timeout: float = _DASK_CONNECT_TIMEOUT
) -> tuple[Any, Any]:
    """``(client, cluster)``: a client of ``scheduler`` or of a new LocalCluster."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:  # pragma: no cover - an optional extra
        raise ConfigError(
            "executor 'dask': the distributed package is not installed (pip install "
            "'roboloc[dask]')"
        ) from None
    if scheduler:
        try:
            client = Client(scheduler, timeout=timeout)
        except (OSError, TimeoutError, ValueError) as exc:
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise ConfigError(
                f"--scheduler {scheduler}: cannot reach the Dask scheduler within "
                f"{timeout:g} s ({msg})"
            ) from None
        return client, None
    cluster = LocalCluster(
        n_workers=workers or 2,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
    )
    return Client(cluster), cluster


# --------------------------------------------------------------------------------------------
# the campaign


@dataclass(frozen=True, eq=False)
class CampaignResult:
    """What :func:`run_campaign` produced (also written to ``out_dir``).

    Attributes
    ----------
    runs : DataFrame
        One row per run (``runs.parquet``; columns in ``docs/comparison.md``).
    summary : DataFrame
        One row per configuration: n, failures, and per metric mean, median and the
        bootstrap CI of the mean (``summary.csv``).
    comparisons : DataFrame
        Paired Wilcoxon signed-rank tests with Holm-adjusted p-values (``comparisons.csv``).
    not_applicable : list of (Configuration, str)
    out_dir : Path
    """

    runs: pd.DataFrame
    summary: pd.DataFrame
    comparisons: pd.DataFrame
    not_applicable: list[tuple[Configuration, str]]
    out_dir: Path
    campaign: Campaign


def _prepare_out(out: Path, campaign: Campaign, resume: bool, overwrite: bool) -> None:
    """Create ``out`` (and ``out/runs``) and write ``campaign.json``.

    Without ``resume`` / ``overwrite`` a non-empty folder is refused; ``overwrite`` replaces
    a campaign folder (one holding ``campaign.json``) only. ``resume`` keeps the folder: its
    run files are reused where their run id (a hash of everything the run depends on)
    matches a run of this campaign -- so a resumed campaign may also add or drop axis
    values or seeds.
    """
    manifest = out / "campaign.json"
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{out}: exists and is not a folder")
    nonempty = out.exists() and any(out.iterdir())
    if resume:
        if nonempty and not manifest.is_file():
            raise ConfigError(f"{out}: --resume: no campaign.json; not a campaign folder")
    elif nonempty:
        if not overwrite:
            raise ConfigError(
                f"{out}: already exists; pass --overwrite to replace it or --resume to continue it"
            )
        if not manifest.is_file():
            raise ConfigError(
                f"{out}: --overwrite: not a campaign folder (no campaign.json); refused"
            )
        shutil.rmtree(out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    from roboloc.io.atomic import atomic_write_text

    atomic_write_text(
        manifest,
        json.dumps(
            {
                "name": campaign.name,
                "fingerprint": campaign.fingerprint(),
                "campaign": campaign.to_document(),
                "scenarios": {s.name: str(s.path) for s in campaign.scenarios},
            },
            indent=2,
            default=str,
        )
        + "\n",
    )


def run_campaign(
    campaign: Campaign,
    out_dir: str | Path,
    *,
    executor: str = "local",
    workers: int | None = None,
    scheduler: str | None = None,
    resume: bool = False,
    overwrite: bool = False,
    on_progress: Callable[[int, int], None] | None = None,
    figures: bool = True,
    connect_timeout: float = _DASK_CONNECT_TIMEOUT,
    _run_fn: RunFn | None = None,
) -> CampaignResult:
    """Run every applicable configuration x replicate of ``campaign`` and write the results.

    Parameters
    ----------
    campaign : Campaign
    out_dir : str or Path
        ``DIR``: ``runs/<run_id>.parquet`` per run, then ``runs.parquet``, ``summary.csv``,
        ``summary.json``, ``comparisons.csv``, ``not_applicable.csv``, ``figures/*.png``.
    executor : {"local", "dask"}
        ``local``: a process pool (forkserver / spawn) of ``workers`` processes
        (default ``os.cpu_count()``; 1 = serial in this process). ``dask``: a
        ``distributed.Client`` of ``scheduler``, or of a LocalCluster of ``workers``
        (default 2) single-threaded worker processes when no address is given.
    resume : bool
        Keep the finished runs of an interrupted campaign in ``out_dir`` and run the rest;
        the outputs equal an uninterrupted campaign's (apart from timing columns).
    overwrite : bool
        Replace an existing campaign folder.
    on_progress : callable(done, total), optional
        Called after each finished run (resumed runs count as done from the start).
    figures : bool
        Write ``figures/*.png``.
    connect_timeout : float
        Seconds to wait for the Dask scheduler (``scheduler``) before giving up.

    Raises
    ------
    ConfigError
        An unknown executor, an empty matrix, an existing folder without ``resume`` /
        ``overwrite``, an unreachable scheduler (before anything is written).
    """
    from roboloc.compare.report import write_outputs

    if executor not in EXECUTORS:
        raise ConfigError(f"executor: unknown {executor!r}; valid: {', '.join(EXECUTORS)}")
    if workers is not None and (isinstance(workers, bool) or int(workers) < 1):
        raise ConfigError(f"workers: expected an integer >= 1, got {workers!r}")
    out = Path(out_dir)
    run_fn = _run_fn or run_one
    specs, na = plan(campaign)
    client = cluster = None
    if executor == "dask":
        # connect before anything is written: an unreachable scheduler leaves no folder
        client, cluster = _dask_client(scheduler, workers, connect_timeout)
    try:
        _prepare_out(out, campaign, resume, overwrite)
        runs_dir = out / "runs"
        wanted = {s.run_id for s in specs}
        finished = _read_rows(runs_dir, wanted) if resume else {}
        todo = [s for s in specs if s.run_id not in finished]
        total = len(specs)
        n_done = len(finished)
        if resume:
            logger.info("resume: %d of %d runs already finished", n_done, total)
        if on_progress is not None:
            on_progress(n_done, total)

        def done(row: dict[str, Any]) -> None:
            nonlocal n_done
            _write_row(runs_dir, row)
            finished[row["run_id"]] = row
            n_done += 1
            if on_progress is not None:
                on_progress(n_done, total)

        if todo:
            if executor == "dask":
                _run_dask(todo, client, done, run_fn)
            else:
                n = workers or os.cpu_count() or 1
                if n == 1:
                    for s in todo:
                        done(run_fn(s))
                else:
                    _run_local(todo, min(n, len(todo)), done, run_fn)
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    rows = [finished[s.run_id] for s in specs]
    runs = _row_frame(rows)
    runs = runs.sort_values([*AXES, "replicate"], kind="stable").reset_index(drop=True)
    summary, comparisons = write_outputs(campaign, out, runs, na, figures=figures)
    return CampaignResult(runs, summary, comparisons, na, out, campaign)
