"""The one run loop: every filter over a time-ordered, multi-rate measurement stream.

For each epoch (distinct timestamp) of the stream the loop predicts from the previous epoch to
this one with the control input held since the last control measurement, then updates with each
of the epoch's measurements through its sensor model, in stream order. Control measurements
(names in ``model.controls``) take effect *after* the prediction to their own timestamp, i.e. a
control acts on the interval that follows it (zero-order hold).

:func:`run_filter` is the only entry: it validates the run, compiles the stream into the one
epoch schedule (:func:`~roboloc.core.schedule.compile_stream`), and hands the run
to a compiled backend when one supports the filter and model
(:func:`~roboloc.filters.backends.select_backend`), else walks the schedule with the reference
filters step by step. Both paths return the same :class:`~roboloc.core.result.FilterResult`,
which records the backend that ran and why.

A measurement with its own sigma (``Stream.sigmas``, issue 12) is an update whose noise
variance is scaled by ``Schedule.upd_rscale[j]``: the reference loop hands the filter
:func:`~roboloc.models.sensors.scaled_sensor` ``(sensor, rscale)`` for that update (the very
same sensor object where ``rscale == 1``, so a run without sigmas is unchanged to the bit),
and the compiled backends read ``upd_rscale`` in their kernels.
"""

from __future__ import annotations

import dataclasses
import inspect
import logging
import math
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from roboloc.core import chisq
from roboloc.core.belief import Gaussian, ParticleSet
from roboloc.core.model import StateSpaceModel
from roboloc.core.result import FilterResult, RunEvent, SensorTrace
from roboloc.core.schedule import Schedule, compile_stream, numerical_error_at
from roboloc.core.stream import Stream
from roboloc.errors import ConfigError, NumericalError, TimeOrderError, UnknownSensorError
from roboloc.filters.backends import first_compile_note, select_backend
from roboloc.filters.base import BayesFilter, UpdateInfo
from roboloc.filters.robust import (
    BiasJump,
    BiasReacquire,
    DivergenceCheck,
    Reinit,
    divergence_hits,
    merge_events,
    numerical_events,
    reacquire_events,
    repair_covariance,
)
from roboloc.models.augment import bias_index_of
from roboloc.models.sensors import scaled_sensor
from roboloc.rng import SeedLike, as_generator

__all__ = [
    "KEEP",
    "MAX_RECOVERIES",
    "Progress",
    "bias_states",
    "can_jump",
    "can_reacquire",
    "gate_thresholds",
    "jump_spec",
    "kept_stacks",
    "reacquire_after_gating",
    "reacquire_spec",
    "run_filter",
]

Progress = Callable[[int, int], None]
"""``on_progress(epochs_done, epochs_total)``: called by :func:`run_filter` as a run advances."""

MAX_RECOVERIES = 20
"""At most this many re-initialisations per run; later divergences are reported only."""

KEEP: dict[str, tuple[bool, bool]] = {
    "all": (True, True),
    "predicted": (True, False),
    "filtered": (False, False),
}
"""``run_filter(keep=...)``: which smoothing stacks a run keeps, (predicted moments ``mean_pred``
/ ``cov_pred``, cross covariances ``cross``). ``"all"`` is what :func:`~roboloc.filters.rts_smooth`
needs; ``"predicted"`` what the error split of ``roboloc evaluate`` needs (the predicted moments,
eq. 25/27); ``"filtered"`` the filtered moments and traces alone."""


def kept_stacks(keep: str) -> tuple[bool, bool]:
    """``(keep predicted moments, keep cross covariances)`` for a ``keep`` setting.

    Raises
    ------
    ConfigError
        ``keep`` is not one of :data:`KEEP`.
    """
    try:
        return KEEP[keep]
    except (KeyError, TypeError):
        raise ConfigError(f"keep: expected one of {sorted(KEEP)}, got {keep!r}") from None


log = logging.getLogger(__name__)


def gate_thresholds(
    gate_prob: Mapping[str, float] | None, model: StateSpaceModel
) -> dict[str, float]:
    """Chi-square NIS thresholds from per-sensor gate probabilities.

    ``gate_prob[name] = 0.997`` rejects a measurement of ``name`` whose NIS exceeds the 99.7 %
    quantile of chi-square with ``sensor.dim`` degrees of freedom.
    """
    out: dict[str, float] = {}
    for name, p in (gate_prob or {}).items():
        if name not in model.sensors:
            raise UnknownSensorError(
                f"gate_prob: sensor {name!r} is not in the model (sensors: {sorted(model.sensors)})"
            )
        if not 0.0 < float(p) < 1.0:
            raise ConfigError(f"gate_prob[{name!r}]: expected a probability in (0, 1), got {p}")
        out[name] = float(chisq.ppf(float(p), int(model.sensors[name].dim)))
    return out


def reacquire_spec(filt: Any) -> BiasReacquire | None:
    """The bias re-acquisition of a Gaussian filter (its ``reacquire`` field), or None."""
    spec = getattr(filt, "reacquire", None)
    return spec if isinstance(spec, BiasReacquire) else None


def jump_spec(filt: Any) -> BiasJump | None:
    """The bias-jump mixture of a Gaussian filter (its ``jump`` field), or None."""
    spec = getattr(filt, "jump", None)
    return spec if isinstance(spec, BiasJump) else None


def bias_states(model: StateSpaceModel, names: Sequence[str]) -> NDArray[np.int64]:
    """``(S,)`` the bias state index of each sensor ``names[s]`` of ``model``
    (:func:`~roboloc.models.augment.bias_index_of`), -1 for a sensor without one."""
    out = np.full(max(len(names), 1), -1, dtype=np.int64)
    for i, nm in enumerate(names):
        b = bias_index_of(model.sensors[nm])
        if b is not None:
            out[i] = b
    return out


def reacquire_after_gating(
    spec: BiasReacquire,
    sbias: NDArray[np.int64],
    cnt: NDArray[np.int64],
    codes: Sequence[int],
    accepted: Sequence[bool],
) -> list[int]:
    """Advance the per-bias-state counts ``cnt (n,)`` in place over an epoch's updates
    (sensor codes and acceptance, in order) and return the positions (in the epoch) of the
    updates that trigger a re-acquisition (:class:`~roboloc.filters.robust.BiasReacquire`):
    an accepted update restarts its bias state's count, a rejected one adds one, and the
    ``spec.after``-th restarts it and triggers."""
    hits: list[int] = []
    for i, (s, acc) in enumerate(zip(codes, accepted, strict=True)):
        b = int(sbias[s])
        if b < 0:
            continue
        if acc:
            cnt[b] = 0
            continue
        cnt[b] += 1
        if cnt[b] >= spec.after:
            cnt[b] = 0
            hits.append(i)
    return hits


def run_filter(
    filt: BayesFilter,
    model: StateSpaceModel,
    prior: Any,
    stream: Stream,
    *,
    rng: SeedLike | None = None,
    t0: float | None = None,
    u0: Any = None,
    on_nan: str = "raise",
    gate_prob: Mapping[str, float] | None = None,
    backend: str = "auto",
    keep: str = "all",
    reinit: Reinit | None = None,
    on_progress: Progress | None = None,
    pred_cov_states: Sequence[int] | None = None,
) -> FilterResult:
    """Run ``filt`` over ``stream`` and return the time-stacked result.

    Parameters
    ----------
    filt : BayesFilter
        Any roboloc filter (KF, EKF, UKF, grid, particle).
    model : StateSpaceModel
        Motion model, sensor models by name, control-input names.
    prior : Gaussian, ParticleSet or filter-specific belief
        Belief at time ``t0``.
    stream : Stream
        Time-ordered measurements; every name must be a sensor or a control of ``model``.
    rng : int or numpy Generator, optional
        Required for stochastic filters (particle filters); the same seed gives the same result.
    t0 : float, optional
        Time of the prior; defaults to the first measurement time. Must not be later.
    u0 : array_like, optional
        Control input held until the first control measurement.
    on_nan : {"raise", "skip"}
        A measurement containing NaN raises :class:`DataError`, or is skipped and counted in
        ``result.n_skipped``.
    gate_prob : mapping sensor -> probability, optional
        Chi-square gate per sensor (see :func:`gate_thresholds`); rejections are counted.
    backend : {"auto", "reference", "compiled"}
        Engine (see :mod:`roboloc.filters.backends`): ``"auto"`` runs a compiled backend when
        one supports the filter and model, else the reference filters; ``"compiled"`` raises
        :class:`ConfigError` naming the unsupported piece instead of falling back.
    keep : {"all", "predicted", "filtered"}
        Which smoothing stacks the result keeps (:data:`KEEP`): ``"all"`` (default) keeps the
        predicted moments and the cross covariances :func:`~roboloc.filters.rts_smooth` needs;
        ``"predicted"`` drops ``cross``, ``"filtered"`` also ``mean_pred`` / ``cov_pred``. A
        stack not kept has 0 rows, ``(0, n)`` / ``(0, n, n)``; the reference path and the
        Gaussian backend never allocate it (other backends' stacks are dropped after the run).
        Everything kept is identical to ``keep="all"``.
    reinit : callable, optional
        ``reinit(t, recent) -> Gaussian | None`` (:data:`~roboloc.filters.robust.Reinit`):
        when the filter's ``divergence`` check (:class:`~roboloc.filters.robust.DivergenceCheck`,
        Gaussian filters) fires at an epoch, the run restarts after it from the belief this
        returns, from the measurements of the last ``reinit_window`` s (a ``recovery``
        event); default: the check's own ``reinit``. Without one a divergence is reported
        (a ``divergence`` event and a warning) and the run goes on.
    on_progress : callable (epochs_done, epochs_total) -> None, optional
        Progress callback: the reference loop calls it about every 1 % of the epochs and at
        the end; a compiled backend whose ``run`` accepts ``on_progress`` gets it (it calls
        it between its blocks of epochs). After a re-initialisation the count goes on from
        the restart epoch. It must not raise (a KeyboardInterrupt passes through).
    pred_cov_states : sequence of int, optional
        With the predicted moments kept (``keep`` "all" or "predicted"): keep of the
        predicted covariance only the block of these states, ``cov_pred`` (T, d, d) with
        ``result.cov_pred_states`` naming them (e.g. the position, which is all the error
        split of ``roboloc evaluate`` reads of it). The reference path and the Gaussian
        backend never hold the (T, n, n) stack (the backend keeps one chunk of epochs at a
        time); other backends' stacks are cut after the run. Every number kept equals the
        full run's, bit for bit. Default None: the whole predicted covariance.

    Returns
    -------
    FilterResult
        With ``backend`` (the engine that ran) and ``backend_reason`` (why not compiled).

    Raises
    ------
    DataError, ShapeError, UnknownSensorError, TimeOrderError
        Bad input, naming the stream position (found before any filtering).
    NumericalError
        A non-positive-definite innovation covariance or a non-finite update, naming the
        stream position of the measurement.
    """
    if on_nan not in ("raise", "skip"):
        raise ConfigError(f"on_nan: expected 'raise' or 'skip', got {on_nan!r}")
    keep_pred, keep_cross = kept_stacks(keep)
    pstates = _pred_states(pred_cov_states, int(model.dim)) if keep_pred else None
    if getattr(filt, "stochastic", False) and rng is None:
        raise ConfigError(
            f"rng: {type(filt).__name__} is stochastic; pass an integer seed or a numpy Generator"
        )
    gen = as_generator(rng if rng is not None else 0, name="rng")
    gates = gate_thresholds(gate_prob, model)
    _check_reacquire(filt)
    _check_jump(filt)
    choice = select_backend(filt, model, prior, backend)
    note = first_compile_note(choice, filt)
    if note is not None:
        log.warning(note)
    belief = None
    if choice.runner is None:
        belief = filt.initialize(prior, gen)
        if belief is None:
            raise ConfigError(f"prior: {type(filt).__name__} could not use {type(prior).__name__}")
    sched = compile_stream(stream, model, on_nan)
    t_first = float(sched.t[0])
    t_prev = t_first if t0 is None else float(t0)
    if t_first < t_prev:
        raise TimeOrderError(
            f"t0: the prior is at t0={t_prev:.6f} s but the stream starts earlier, at "
            f"t={t_first:.6f} s"
        )
    u = None if u0 is None else np.asarray(u0, dtype=np.float64)

    T_all = sched.n_epochs

    def segment(sub: Schedule, start: Any, tp: float, uu: Any) -> FilterResult:
        prog = _offset_progress(on_progress, T_all - sub.n_epochs, T_all)
        if choice.runner is None:
            b = start if start is belief else filt.initialize(start, gen)
            return _run_reference(
                filt, model, b, sub, gen, gates, tp, uu, keep, prog, pred_cov_states=pstates
            )
        kw: dict[str, Any] = {"keep": keep} if _takes_keep(choice.runner) else {}
        if prog is not None and _takes(choice.runner, "on_progress"):
            kw["on_progress"] = prog
        if pstates is not None and _takes(choice.runner, "pred_cov_states"):
            kw["pred_cov_states"] = pstates
        r = choice.runner(filt, model, start, sub, rng=gen, gates=gates, t0=tp, u0=uu, **kw)
        return _cut_pred_cov(_drop_stacks(r, keep_pred, keep_cross), pstates)

    res = segment(sched, belief if choice.runner is None else prior, t_prev, u)
    check = getattr(filt, "divergence", None)
    if isinstance(check, DivergenceCheck):
        fn = reinit if reinit is not None else check.reinit
        # the check reads the epochs and which sensor each update is: the schedule's
        # measured values and stream positions (a (U,) array each) are let go, and compiled
        # again from the stream (the same schedule) only if a re-initialisation needs them
        outline = _Outline.of(sched)
        del sched

        def full() -> Schedule:
            return compile_stream(stream, model, on_nan)

        res = _monitored(res, outline, check, fn, segment, u, int(model.dim), full)
    log.debug(
        "%s: %d epochs on backend %s in %.3f s%s",
        type(filt).__name__,
        T_all,
        choice.name,
        res.runtime_s,
        f" ({choice.reason})" if choice.reason else "",
    )
    return dataclasses.replace(res, backend=choice.name, backend_reason=choice.reason)


def can_reacquire(filt: Any) -> bool:
    """Whether ``filt`` carries a bias re-acquisition: a ``reacquire`` field, and not the
    error-state EKF (its compiled backend does not carry the count)."""
    from roboloc.filters.eskf import ErrorStateEKF

    names = {f.name for f in dataclasses.fields(filt)} if dataclasses.is_dataclass(filt) else ()
    return "reacquire" in names and not isinstance(filt, ErrorStateEKF)


def can_jump(filt: Any) -> bool:
    """Whether ``filt`` takes bias jumps: a ``jump`` field (EKF, UKF, particle filter), and
    not the error-state EKF."""
    from roboloc.filters.eskf import ErrorStateEKF

    names = {f.name for f in dataclasses.fields(filt)} if dataclasses.is_dataclass(filt) else ()
    return "jump" in names and not isinstance(filt, ErrorStateEKF)


def _check_jump(filt: Any) -> None:
    """Bias jumps are for the EKF / UKF / particle filter (the error-state EKF's compiled
    backend does not carry them).

    Raises
    ------
    ConfigError
        ``jump`` set on an :class:`~roboloc.filters.eskf.ErrorStateEKF`.
    """
    from roboloc.filters.eskf import ErrorStateEKF

    if jump_spec(filt) is not None and isinstance(filt, ErrorStateEKF):
        raise ConfigError(
            "jump: the ErrorStateEKF does not take bias jumps; set it on an "
            f"ExtendedKalmanFilter or UnscentedKalmanFilter (got jump={jump_spec(filt)!r})"
        )


def _check_reacquire(filt: Any) -> None:
    """Bias re-acquisition is for the EKF / UKF and the particle filter (the error-state
    EKF's compiled backend does not carry it, so the reference and compiled paths would
    differ).

    Raises
    ------
    ConfigError
        ``reacquire`` set on an :class:`~roboloc.filters.eskf.ErrorStateEKF`.
    """
    if reacquire_spec(filt) is None:
        return
    if not can_reacquire(filt):
        raise ConfigError(
            f"reacquire: {type(filt).__name__} does not re-acquire biases; set it on an "
            "ExtendedKalmanFilter, UnscentedKalmanFilter or ParticleFilter (got reacquire="
            f"{reacquire_spec(filt)!r})"
        )


def _takes(runner: Any, name: str) -> bool:
    """Whether a backend's runner accepts the keyword ``name``."""
    try:
        return name in inspect.signature(runner).parameters
    except (TypeError, ValueError):  # pragma: no cover - builtins
        return False


def _takes_keep(runner: Any) -> bool:
    """Whether a backend's runner accepts ``keep=`` (and so never allocates what is dropped)."""
    return _takes(runner, "keep")


def _offset_progress(fn: Progress | None, off: int, total: int) -> Progress | None:
    """``fn`` for a run over the epochs ``off ..`` of ``total``: counts in the whole run's
    epochs (a segment after a re-initialisation goes on from its restart)."""
    if fn is None or off == 0:
        return fn

    def prog(done: int, _total: int) -> None:
        fn(off + int(done), total)

    return prog


def _pred_states(states: Sequence[int] | None, n: int) -> tuple[int, ...] | None:
    """``pred_cov_states`` as a tuple of distinct indices in ``[0, n)`` (None stays None).

    Raises
    ------
    ConfigError
        An index outside the state, a repeated index, an empty selection.
    """
    if states is None:
        return None
    try:
        out = tuple(int(i) for i in states)
    except (TypeError, ValueError):
        raise ConfigError(
            f"pred_cov_states: expected a sequence of state indices, got {states!r}"
        ) from None
    if not out or len(set(out)) != len(out) or any(not 0 <= i < n for i in out):
        raise ConfigError(
            f"pred_cov_states: expected distinct state indices in [0, {n}), got {list(out)}"
        )
    return out


def _cut_pred_cov(res: FilterResult, states: tuple[int, ...] | None) -> FilterResult:
    """``res`` with ``cov_pred`` cut to the block of ``states`` (a no-op when ``states`` is
    None or the backend already kept only that block)."""
    if states is None or res.cov_pred_states is not None:
        return res
    ix = list(states)
    block = np.ascontiguousarray(np.asarray(res.cov_pred)[:, ix][:, :, ix])
    return dataclasses.replace(res, cov_pred=block, cov_pred_states=states)


def _drop_stacks(res: FilterResult, keep_pred: bool, keep_cross: bool) -> FilterResult:
    """``res`` with the stacks not kept cut to 0 rows (a no-op when they already are)."""
    ch: dict[str, Any] = {}
    if not keep_pred and res.mean_pred.shape[0]:
        ch["mean_pred"] = res.mean_pred[:0].copy()
        ch["cov_pred"] = res.cov_pred[:0].copy()
    if not keep_cross and res.cross.shape[0]:
        ch["cross"] = res.cross[:0].copy()
    return dataclasses.replace(res, **ch) if ch else res


class _Tracked(list[Any]):
    """The epoch's update list; remembers which entry the filter is processing."""

    current = -1

    def __iter__(self) -> Iterator[Any]:
        for i, item in enumerate(list.__iter__(self)):
            self.current = i
            yield item


def _run_reference(
    filt: BayesFilter,
    model: StateSpaceModel,
    belief: Any,
    sched: Schedule,
    gen: np.random.Generator,
    gates: dict[str, float],
    t_prev: float,
    u: Any,
    keep: str = "all",
    on_progress: Progress | None = None,
    *,
    pred_cov_states: tuple[int, ...] | None = None,
) -> FilterResult:
    """The reference loop: the filter's own Python steps over the schedule (an update with
    ``upd_rscale != 1`` through :func:`~roboloc.models.sensors.scaled_sensor`);
    ``pred_cov_states``: store only that block of each predicted covariance."""
    keep_pred, keep_cross = kept_stacks(keep)
    pix = None if pred_cov_states is None or not keep_pred else np.asarray(pred_cov_states)
    sensors = model.sensors
    names = sched.sensor_names
    dims = sched.sensor_dims
    n = model.dim
    T = sched.n_epochs
    t_out = sched.t.copy()
    mean = np.empty((T, n))
    cov = np.empty((T, n, n))
    mean_p = np.empty((T if keep_pred else 0, n))
    dp = n if pix is None else int(pix.shape[0])
    cov_p = np.empty((T if keep_pred else 0, dp, dp))
    cross = np.full((T if keep_cross else 0, n, n), np.nan)
    stochastic = bool(getattr(filt, "stochastic", False))
    ess = np.full(T, np.nan) if stochastic else None
    resampled = np.zeros(T, dtype=bool) if stochastic else None
    rec: dict[str, dict[str, list[Any]]] = {}
    gaussian = isinstance(belief, Gaussian)
    jit = np.zeros(sched.upd_sensor.shape[0])
    rep = np.zeros(T, dtype=np.bool_)
    particles = isinstance(belief, ParticleSet)
    spec = reacquire_spec(filt) if gaussian or particles else None
    pjump = jump_spec(filt) if particles else None  # the Gaussian filters' is in their update
    # bias re-acquisition: the bias state of each sensor, a count per state, a flag per update
    sbias = (
        bias_states(model, names)
        if spec is not None or pjump is not None
        else np.full(1, -1, dtype=np.int64)
    )
    cnt = np.zeros(n, dtype=np.int64)
    rq = np.zeros(sched.upd_sensor.shape[0] if spec is not None else 0, dtype=np.bool_)
    gjump = jump_spec(filt) if gaussian else None
    # the LOS / NLOS mode of the bias jumps: each bias state's link P(NLOS), carried
    modes = np.full(n, gjump.nlos_prior) if gjump is not None and gjump.nlos_scale > 0.0 else None
    kw: dict[str, Any] = {} if modes is None else {"modes": modes}
    if gaussian:  # an indefinite start (a hand-made or round-off prior) is repaired first
        P0, rep[0] = repair_covariance(belief.cov)
        belief = Gaussian.trusted(belief.mean, P0) if rep[0] else belief

    start = time.perf_counter()
    ptr, usens, uz = sched.upd_ptr, sched.upd_sensor, sched.upd_z
    rscale = sched.upd_rscale
    scaled = bool(np.any(rscale != 1.0))
    cache: dict[tuple[str, float], Any] = {}  # (sensor, rscale) -> scaled sensor
    every = max(1, T // 100)
    for k in range(T):
        t = float(t_out[k])
        lo, hi = int(ptr[k]), int(ptr[k + 1])
        if scaled:
            updates = _Tracked(
                (
                    names[s],
                    _row_sensor(cache, names[s], sensors[names[s]], float(rscale[j])),
                    uz[j, : dims[s]].copy(),
                )
                for j, s in zip(range(lo, hi), usens[lo:hi].tolist(), strict=True)
            )
        else:
            updates = _Tracked(
                (names[s], sensors[names[s]], uz[j, : dims[s]].copy())
                for j, s in zip(range(lo, hi), usens[lo:hi].tolist(), strict=True)
            )
        dt = t - t_prev
        try:
            predicted, cr, belief, infos = filt.step(
                belief, model.motion, u, dt, updates, gen, gates, **kw
            )
        except NumericalError as exc:
            j = None if updates.current < 0 else lo + updates.current
            raise numerical_error_at(sched, k, j, exc) from exc
        if spec is not None and hi > lo:
            hits = reacquire_after_gating(
                spec, sbias, cnt, usens[lo:hi].tolist(), [i.accepted for i in infos]
            )
            if hits and gaussian:  # the variance added at the end of the epoch, before the repair
                P = np.array(belief.cov, dtype=np.float64, copy=True)
                for i in hits:
                    b = int(sbias[int(usens[lo + i])])
                    P[b, b] = P[b, b] + spec.variance
                    rq[lo + i] = True
                belief = Gaussian.trusted(belief.mean, P)
            elif hits:  # particles: an independent N(0, variance) draw per particle
                belief = _broaden_bias(
                    belief, [int(sbias[int(usens[lo + i])]) for i in hits], spec, gen
                )
                rq[lo + np.asarray(hits)] = True
        if gaussian:
            P, fixed = repair_covariance(belief.cov)
            if fixed:
                belief = Gaussian.trusted(belief.mean, P)
                rep[k] = True
            for j, info in zip(range(lo, hi), infos, strict=True):
                jit[j] = info.jitter
        row = int(sched.ctrl_row[k])
        if row >= 0:
            u = sched.control(row).copy()
        if keep_pred:
            mean_p[k], cp = filt.summary(predicted)
            cov_p[k] = cp if pix is None else np.asarray(cp)[np.ix_(pix, pix)]
        mean[k], cov[k] = filt.summary(belief)
        if pjump is not None and hi > lo:  # the transition to the next measurements
            jumped = list(dict.fromkeys(int(sbias[int(s)]) for s in usens[lo:hi].tolist()))
            belief = _jump_bias(belief, [b for b in jumped if b >= 0], pjump, gen)
        if cr is not None and keep_cross:
            cross[k] = cr
        if stochastic:
            pre = float(getattr(belief, "ess_pre", np.nan))
            ess[k] = pre if np.isfinite(pre) else float(belief.ess())  # type: ignore[index]
            resampled[k] = bool(getattr(belief, "resampled", False))  # type: ignore[index]
        for (name, _, _), info in zip(updates, infos, strict=True):
            _record(rec, name, t, k, info)
        t_prev = t
        if on_progress is not None and ((k + 1) % every == 0 or k + 1 == T):
            on_progress(k + 1, T)
    runtime = time.perf_counter() - start
    traces = {name: _stack(r) for name, r in rec.items()}
    return FilterResult(
        t=t_out,
        mean=mean,
        cov=cov,
        mean_pred=mean_p,
        cov_pred=cov_p,
        cross=cross,
        traces=traces,
        ess=ess,
        resampled=resampled,
        n_skipped=dict(sched.n_skipped),
        filter_name=type(filt).__name__,
        runtime_s=runtime,
        events=_gaussian_events(sched, jit, rep, spec, sbias, rq)
        if gaussian
        else (reacquire_events(sched, rq, sbias, spec) if spec is not None else ()),
        cov_pred_states=None if pix is None else tuple(int(i) for i in pix),
    )


def _broaden_bias(
    belief: ParticleSet, states: Sequence[int], spec: BiasReacquire, gen: np.random.Generator
) -> ParticleSet:
    """A particle set's bias re-acquisition: each bias state in ``states`` (in order) gets an
    independent ``N(0, spec.variance)`` draw per particle; the weights stay."""
    x = np.array(belief.x, dtype=np.float64, copy=True)
    sd = math.sqrt(spec.variance)
    for b in states:
        x[:, b] += sd * gen.standard_normal(x.shape[0])
    return ParticleSet(x, belief.log_w, ess_pre=belief.ess_pre, resampled=belief.resampled)


def _jump_bias(
    belief: ParticleSet, states: Sequence[int], spec: BiasJump, gen: np.random.Generator
) -> ParticleSet:
    """A particle set's bias jumps after an epoch: in each bias state of ``states`` (in
    order), each particle jumps by ``N(0, spec.variance)`` with probability ``spec.prob``;
    the weights stay."""
    if not states:
        return belief
    x = np.array(belief.x, dtype=np.float64, copy=True)
    sd = math.sqrt(spec.variance)
    for b in states:
        hit = np.asarray(gen.random(x.shape[0]) < spec.prob)
        x[hit, b] += sd * gen.standard_normal(int(hit.sum()))
    return ParticleSet(x, belief.log_w, ess_pre=belief.ess_pre, resampled=belief.resampled)


def _gaussian_events(
    sched: Schedule,
    jit: NDArray[np.float64],
    rep: NDArray[np.bool_],
    spec: BiasReacquire | None,
    sbias: NDArray[np.int64],
    rq: NDArray[np.bool_],
) -> tuple[RunEvent, ...]:
    """A Gaussian run's events: the numerical ones, then its bias re-acquisitions (of the
    updates flagged in ``rq``; ``sbias`` the bias state of each sensor)."""
    ev = numerical_events(sched, jit, rep)
    if spec is None:
        return ev
    return merge_events(ev, reacquire_events(sched, rq, sbias, spec))


_SCALED_CACHE = 4096


def _row_sensor(cache: dict[tuple[str, float], Any], name: str, sensor: Any, rscale: float) -> Any:
    """The sensor of one update: ``sensor`` itself for ``rscale == 1``, else the same sensor
    with its noise variance times ``rscale`` (a measurement's own sigma), kept in ``cache``
    (quality figures repeat; at most :data:`_SCALED_CACHE` entries)."""
    if rscale == 1.0:
        return sensor
    key = (name, rscale)
    out = cache.get(key)
    if out is None:
        if len(cache) >= _SCALED_CACHE:
            cache.clear()
        out = cache[key] = scaled_sensor(sensor, rscale)
    return out


def _record(
    rec: dict[str, dict[str, list[Any]]], name: str, t: float, k: int, info: UpdateInfo
) -> None:
    r = rec.setdefault(
        name, {f: [] for f in ("t", "row", "innovation", "S", "nis", "loglik", "accepted")}
    )
    r["t"].append(t)
    r["row"].append(k)
    r["innovation"].append(info.innovation)
    r["S"].append(info.S)
    r["nis"].append(info.nis)
    r["loglik"].append(info.loglik)
    r["accepted"].append(info.accepted)


def _stack(r: dict[str, list[Any]]) -> SensorTrace:
    return SensorTrace(
        t=np.asarray(r["t"], dtype=np.float64),
        row=np.asarray(r["row"], dtype=np.int64),
        innovation=np.asarray(r["innovation"], dtype=np.float64),
        S=np.asarray(r["S"], dtype=np.float64),
        nis=np.asarray(r["nis"], dtype=np.float64),
        loglik=np.asarray(r["loglik"], dtype=np.float64),
        accepted=np.asarray(r["accepted"], dtype=bool),
    )


# --------------------------------------------------------------------------------------------
# divergence checks and re-initialisation
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class _Outline:
    """What :func:`~roboloc.filters.robust.divergence_hits` reads of a schedule: the epoch
    times, the epochs' update ranges and each update's sensor (not the measured values)."""

    t: np.ndarray
    upd_ptr: np.ndarray
    upd_sensor: np.ndarray
    sensor_names: tuple[str, ...]
    sensor_dims: np.ndarray

    @classmethod
    def of(cls, sched: Schedule) -> _Outline:
        """The outline of ``sched``; the sensor codes in the smallest integer type that
        holds them (the check only compares and indexes with them)."""
        codes = sched.upd_sensor
        small = np.min_scalar_type(max(len(sched.sensor_names) - 1, 0))
        if np.dtype(small).itemsize < codes.dtype.itemsize:
            codes = codes.astype(small)
        return cls(sched.t, sched.upd_ptr, codes, sched.sensor_names, sched.sensor_dims)

    @property
    def n_epochs(self) -> int:
        return int(self.t.shape[0])


def _sub_schedule(sched: Schedule, k1: int) -> Schedule:
    """The schedule of epochs ``k1 ..`` (rows renumbered from 0)."""
    lo = int(sched.upd_ptr[k1])
    return dataclasses.replace(
        sched,
        t=sched.t[k1:],
        epoch_pos=sched.epoch_pos[k1:],
        upd_ptr=sched.upd_ptr[k1:] - lo,
        upd_sensor=sched.upd_sensor[lo:],
        upd_pos=sched.upd_pos[lo:],
        upd_z=sched.upd_z[lo:],
        ctrl_row=sched.ctrl_row[k1:],
        upd_rscale=sched.upd_rscale[lo:],
    )


def _held_control(sched: Schedule, k: int, u0: Any) -> Any:
    """The control input held after epoch ``k`` (the last control at or before it)."""
    rows = sched.ctrl_row[: k + 1]
    hit = np.flatnonzero(rows >= 0)
    return u0 if hit.size == 0 else sched.control(int(rows[hit[-1]])).copy()


def _recent(sched: Schedule, k: int, window: float) -> list[tuple[str, Any]]:
    """``(sensor name, z)`` of the updates of epochs within ``window`` s up to epoch ``k``."""
    t = sched.t
    k0 = int(np.searchsorted(t, float(t[k]) - window, side="left"))
    lo, hi = int(sched.upd_ptr[k0]), int(sched.upd_ptr[k + 1])
    names, dims = sched.sensor_names, sched.sensor_dims
    return [
        (names[s], sched.upd_z[j, : int(dims[s])].copy())
        for j, s in zip(range(lo, hi), sched.upd_sensor[lo:hi].tolist(), strict=True)
    ]


def _cut(res: FilterResult, k: int, g: Gaussian | None) -> FilterResult:
    """Rows 0..k of ``res`` (row k's filtered moments replaced by ``g`` when given)."""
    mean, cov = res.mean[: k + 1].copy(), res.cov[: k + 1].copy()
    if g is not None:
        mean[k], cov[k] = g.mean, g.cov
    traces = {}
    for name, tr in res.traces.items():
        traces[name] = tr.select(tr.row <= k)
    return dataclasses.replace(
        res,
        t=res.t[: k + 1],
        mean=mean,
        cov=cov,
        mean_pred=res.mean_pred[: k + 1],
        cov_pred=res.cov_pred[: k + 1],
        cross=res.cross[: k + 1],
        traces=traces,
        ess=None if res.ess is None else res.ess[: k + 1],
        resampled=None if res.resampled is None else res.resampled[: k + 1],
        events=tuple(e for e in res.events if e.row <= k),
    )


def _merge(pieces: list[tuple[int, FilterResult]], extra: list[RunEvent]) -> FilterResult:
    """One result from consecutive pieces ``(first row, result)`` plus ``extra`` events."""
    if len(pieces) == 1 and not extra:
        return pieces[0][1]
    first = pieces[0][1]
    rs = [r for _, r in pieces]

    def cat(name: str) -> Any:
        return np.concatenate([getattr(r, name) for r in rs], axis=0)

    traces: dict[str, dict[str, list[Any]]] = {}
    for off, r in pieces:
        for name, tr in r.traces.items():
            d = traces.setdefault(name, {f: [] for f in _TRACE_FIELDS})
            for f in _TRACE_FIELDS:
                v = getattr(tr, f)
                d[f].append(v + off if f == "row" else v)
    merged = {
        name: SensorTrace(**{f: np.concatenate(d[f], axis=0) for f in _TRACE_FIELDS})
        for name, d in traces.items()
    }
    events = [
        dataclasses.replace(e, row=e.row + off) for off, r in pieces for e in r.events
    ] + list(extra)
    order = {"numerical": 0, "covariance_floor": 0, "weight_collapse": 0}
    events.sort(key=lambda e: (e.row, order.get(e.kind, 1 if e.kind == "divergence" else 2)))
    return dataclasses.replace(
        first,
        t=cat("t"),
        mean=cat("mean"),
        cov=cat("cov"),
        mean_pred=cat("mean_pred"),
        cov_pred=cat("cov_pred"),
        cross=cat("cross"),
        traces=merged,
        ess=None if first.ess is None else cat("ess"),
        resampled=None if first.resampled is None else cat("resampled"),
        runtime_s=float(sum(r.runtime_s for r in rs)),
        events=tuple(events),
    )


_TRACE_FIELDS = ("t", "row", "innovation", "S", "nis", "loglik", "accepted")
_MAX_WARNINGS = 3


def _warn(
    events: list[RunEvent], t: float, k: int, why: str, note: str, level: int = logging.WARNING
) -> None:
    """Log the first :data:`_MAX_WARNINGS` divergences of a run (all are in the events);
    an inconsistency that is not a lost track (a soft NIS hit) at ``level`` INFO."""
    n = sum(1 for e in events if e.kind in ("divergence", "inconsistency"))
    if n <= _MAX_WARNINGS:
        log.log(level, "divergence at t=%.3f s (epoch %d): %s; %s", t, k, why, note)
    if n == _MAX_WARNINGS:
        log.log(level, "further divergences of this run are in FilterResult.events only")


def _monitored(
    res: FilterResult,
    sched: Schedule | _Outline,
    check: DivergenceCheck,
    reinit: Reinit | None,
    segment: Any,
    u0: Any,
    n: int,
    full: Callable[[], Schedule] | None = None,
) -> FilterResult:
    """Apply ``check`` to a run; re-initialise with ``reinit`` (restarting the run after the
    epoch of the divergence) at most :data:`MAX_RECOVERIES` times. ``sched`` may be the
    run's :class:`_Outline`; ``full()`` then gives the whole schedule when a
    re-initialisation needs it."""
    whole: list[Schedule] = [sched] if isinstance(sched, Schedule) else []

    def schedule() -> Schedule:
        if not whole:
            if full is None:  # pragma: no cover - run_filter passes it with an outline
                raise ConfigError("divergence check: the run's schedule is not available")
            whole.append(full())
        return whole[0]

    thr = check.thresholds(int(np.max(sched.sensor_dims, initial=1)))
    pieces: list[tuple[int, FilterResult]] = []
    extra: list[RunEvent] = []
    off, sub, cur, n_rec = 0, sched, res, 0
    while True:
        restart: tuple[int, Gaussian] | None = None
        for k, why, hard in divergence_hits(cur, sub, check, thr):
            kg = off + k
            t = float(sched.t[kg])
            g = None
            if not hard:
                note = (
                    "inconsistent, reported only (mean NIS per dof below reinit_nis "
                    f"{check.reinit_nis:g})"
                )
                extra.append(RunEvent("inconsistency", t, kg, f"{why}; {note}"))
                _warn(extra, t, kg, why, note, logging.INFO)
                continue
            if reinit is not None and n_rec < MAX_RECOVERIES:
                recent = _recent(schedule(), kg, float(check.reinit_window))
                g = reinit(t, recent)
                if g is not None and (g.dim != n or not np.all(np.isfinite(g.cov))):
                    raise ConfigError(
                        f"reinit: expected a finite Gaussian of dimension {n} at t={t:.6f} s, "
                        f"got dimension {g.dim}"
                    )
            if g is None:
                note = (
                    "reported only (no reinit)"
                    if reinit is None
                    else "not recovered (reinit found no fix)"
                    if n_rec < MAX_RECOVERIES
                    else f"not recovered ({MAX_RECOVERIES} re-initialisations already)"
                )
                extra.append(RunEvent("divergence", t, kg, f"{why}; {note}"))
                _warn(extra, t, kg, why, note)
                continue
            extra.append(RunEvent("divergence", t, kg, why))
            sd = float(np.sqrt(np.trace(g.cov)))
            extra.append(
                RunEvent(
                    "recovery",
                    t,
                    kg,
                    f"re-initialised from {len(recent)} measurements of the last "
                    f"{float(check.reinit_window):g} s (state sd {sd:.3g})",
                )
            )
            _warn(extra, t, kg, why, "re-initialised")
            restart = (k, g)
            break
        if restart is None:
            pieces.append((off, cur))
            break
        k, g = restart
        n_rec += 1
        pieces.append((off, _cut(cur, k, g)))
        kg = off + k
        if kg + 1 >= sched.n_epochs:
            break
        sub = _sub_schedule(schedule(), kg + 1)
        cur = segment(sub, g, float(sched.t[kg]), _held_control(schedule(), kg, u0))
        off = kg + 1
    return _merge(pieces, extra)
