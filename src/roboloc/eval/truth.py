"""Honest yardsticks: the performance bound of a log from its TRUE generative model.

A simulated log folder holds ``truth_model.json`` (written by ``roboloc simulate``; format in
docs/log_format.md): the sensors with their true noise families, per-anchor biases, which
anchor-epochs were NLOS, the motion model a bound should use and the prior. The PCRLB computed
from it does not move when an estimator's configured noise changes (issue 10).

:func:`true_model` reads the stored model; :func:`bound_model_for` picks the model the bound is
computed under and says which bound it is:

- every selected sensor Gaussian and unbiased: the PCRLB of the true model (:data:`LABEL_TRUE`);
- a Gaussian with a known bias: the same bound, the bias treated as known (:data:`Q_BIAS`);
- Student-t, mixture or Gamma noise: for additive noise independent of the state the
  measurement term of the PCRLB is E[H' I_e H] with I_e the location Fisher information of the
  noise density, so the noise is replaced by the Gaussian of equal Fisher information
  (:data:`Q_FISHER`; Student-t: I = (nu + 1) / ((nu + 3) s^2); mixture: by quadrature);
- NLOS epochs: by default (:func:`true_bound` with ``nlos="fisher"``) each blocked
  anchor-epoch gets the Fisher information of its actual error, noise + constant obstacle
  delay + Gamma extra path (TDOA: +- the two links' extras), by quadrature of the convolved
  density (:func:`fisher_of_sum`; :data:`Q_NLOS_FISHER`); with ``nlos="los"`` the blocked links
  keep their line-of-sight information (:data:`Q_NLOS`): more information than they have, so a
  looser lower bound (but the one fixed model :func:`bound_model_for` returns);
- the trajectory is a planned path: the motion is a constant-velocity model with the PSD
  fitted to the path (:data:`Q_MOTION`); when the run used the IMU of a 2-D log, the bound's
  motion is instead the planar inertial model driven by the log's IMU readings (true biases
  and scale factors removed) with the true IMU noise as its process noise -- the actual
  generative process of an IMU-propagated state (:data:`Q_MOTION_IMU`; a bias random walk is
  left out, :data:`Q_IMU_WALK`);
- when the run used the IMU of a 3-D log: the 3-D strapdown model
  (:class:`~roboloc.models.inertial3d.Inertial3D`, local attitude error) driven by the IMU
  readings with the true IMU noise, bias states as in 2-D (:data:`Q_MOTION_IMU3D`,
  :data:`Q_MOTION_IMU3D_BIAS`);
- the prior is the truth's, except what the run gave the filter (:class:`GivenPrior`,
  :func:`given_prior` of what ``run.toml`` records): a given start heading and the filter's
  prior means of its bias states, quantities the scenario fixes on every seed, get the prior
  d d' + floor^2 about the filter's mean, d its actual error (:func:`_fixed_prior`,
  :data:`Q_FIXED_PRIOR`); a given roll / pitch sd is the 3-D tilt prior;
- log sensors the bound's state cannot hold (IMU, odometry): :data:`Q_WITHOUT`.

On a recorded log (no ``truth_model.json``) the bound is computed only under an explicitly given
noise model (:data:`LABEL_GIVEN`) or left out with :data:`REASON_NO_TRUTH`.

:func:`pcrlb_for_estimate` is the one call ``roboloc evaluate`` makes: the bound at the run's
result times, embedded in the estimate's state (position block; NaN elsewhere), and its label.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roboloc.core.model import StateSpaceModel
from roboloc.core.stream import Stream
from roboloc.errors import ConfigError, DataError
from roboloc.eval.association import interpolate_states
from roboloc.eval.bounds import (
    Epoch,
    _bound_specs,
    _pcrlb_compiled,
    epoch_schedule,
    pcrlb,
    pcrlb_for_run,
    run_schedule,
)
from roboloc.io.log import Log, read_log
from roboloc.io.modelspec import StoredModel, model_from_dict, read_model
from roboloc.models.imu import InertialPlanar, InertialPlanarBias
from roboloc.models.noise import Gaussian1D, GaussianMixture2, Nlos, StudentT, noise_from_dict

__all__ = [
    "HEADING_GIVEN_BELOW",
    "LABEL_GIVEN",
    "LABEL_TRUE",
    "Q_BIAS",
    "Q_BIAS_STATES",
    "Q_FISHER",
    "Q_FIXED_PRIOR",
    "Q_IMU_WALK",
    "Q_MOTION",
    "Q_MOTION_IMU",
    "Q_MOTION_IMU3D",
    "Q_MOTION_IMU3D_BIAS",
    "Q_MOTION_IMU_BIAS",
    "Q_NLOS",
    "Q_NLOS_FISHER",
    "Q_WITHOUT",
    "REASON_NO_TRUTH",
    "TRUTH_FILE",
    "TRUTH_FORMAT",
    "GivenPrior",
    "TrueBound",
    "bound_model_for",
    "fisher_equivalent",
    "fisher_information",
    "fisher_of_sum",
    "given_prior",
    "pcrlb_for_estimate",
    "read_truth",
    "true_bound",
    "true_model",
]

Array = NDArray[np.float64]

TRUTH_FILE = "truth_model.json"
TRUTH_FORMAT = "roboloc.truth/1"

LABEL_TRUE = "PCRLB of the log's true model"
LABEL_GIVEN = "PCRLB under the given noise model (not the log's true model)"
Q_BIAS = "sensor biases treated as known"
Q_BIAS_STATES = (
    "range / TDOA biases unknown: one bias state per anchor / pair, constant between the "
    "steps of its true bias path (NLOS onsets and ends) and at each step given the step's "
    "square as variance, prior N(0, s^2) moment-matched to the anchors; the PCRLB of this "
    "stated Gaussian-equivalent model"
)
Q_BIAS_WALK = (
    "range / TDOA biases unknown: one bias state per anchor / pair, a random walk at the "
    "maximum-likelihood rate of its true bias path (NLOS onsets as a Gaussian walk, which "
    "an estimator that tracks the steps can beat), prior N(0, s^2) moment-matched to the "
    "anchors; the PCRLB of this stated Gaussian-equivalent model"
)
Q_BIAS_OTHER = "the offsets of {names} treated as known"
Q_FISHER = "non-Gaussian noise as the Gaussian of equal Fisher information"
Q_NLOS = "NLOS links at line-of-sight information (a looser bound)"
Q_NLOS_FISHER = (
    "NLOS anchor-epochs with the Fisher information of their noise plus the random NLOS delay"
)
Q_MOTION = "motion: constant velocity fitted to the planned path"
Q_MOTION_IMU = (
    "motion: planar inertial driven by the log's IMU readings with the true IMU noise "
    "(biases and scale factors known)"
)
Q_IMU_WALK = "IMU bias random walk ignored (a looser bound)"
Q_MOTION_IMU_BIAS = (
    "motion: planar inertial driven by the log's IMU readings with the true IMU noise, "
    "accelerometer / gyro biases unknown (bias states with the true walk, prior N(0, s^2) "
    "moment-matched to the true biases; scale factors known)"
)
Q_MOTION_IMU3D = (
    "motion: 3-D strapdown inertial driven by the log's IMU readings with the true IMU noise "
    "(biases and scale factors known; start tilt prior: the run's prior.attitude_sigma)"
)
Q_MOTION_IMU3D_BIAS = (
    "motion: 3-D strapdown inertial driven by the log's IMU readings with the true IMU noise, "
    "accelerometer / gyro biases unknown (bias states with the true walk, prior N(0, s^2) "
    "moment-matched to the true biases; scale factors known; start tilt prior: the run's "
    "prior.attitude_sigma)"
)
Q_FIXED_PRIOR = (
    "the quantities the scenario fixes and the run gave a prior mean for ({names}): prior "
    "d d' + floor^2 about that mean, d its actual error (the LMMSE of a fixed truth)"
)
Q_WITHOUT = "without {kinds} (an estimator using them may go below it)"
REASON_NO_TRUTH = (
    "no bound: the log has no truth_model.json (recorded data) and no noise model was given"
)

_MODEL_ONLY_KINDS = ("uwb_range", "uwb_tdoa", "qr", "rssi", "baro")


def _folder(source: str | os.PathLike[str] | Log) -> Path | None:
    if isinstance(source, Log):
        d = source.meta.get("log_dir")
        return None if d is None else Path(str(d))
    return Path(source)


def read_truth(source: str | os.PathLike[str] | Log | Mapping[str, Any]) -> dict[str, Any] | None:
    """The ``truth_model.json`` dict of a log folder (or a dict already read), None if absent.

    A :class:`~roboloc.io.log.Log` object carries no folder unless ``meta["log_dir"]`` names
    it; pass the folder.

    Raises
    ------
    DataError
        The file exists but is not a truth model (wrong ``format``); a Log whose meta names a
        truth model but carries no folder.
    """
    if isinstance(source, Mapping):
        d: dict[str, Any] | None = dict(source)
        where = "truth model"
    else:
        folder = _folder(source)
        if folder is None:
            assert isinstance(source, Log)
            if "truth_model" in source.meta:
                raise DataError(
                    f"log (scenario {source.meta.get('scenario')!r}): meta names "
                    f"{source.meta['truth_model']!r} but a Log object carries no folder; pass the "
                    "log folder (or the dict from roboloc.sim.simulate_with_truth)"
                )
            return None
        p = folder / TRUTH_FILE
        if not p.is_file():
            return None
        d = read_model(p)
        where = str(p)
    assert d is not None
    if d.get("format") != TRUTH_FORMAT:
        raise DataError(
            f"{where}: key 'format': expected {TRUTH_FORMAT!r}, got {d.get('format')!r}"
        )
    if "model" not in d:
        raise DataError(f"{where}: missing key 'model'")
    return d


def true_model(source: str | os.PathLike[str] | Log | Mapping[str, Any]) -> StoredModel | None:
    """The log's true generative model (sensors with their true noise, motion, prior), or None
    when the log has none (recorded data)."""
    d = read_truth(source)
    if d is None:
        return None
    return model_from_dict(d["model"], where=f"{TRUTH_FILE}: model")


# --------------------------------------------------------------------------------------------
# Fisher information of a scalar noise family


def _mixture_fisher(n: GaussianMixture2) -> float:
    comps = [
        (1.0 - n.weight2, n.sigma1, n.bias1),
        (n.weight2, n.sigma2, n.bias2),
    ]
    comps = [c for c in comps if c[0] > 0.0]
    lo = min(b - 12.0 * s for _, s, b in comps)
    hi = max(b + 12.0 * s for _, s, b in comps)
    smin = min(s for _, s, _ in comps)
    m = int(min(max(20001, 40.0 * (hi - lo) / smin), 400001))
    e = np.linspace(lo, hi, m)
    p = np.zeros_like(e)
    dp = np.zeros_like(e)
    for w, s, b in comps:
        g = w * np.exp(-0.5 * ((e - b) / s) ** 2) / (s * math.sqrt(2.0 * math.pi))
        p += g
        dp += -g * (e - b) / s**2
    ok = p > 1e-300
    f = np.where(ok, dp**2 / np.where(ok, p, 1.0), 0.0)
    return float(np.trapezoid(f, e))


def fisher_information(noise: Any) -> float:
    """Location Fisher information I = E[(d/de log p(e))^2] of a scalar noise family (1/unit^2).

    Gaussian: 1/sigma^2; Student-t: (nu + 1) / ((nu + 3) scale^2); Gamma (``Nlos``, shape k):
    1 / (theta^2 (k - 2)) for k > 2, else ``inf`` (the density does not vanish smoothly at 0:
    no regular bound); two-component mixture: by quadrature.

    Raises
    ------
    ConfigError
        A family without a location Fisher information (e.g. ``Dropout``).
    """
    if isinstance(noise, Gaussian1D):
        return 1.0 / noise.sigma**2
    if isinstance(noise, StudentT):
        return (noise.nu + 1.0) / ((noise.nu + 3.0) * noise.scale**2)
    if isinstance(noise, Nlos):
        k, th = noise.shape_k, noise.scale_theta
        return 1.0 / (th**2 * (k - 2.0)) if k > 2.0 else math.inf
    if isinstance(noise, GaussianMixture2):
        return _mixture_fisher(noise)
    raise ConfigError(
        f"noise: a {type(noise).__name__} has no location Fisher information; expected a "
        "gaussian, student_t, nlos or gaussian_mixture family"
    )


def fisher_equivalent(noise: Any) -> Gaussian1D:
    """The Gaussian with the same mean and the same Fisher information as ``noise``.

    Raises
    ------
    ConfigError
        Infinite Fisher information (no regular bound), naming the family.
    """
    info = fisher_information(noise)
    if not math.isfinite(info) or info <= 0.0:
        raise ConfigError(
            f"noise: the {noise.family} family {noise.to_dict()} has Fisher information {info}; "
            "the PCRLB is not defined for it"
        )
    return Gaussian1D(sigma=1.0 / math.sqrt(info), bias=float(noise.mean))


def _grid_pdf(fam: Any, e: Array) -> Array:
    return np.exp(np.asarray(fam.logpdf(e), dtype=np.float64))


def fisher_of_sum(terms: Iterable[tuple[float, Any]]) -> float:
    """Location Fisher information of ``sum_i sign_i * e_i``, e_i independent noise families.

    The density of the sum is the convolution of the (reflected, for sign -1) densities on a
    common grid (step = smallest scale / 60, span +-14 sd about each mean); I = int p'^2 / p by
    finite differences and the trapezoid rule. Used for an NLOS link: Gaussian noise + a
    Gamma extra path (``Nlos``); a Gaussian term makes the sum smooth, so I is finite.

    Parameters
    ----------
    terms : iterable of (sign, family)
        sign +1 or -1 and a family with ``logpdf``, ``mean`` and ``var``.
    """
    ts = [(float(sg), f) for sg, f in terms]
    if len(ts) == 1 and ts[0][1].family != "nlos":
        return fisher_information(ts[0][1])
    sds = [math.sqrt(f.var) for _, f in ts]
    h = min(sds) / 60.0
    dens: list[Array] = []
    for (sg, f), sd in zip(ts, sds, strict=True):
        lo = f.mean - 14.0 * sd
        if f.family == "nlos":
            lo = 0.0
        hi = f.mean + 14.0 * sd
        m = int(np.ceil((hi - lo) / h)) + 1
        e = lo + h * np.arange(m)
        p = _grid_pdf(f, e)
        if f.family == "nlos" and f.shape_k <= 1.0:
            p[0] = _grid_pdf(f, np.array([0.5 * h]))[0]  # integrable spike at 0
        p = p / (np.sum(p) * h)
        dens.append(p if sg > 0 else p[::-1])
    p = dens[0]
    for q in dens[1:]:
        p = np.convolve(p, q) * h
    dp = np.gradient(p, h)
    ok = p > 1e-300 * max(float(np.max(p)), 1e-300)
    f = np.where(ok, dp**2 / np.where(ok, p, 1.0), 0.0)
    return float(np.trapezoid(f, dx=h))


# --------------------------------------------------------------------------------------------
# choosing the bound


def _kind(name: str) -> str:
    return name.split("/", 1)[0]


def _select(names: Iterable[str], used: Iterable[str] | None) -> list[str]:
    names = list(names)
    if used is None:
        return names
    want = {str(u) for u in used}
    return [n for n in names if n in want or _kind(n) in want]


def bound_model_for(
    log: str | os.PathLike[str] | Log | Mapping[str, Any],
    sensors_used: Iterable[str] | None = None,
    *,
    noise_model: StoredModel | None = None,
) -> tuple[StateSpaceModel | None, str]:
    """The model the PCRLB of ``log`` is computed under, and which bound it is.

    Parameters
    ----------
    log : log folder, Log or truth-model dict
    sensors_used : iterable of str, optional
        Sensor kinds (``"uwb_range"``) or names (``"uwb_range/A1"``) the estimator used;
        default every sensor of the true model.
    noise_model : StoredModel, optional
        Used only when the log has no true model (recorded data): the bound is then computed
        under this model and labelled :data:`LABEL_GIVEN`.

    Returns
    -------
    model : StateSpaceModel or None
        None when there is no bound; the label is then the one-line reason.
    label : str
        :data:`LABEL_TRUE` with its qualifiers in parentheses, e.g.
        ``"PCRLB of the log's true model (sensor biases treated as known; ...)"``.
    """
    truth = read_truth(log)
    if truth is None:
        if noise_model is None:
            return None, REASON_NO_TRUTH
        names = _select(noise_model.model.sensors, sensors_used)
        m = noise_model.model
        return StateSpaceModel(m.motion, {k: m.sensors[k] for k in names}, m.controls), LABEL_GIVEN
    stored = model_from_dict(truth["model"], where=f"{TRUTH_FILE}: model")
    names = _select(stored.model.sensors, sensors_used)
    if not names:
        used = sorted(sensors_used) if sensors_used is not None else []
        return None, (
            f"no bound: none of the sensors {used} is a position sensor of the true model "
            f"(it has {sorted(stored.model.sensors)})"
        )
    quals: list[str] = []
    sensors: dict[str, Any] = {}
    biased = fisher = False
    for nm in names:
        s = stored.model.sensors[nm]
        fam = getattr(s, "noise", None)
        if fam is None:  # PositionFix: Gaussian, unbiased by construction
            sensors[nm] = s
            continue
        if not isinstance(fam, Gaussian1D):
            try:
                eq = fisher_equivalent(fam)
            except ConfigError as exc:
                return None, f"no bound: sensor {nm}: {exc}"
            sensors[nm] = dataclasses.replace(s, noise=eq)
            fisher = True
        else:
            sensors[nm] = s
        if float(fam.mean) != 0.0:
            biased = True
    if fisher:
        quals.append(Q_FISHER)
    if biased:
        quals.append(Q_BIAS)
    kinds_used = {_kind(n) for n in names}
    sens_info = truth.get("sensors", {})
    nlos = any(
        int(a.get("nlos_epochs", 0)) > 0
        for k, e in sens_info.items()
        if k in kinds_used
        for a in dict(e.get("per_anchor", {})).values()
    )
    if nlos:
        quals.append(Q_NLOS)
    if truth.get("motion", {}).get("bound_motion") == "fitted":
        quals.append(Q_MOTION)
    want = None if sensors_used is None else {_kind(str(u)) for u in sensors_used}
    left = sorted(
        k
        for k, e in sens_info.items()
        if not e.get("in_bound_model", k in _MODEL_ONLY_KINDS) and (want is None or k in want)
    )
    if left:
        quals.append(Q_WITHOUT.format(kinds=", ".join(left)))
    label = LABEL_TRUE + (f" ({'; '.join(quals)})" if quals else "")
    return StateSpaceModel(stored.model.motion, sensors, frozenset()), label


# --------------------------------------------------------------------------------------------
# the bound along the true trajectory


@dataclass(frozen=True, eq=False)
class TrueBound:
    """The true-model PCRLB of a run.

    Attributes
    ----------
    t : ndarray, shape (T,)
        Epoch times of the bound (the run's epochs with a bound sensor), s.
    bound : ndarray, shape (T, n, n)
        Bound on the filtered covariance of the bound's state (``state_names``).
    state_names : tuple of str
    label : str
        Which bound it is (:func:`bound_model_for`).
    prior_cov : ndarray, shape (n, n)
        The true model's prior covariance (at ``t0``).
    motion : MotionModel or None
        The bound's motion model, to predict the bound to times between epochs.
    t0 : float or None
        Time of the prior, s.
    """

    t: Array
    bound: Array
    state_names: tuple[str, ...]
    label: str
    prior_cov: Array
    motion: Any = None
    t0: float | None = None

    @property
    def dims(self) -> int:
        """Position dimension: the leading ``x, y[, z]`` of ``state_names`` (else half the
        state, the [position, velocity] layout)."""
        d = 0
        for nm in self.state_names:
            if nm not in ("x", "y", "z")[d : d + 1]:
                break
            d += 1
        return d if d else len(self.state_names) // 2

    def position_at(self, times: ArrayLike) -> Array:
        """Position block of the bound at ``times``, shape (N, d, d).

        The bound of the last epoch at or before each time, predicted to it through the
        motion model (B(t) = F B_k F' + Q(t - t_k): the PCRLB at t given the measurements up
        to t_k, exact for the linear constant-velocity bound motion); before the first epoch
        the prior predicted from ``t0``. Without a motion model the epoch's bound is held
        (a lower value, so still a lower bound).
        """
        tq = np.asarray(times, dtype=np.float64)
        d = self.dims
        tol = 1e-9 * max(1.0, float(np.max(np.abs(tq)))) if tq.size else 0.0
        k = np.searchsorted(self.t, tq + tol, side="right") - 1
        n = self.bound.shape[1]
        base = np.empty((tq.size, n, n))
        ok = k >= 0
        base[ok] = self.bound[k[ok]]
        base[~ok] = self.prior_cov
        t_from = np.where(ok, self.t[np.maximum(k, 0)], self.t[0] if self.t0 is None else self.t0)
        dt = np.maximum(tq - t_from, 0.0)
        if self.motion is not None:
            dtr = np.round(dt, 9)
            for v in np.unique(dtr):
                if v <= 0.0:
                    continue
                sel = dtr == v
                F = np.asarray(self.motion.F(None, None, float(v)), dtype=np.float64)
                Q = np.asarray(self.motion.Q(None, None, float(v)), dtype=np.float64)
                base[sel] = np.einsum("ij,kjl,ml->kim", F, base[sel], F) + Q
        return np.ascontiguousarray(base[:, :d, :d])


def _true_states(lg: Log, dims: int) -> tuple[Array, Array]:
    """(t, [position, velocity]) from ``truth_clean`` (else ``truth``); velocity by central
    differences of the position."""
    tab = lg.tables.get("truth_clean")
    if tab is None or len(tab) == 0:
        tab = lg.truth
    t = np.asarray(tab["t"], dtype=np.float64)
    cols = ("x", "y", "z")[:dims]
    p = np.column_stack([np.asarray(tab[c], dtype=np.float64) for c in cols])
    v = np.gradient(p, t, axis=0) if t.size >= 2 else np.zeros_like(p)
    return t, np.hstack([p, v])


def _blocked_intervals(
    truth: Mapping[str, Any], kind: str, te: Array
) -> dict[str, list[tuple[NDArray[np.bool_], float]]]:
    """anchor -> (epochs of ``te`` inside it, obstacle extra path m) per stored NLOS interval
    (``sensors.KIND.per_anchor.*.nlos_intervals_s``; an interval without its extra: 0)."""
    per = dict(dict(truth.get("sensors", {})).get(kind, {}).get("per_anchor", {}))
    tol = 1e-9 * max(1.0, float(np.max(np.abs(te)))) if te.size else 0.0
    return {
        str(a): [
            (
                (te >= float(iv[0]) - tol) & (te <= float(iv[1]) + tol),
                float(iv[2]) if len(iv) > 2 else 0.0,
            )
            for iv in e.get("nlos_intervals_s", [])
        ]
        for a, e in per.items()
    }


def _nlos_masks(truth: Mapping[str, Any], kind: str, te: Array) -> dict[str, Array]:
    """anchor -> whether its link is NLOS at each epoch time ``te`` (from the stored intervals)."""
    out: dict[str, Array] = {}
    for a, ivs in _blocked_intervals(truth, kind, te).items():
        m = np.zeros(te.size, dtype=bool)
        for hit, _ in ivs:
            m |= hit
        out[a] = m
    return out


def _nlos_schedule(
    truth: Mapping[str, Any], true_sensors: Mapping[str, Any], eps: list[Epoch]
) -> tuple[list[Epoch], int]:
    """The schedule with every NLOS anchor-epoch's sensor given its Fisher-equivalent noise;
    and the number of updates so changed."""
    te = np.array([e.t for e in eps])
    masks = {k: _nlos_masks(truth, k, te) for k in ("uwb_range", "uwb_tdoa")}
    fams: dict[str, Any] = {}
    for k in ("uwb_range", "uwb_tdoa"):
        nl = dict(truth.get("sensors", {})).get(k, {}).get("nlos")
        fams[k] = None if nl is None else noise_from_dict(nl, where=f"{TRUTH_FILE}: {k}.nlos")
    cache: dict[tuple[str, bool, bool], Any] = {}
    changed = 0
    out: list[Epoch] = []
    for i, ep in enumerate(eps):
        ups = []
        for name, sensor, z in ep.updates:
            kind = _kind(name)
            if kind not in masks or fams[kind] is None:
                ups.append((name, sensor, z))
                continue
            ids = name.split("/", 1)[1].split("-")
            if kind == "uwb_range":
                blk_b, blk_r = bool(masks[kind].get(ids[0], np.zeros(te.size, bool))[i]), False
            else:
                ref, b = ids[0], ids[-1]
                mk = masks[kind]
                blk_b = bool(mk[b][i]) if b in mk else False
                blk_r = bool(mk[ref][i]) if ref in mk else False
            if not (blk_b or blk_r):
                ups.append((name, sensor, z))
                continue
            key = (name, blk_b, blk_r)
            if key not in cache:
                cache[key] = _nlos_equivalent(
                    sensor, true_sensors[name].noise, fams[kind], blk_b, blk_r
                )
            ups.append((name, cache[key], z))
            changed += 1
        out.append(Epoch(ep.t, ep.dt, ep.u, ups))
    return out, changed


def _nlos_equivalent(
    sensor: Any, true_noise: Any, nlos_fam: Any, blocked_b: bool, blocked_r: bool
) -> Any:
    """``sensor`` with the Gaussian of equal Fisher information for an NLOS-blocked epoch:
    the true noise plus the random NLOS excess on the ranged (``blocked_b``) and minus it on
    the reference (``blocked_r``, TDOA) link; the mean stays the sensor's."""
    terms: list[tuple[float, Any]] = [(1.0, true_noise)]
    if blocked_b:
        terms.append((1.0, nlos_fam))
    if blocked_r:
        terms.append((-1.0, nlos_fam))
    info = fisher_of_sum(terms)
    eq = Gaussian1D(sigma=1.0 / math.sqrt(info), bias=float(sensor.noise.mean))
    return dataclasses.replace(sensor, noise=eq)


def _imu_parts(
    truth: Mapping[str, Any],
    lg: Log,
    model: StateSpaceModel,
    prior_cov: Array,
    imu_bias: bool = False,
    given: GivenPrior | None = None,
) -> tuple[StateSpaceModel, Array, tuple[Array, Array], bool, Array | None]:
    """The IMU-driven bound model, its prior, the IMU controls (t (K,), u (K, 3)), whether a
    bias walk was ignored, and the bias states' true values (None without bias states).

    Without ``imu_bias`` (or when the true IMU has neither a bias nor a bias walk): state
    [x, y, vx, vy, yaw], the controls with the true biases and scales removed (the biases
    known). With it: :class:`~roboloc.models.imu.InertialPlanarBias`, state
    [x, y, vx, vy, yaw, bax, bay, bgz] with the true bias walks, the controls with only the
    scales removed, and the bias prior N(0, s^2) with s the RMS of the true x / y
    accelerometer biases (floor 0.005 m/s^2) and |gyro z bias| (floor 1e-4 rad/s). The
    heading prior: :func:`_heading_var` (the run's given heading, else the truth's).
    """
    e = dict(truth["sensors"]["imu"])
    o = dict(e.get("options", {}))
    ab = list(o.get("accel_bias", (0.0, 0.0, 0.0)))
    gb = list(o.get("gyro_bias", (0.0, 0.0, 0.0)))
    asc = list(o.get("accel_scale", (1.0, 1.0, 1.0)))
    gsc = list(o.get("gyro_scale", (1.0, 1.0, 1.0)))
    wa = float(o.get("accel_bias_walk", 0.0))
    wg = float(o.get("gyro_bias_walk", 0.0))
    states = imu_bias and (any(float(v) != 0.0 for v in (ab[0], ab[1], gb[2])) or wa or wg)
    tab = lg.tables["imu"]
    raw = [np.asarray(tab[c], dtype=np.float64) for c in ("ax", "ay", "gz")]
    sa, sg, rate = float(o["accel_sigma"]), float(o["gyro_sigma"]), float(e["rate_hz"])
    yaw_var = _heading_var(truth, given)
    t = np.asarray(tab["t"], dtype=np.float64)
    if states:
        mot: Any = InertialPlanarBias(sa, sg, rate, wa, wg)
        u = np.column_stack([raw[0] / asc[0], raw[1] / asc[1], raw[2] / gsc[2]])
        b_true = np.array([ab[0] / asc[0], ab[1] / asc[1], gb[2] / gsc[2]])
        n = 8
    else:
        mot = InertialPlanar(sa, sg, rate)
        u = np.column_stack(
            [(raw[0] - ab[0]) / asc[0], (raw[1] - ab[1]) / asc[1], (raw[2] - gb[2]) / gsc[2]]
        )
        b_true = None
        n = 5
    sens = {k: dataclasses.replace(v, state_dim=n) for k, v in model.sensors.items()}
    P0 = np.zeros((n, n))
    P0[:4, :4] = prior_cov
    P0[4, 4] = yaw_var
    if states:
        sa0 = max(math.sqrt(0.5 * (ab[0] ** 2 + ab[1] ** 2)), _ACCEL_BIAS_SD_FLOOR)
        P0[5, 5] = P0[6, 6] = sa0**2
        P0[7, 7] = max(abs(float(gb[2])), _GYRO_BIAS_SD_FLOOR) ** 2
    walk = not states and (wa > 0.0 or wg > 0.0)
    return StateSpaceModel(mot, sens, frozenset({"imu"})), P0, (t, u), walk, b_true


HEADING_GIVEN_BELOW = 1.5
"""rad: a run's ``prior.heading_sigma`` below this is a start heading the experimenter gave the
filter (a dock), which the bound shares; at or above it the heading is unknown and the bound
keeps the truth's. Equal to :data:`roboloc.pipeline.prior.HEADING_UNKNOWN` (eval does not
import the pipeline; ``tests/test_truth_prior.py`` checks that they agree)."""


@dataclass(frozen=True)
class GivenPrior:
    """Prior information the run gave the estimator, which the bound must share.

    Read from what the run recorded (``run.toml``: the configuration's ``[prior]`` and the
    resolved prior mean / sd per state; :func:`given_prior`). The bound comes from the true
    model, but a start heading given to the filter (a dock) and the prior means of its
    bias states are part of the problem statement (:func:`_fixed_prior`). The filter's noise
    settings (R, Q) are never read.

    Attributes
    ----------
    heading : float or None
        The given start heading (rad), when ``prior.heading_sigma`` says it is known.
    heading_sd : float or None
        Its sd (rad); None: not given (the truth's heading prior is used).
    attitude_sd : float or None
        sd of the start roll / pitch (rad) about the levelled attitude (3-D inertial runs);
        None: not given (the truth's heading sd, its placement accuracy, is used).
    means, sds : mapping state name -> float
        The filter's prior mean and sd of each state (``bax``, ``bgz``, ``b_A1`` ...); empty
        when the run did not record them.
    assumed : mapping str -> float
        The range / TDOA bias (m) the run's configuration assumes where the filter carries no
        bias state: ``"uwb_range"`` (the kind's ``bias``) and ``"uwb_range/A1"`` (a per-anchor
        or per-pair override). A filter without a bias state takes that value as known, a
        prior mean with no spread, so the bound gives it the same prior about it as a filter
        whose bias state starts there (:func:`_range_fixed`): one bound per log, whatever
        the filter.
    unknown : frozenset of str
        Kinds whose biases came from a noise file (not recorded here): no assumed value.
    """

    heading: float | None = None
    heading_sd: float | None = None
    attitude_sd: float | None = None
    means: Mapping[str, float] = dataclasses.field(default_factory=dict)
    sds: Mapping[str, float] = dataclasses.field(default_factory=dict)
    assumed: Mapping[str, float] = dataclasses.field(default_factory=dict)
    unknown: frozenset[str] = frozenset()

    def assumed_bias(self, kind: str, ident: str) -> float | None:
        """The bias the run assumes for ``kind`` / ``ident`` (None: not known here)."""
        if kind in self.unknown:
            return None
        v = self.assumed.get(f"{kind}/{ident}", self.assumed.get(kind))
        return None if v is None else float(v)


def _positive_sd(v: Any, key: str) -> float:
    x = float(v)
    if not (math.isfinite(x) and x > 0.0):
        raise ConfigError(f"run config: key {key!r}: expected a finite sd > 0, got {v!r}")
    return x


def given_prior(
    config: Mapping[str, Any] | None,
    resolved: Mapping[str, Any] | None = None,
    state_names: Iterable[str] | None = None,
) -> GivenPrior:
    """The :class:`GivenPrior` of a run: its configuration dict (``Estimate.config``,
    ``run.toml``'s ``[config]``), and optionally its ``resolved`` dict (``prior_mean``,
    ``prior_std``) with the ``state_names`` they are over.

    ``prior.heading_sigma`` counts as given when below :data:`HEADING_GIVEN_BELOW` (the
    default ~pi means unknown); ``prior.attitude_sigma`` whenever present.

    Raises
    ------
    ConfigError
        A non-positive or non-finite ``prior.heading_sigma`` / ``prior.attitude_sigma``.
    """
    pr = dict(config.get("prior") or {}) if config is not None else {}
    heading = heading_sd = attitude_sd = None
    if pr.get("heading_sigma") is not None:
        v = _positive_sd(pr["heading_sigma"], "prior.heading_sigma")
        if v < HEADING_GIVEN_BELOW:
            heading_sd = v
            heading = float(pr.get("heading", 0.0))
    if pr.get("attitude_sigma") is not None:
        attitude_sd = _positive_sd(pr["attitude_sigma"], "prior.attitude_sigma")
    assumed: dict[str, float] = {}
    for kind, sub in (("uwb_range", "anchors"), ("uwb_tdoa", "pairs")):
        sc = dict((config or {}).get("sensor", {}).get(kind) or {})
        b = sc.get("bias")
        if b is not None and math.isfinite(float(b)):
            assumed[kind] = float(b)
        for ident, o in dict(sc.get(sub) or {}).items():
            if isinstance(o, Mapping) and o.get("bias") is not None:
                assumed[f"{kind}/{ident}"] = float(o["bias"])
    applied = list((resolved or {}).get("noise_keys_applied") or [])
    unknown = frozenset(str(k).split(".")[0] for k in applied) | (
        frozenset({"uwb_range", "uwb_tdoa"}) if (config or {}).get("noise_file") else frozenset()
    )
    means: dict[str, float] = {}
    sds: dict[str, float] = {}
    if resolved is not None and state_names is not None:
        names = list(state_names)
        pm = list(resolved.get("prior_mean") or [])
        ps = list(resolved.get("prior_std") or [])
        if len(pm) == len(names) and len(ps) == len(names):
            for nm, m, sd in zip(names, pm, ps, strict=True):
                if m is not None and sd is not None and math.isfinite(float(m)):
                    means[nm], sds[nm] = float(m), float(sd)
    return GivenPrior(heading, heading_sd, attitude_sd, means, sds, assumed, unknown)


_IMU3D_BIAS_NAMES = ("bax", "bay", "baz", "bgx", "bgy", "bgz")

_BIAS_SD_FLOOR = 0.01
"""m: smallest prior sd of a range / TDOA bias state of the bound (the truth model's floor)."""


def _bias_prior_sds(truth: Mapping[str, Any], ids: list[str]) -> list[float]:
    """The truth's population prior sd (m) of each bias state ``ids`` (``prior_sd_m``)."""
    bp = dict(truth["bias_process"])
    return [
        float(dict(dict(bp[nm.partition("/")[0]])[nm.partition("/")[2]])["prior_sd_m"])
        for nm in ids
    ]


def _range_fixed(
    truth: Mapping[str, Any], ids: list[str], n0: int, given: GivenPrior | None
) -> list[tuple[int, float, float]]:
    """:func:`_fixed_prior` entries (state index, prior-mean error d, floor) of the range /
    TDOA bias states ``ids`` (at ``n0 + j``) whose prior mean the filter recorded: d = the
    filter's mean - the true start bias; floor = min(0.01 m, the filter's sd). A filter that
    carries no state for a bias (the grid, a run with the bias states off) assumes the
    configured bias (:meth:`GivenPrior.assumed_bias`): d = that - the true start bias, floor
    0.01 m, so it is bounded like a filter whose bias state starts at the same value."""
    if given is None or not given.means:
        return []
    bp = dict(truth["bias_process"])
    out = []
    for j, nm in enumerate(ids):
        kind, _, ident = nm.partition("/")
        e = dict(dict(bp[kind])[ident])
        if "start_bias_m" not in e:
            continue
        key = f"b_{ident}"
        if key in given.means:
            d = given.means[key] - float(e["start_bias_m"])
            out.append((n0 + j, d, min(_BIAS_SD_FLOOR, given.sds[key])))
            continue
        a = given.assumed_bias(kind, ident)
        if a is not None:
            out.append((n0 + j, a - float(e["start_bias_m"]), _BIAS_SD_FLOOR))
    return out


def _fixed_prior(P: Array, fixed: list[tuple[int, float, float]]) -> Array:
    """The prior covariance ``P`` (n, n) with the block of the ``fixed`` states (index,
    d, floor) replaced by ``d d' + diag(floor^2)``.

    These are the quantities a scenario fixes (the same on every seed: the range / TDOA
    biases, the IMU biases, the start heading) and of which the run gave the filter a prior
    mean, off by d. A population prior for them is not what the seeds sample, and a filter
    whose prior mean sits on the truth beats it on average. For a linear-Gaussian model the
    mean-square error at a fixed truth of any estimator ``A z + (I - A H) mu`` (a prior mean
    mu off by d, any gain) is that of the LMMSE estimator of a state with prior covariance
    d d', so the bound takes that prior (rank one: the prior mean tells everything but the
    size of its own error along d), with a floor to keep it invertible.
    """
    if not fixed:
        return P
    idx = [i for i, _, _ in fixed]
    d = np.array([v for _, v, _ in fixed])
    f = np.array([v for _, _, v in fixed])
    out = np.array(P, dtype=np.float64, copy=True)
    out[idx, :] = 0.0
    out[:, idx] = 0.0
    out[np.ix_(idx, idx)] = np.outer(d, d) + np.diag(f**2)
    return out


def _imu_fixed(
    names: tuple[str, ...],
    b_true: Array | None,
    yaw0: float,
    truth: Mapping[str, Any],
    given: GivenPrior | None,
) -> list[tuple[int, float, float]]:
    """:func:`_fixed_prior` entries of the IMU bound's heading and IMU-bias states.

    The heading (``yaw`` / ``phiz``) when the run gave one: d = given - true start heading
    (wrapped), floor = min(given sd, the truth's heading sd); the bias states (``bax`` ...,
    after the robot state ``names``) whose prior mean the filter recorded: d = the filter's
    mean - the true bias, floor = min(the bound's bias floor, the filter's sd).
    """
    out: list[tuple[int, float, float]] = []
    if given is None:
        return out
    if given.heading is not None and given.heading_sd is not None:
        i = names.index("yaw") if "yaw" in names else names.index("phiz")
        d = math.remainder(float(given.heading) - yaw0, 2.0 * math.pi)
        hd = dict(dict(truth.get("prior", {})).get("heading", {}))
        floor = min(float(given.heading_sd), float(hd.get("sd", given.heading_sd)))
        out.append((i, d, floor))
    if b_true is not None and given.means:
        bn = ("bax", "bay", "bgz") if b_true.size == 3 else _IMU3D_BIAS_NAMES
        for j, nm in enumerate(bn):
            if nm in given.means:
                fl = _GYRO_BIAS_SD_FLOOR if nm.startswith("bg") else _ACCEL_BIAS_SD_FLOOR
                out.append(
                    (len(names) + j, given.means[nm] - float(b_true[j]), min(fl, given.sds[nm]))
                )
    return out


def _heading_var(truth: Mapping[str, Any], given: GivenPrior | None) -> float:
    """Variance (rad^2) of the bound's start heading: the given one, else the truth's, else
    uniform on the circle (pi^2 / 3)."""
    if given is not None and given.heading_sd is not None:
        return float(given.heading_sd) ** 2
    hd = dict(dict(truth.get("prior", {})).get("heading", {}))
    return float(hd["sd"]) ** 2 if "sd" in hd else math.pi**2 / 3.0


def _imu3d_parts(
    truth: Mapping[str, Any],
    lg: Log,
    model: StateSpaceModel,
    prior_cov: Array,
    imu_bias: bool,
    given: GivenPrior | None,
) -> tuple[StateSpaceModel, Array, tuple[Array, Array], bool, Array | None]:
    """The 3-D IMU-driven bound model (:class:`~roboloc.models.inertial3d.Inertial3D`, local
    attitude error), its prior, the IMU controls (t (K,), u (K, 6)), whether a bias walk was
    ignored, and the bias states' true values (6,) (None without bias states).

    The process noise is the true IMU noise as densities (per-sample sigma / sqrt(rate), as
    the run builder converts it). Without ``imu_bias`` (or with neither a bias nor a walk in
    the truth): state [p, v, theta] (9), the controls with the true biases and scales
    removed. With it: 15 states, the bias walks of the truth, the controls with the scales
    removed, bias prior N(0, s^2) with s the RMS of the true accelerometer biases (floor
    0.005 m/s^2) and of the gyro biases (floor 1e-4 rad/s). Prior of the attitude error
    (body frame; the true attitude is yaw-only): roll / pitch sd ``given.attitude_sd``
    (else the truth's heading sd), yaw :func:`_heading_var`. Position / velocity: the
    truth's prior.
    """
    from roboloc.models.inertial3d import Inertial3D

    e = dict(truth["sensors"]["imu"])
    o = dict(e.get("options", {}))

    def vec(key: str, default: float) -> Array:
        v = np.asarray(o.get(key, (default, default, default)), dtype=np.float64)
        return np.broadcast_to(v, (3,)).astype(np.float64)

    ab, gb = vec("accel_bias", 0.0), vec("gyro_bias", 0.0)
    asc, gsc = vec("accel_scale", 1.0), vec("gyro_scale", 1.0)
    wa = float(o.get("accel_bias_walk", 0.0))
    wg = float(o.get("gyro_bias_walk", 0.0))
    states = bool(imu_bias and (np.any(ab != 0.0) or np.any(gb != 0.0) or wa or wg))
    rate = float(e["rate_hz"])
    tab = lg.tables["imu"]
    raw = np.column_stack(
        [np.asarray(tab[c], dtype=np.float64) for c in ("ax", "ay", "az", "gx", "gy", "gz")]
    )
    scale = np.concatenate([asc, gsc])
    bias = np.concatenate([ab, gb])
    u = raw / scale if states else (raw - bias) / scale
    mot = Inertial3D(
        accel_noise=float(o["accel_sigma"]) / math.sqrt(rate),
        gyro_noise=float(o["gyro_sigma"]) / math.sqrt(rate),
        accel_bias_walk=wa,
        gyro_bias_walk=wg,
        bias=states,
        error_state=True,
    )
    n = int(mot.dim)
    sens = {k: dataclasses.replace(v, state_dim=n) for k, v in model.sensors.items()}
    P0 = np.zeros((n, n))
    P0[:6, :6] = prior_cov[:6, :6]
    if given is not None and given.attitude_sd is not None:
        tilt_var = float(given.attitude_sd) ** 2
    else:
        hd = dict(dict(truth.get("prior", {})).get("heading", {}))
        tilt_var = float(hd["sd"]) ** 2 if "sd" in hd else 0.05**2
    P0[6, 6] = P0[7, 7] = tilt_var
    P0[8, 8] = _heading_var(truth, given)
    b_true = None
    if states:
        sa0 = max(float(np.sqrt(np.mean(ab**2))), _ACCEL_BIAS_SD_FLOOR)
        sg0 = max(float(np.sqrt(np.mean(gb**2))), _GYRO_BIAS_SD_FLOOR)
        P0[9:12, 9:12] = np.eye(3) * sa0**2
        P0[12:15, 12:15] = np.eye(3) * sg0**2
        b_true = bias / scale
    walk = not states and (wa > 0.0 or wg > 0.0)
    t = np.asarray(tab["t"], dtype=np.float64)
    return StateSpaceModel(mot, sens, frozenset({"imu"})), P0, (t, u), walk, b_true


def _imu3d_states(lg: Log) -> tuple[Array, Array]:
    """(t, [p (3), v (3), phi (3)]) with phi = (0, 0, unwrapped yaw): the simulated 3-D
    trajectories of a ground robot are level (the truth carries yaw only); unwrapped so that
    linear interpolation between samples stays on the short arc."""
    tab = lg.tables.get("truth_clean")
    if tab is None or len(tab) == 0:
        tab = lg.truth
    t, X = _true_states(lg, 3)
    yaw = np.unwrap(np.asarray(tab["yaw"], dtype=np.float64))
    z = np.zeros_like(yaw)
    return t, np.column_stack([X, z, z, yaw])


def _with_controls(sub: Stream, t_u: Array, u: Array, name: str) -> Stream:
    """``sub`` merged with control rows ``name`` (time-sorted; controls first at a tie)."""
    names = [*sub.names, name]
    code_u = len(names) - 1
    m = max(int(sub.values.shape[1]) if sub.values.ndim == 2 else 1, u.shape[1])
    z = np.full((len(sub) + t_u.size, m), np.nan)
    z[: len(sub), : sub.values.shape[1]] = sub.values
    z[len(sub) :, : u.shape[1]] = u
    t = np.concatenate([sub.times, t_u])
    code = np.concatenate([sub.codes, np.full(t_u.size, code_u, dtype=np.int64)])
    width = np.concatenate([sub.widths, np.full(t_u.size, u.shape[1], dtype=np.int64)])
    order = np.lexsort((code != code_u, t))
    return Stream.from_arrays(t[order], code[order], z[order], names=names, width=width[order])


_ACCEL_BIAS_SD_FLOOR = 0.005
"""Smallest prior sd (m/s^2) of an accelerometer-bias state of the IMU bound."""
_GYRO_BIAS_SD_FLOOR = 1e-4
"""Smallest prior sd (rad/s) of the gyro-bias state of the IMU bound."""


def _imu_states(lg: Log) -> tuple[Array, Array]:
    tab = lg.tables.get("truth_clean")
    if tab is None or len(tab) == 0:
        tab = lg.truth
    t, X = _true_states(lg, 2)
    yaw = np.asarray(tab["yaw"], dtype=np.float64)
    return t, np.column_stack([X, yaw])


def _link_excess(truth: Mapping[str, Any], kind: str, te: Array) -> dict[str, Array]:
    """anchor -> the expected NLOS excess (m) of its link at the epoch times ``te``: over each
    stored blocked interval its obstacles' mean extra path plus the mean of the random NLOS
    extra (``sensors.KIND.nlos``), 0 on line of sight; the excess ``_bias_path`` of
    :mod:`roboloc.sim.truthmodel` wrote the intervals from."""
    nl = dict(dict(truth.get("sensors", {})).get(kind, {})).get("nlos")
    mean_nlos = 0.0
    if nl is not None:
        mean_nlos = float(noise_from_dict(nl, where=f"{TRUTH_FILE}: {kind}.nlos").mean)
    out: dict[str, Array] = {}
    for a, ivs in _blocked_intervals(truth, kind, te).items():
        x = np.zeros(te.size)
        for hit, extra in ivs:
            x[hit] = extra + mean_nlos
        out[a] = x
    return out


def bias_step_variances(truth: Mapping[str, Any], ids: Sequence[str], te: ArrayLike) -> Array:
    """The squared steps of each bias path between consecutive epochs: shape (T, len(ids)).

    Row k holds (b(t_k) - b(t_{k-1}))^2 of every name in ``ids`` (``uwb_range/A1``: the
    anchor's NLOS excess; ``uwb_tdoa/A1-A2``: excess(A2) - excess(A1); the noise mean is
    constant and drops out), with b the expected excess of :func:`_link_excess`; row 0 is
    zero (the prior holds the start bias). These are the variances the bias-state bound adds
    at each epoch (``jump_var`` of :func:`~roboloc.eval.bounds.pcrlb`): between steps a true
    bias is constant, so the bound gives it no walk.
    """
    t = np.asarray(te, dtype=np.float64)
    ex = {k: _link_excess(truth, k, t) for k in ("uwb_range", "uwb_tdoa")}
    zero = np.zeros(t.size)
    out = np.zeros((t.size, len(ids)))
    for i, nm in enumerate(ids):
        kind, _, ident = nm.partition("/")
        if kind == "uwb_range":
            b = ex[kind].get(ident, zero)
        else:
            ref, _, other = ident.partition("-")
            b = ex[kind].get(other, zero) - ex[kind].get(ref, zero)
        if t.size > 1:
            out[1:, i] = np.diff(b) ** 2
    return out


def _bias_ids(truth: Mapping[str, Any], sensors: Iterable[str]) -> list[str]:
    """Sensor names (``uwb_range/A1``, ``uwb_tdoa/A1-A2``) with a bias process in the truth."""
    bp = dict(truth.get("bias_process", {}))
    out = []
    for nm in sensors:
        kind, _, ident = nm.partition("/")
        if kind in ("uwb_range", "uwb_tdoa") and ident in dict(bp.get(kind, {})):
            out.append(nm)
    return out


def _bias_walk_rates(ent: list[Mapping[str, Any]], steps: bool) -> tuple[float, ...]:
    """The bias states' walk rates: 0 for the step model, else the truth's walk rates."""
    return tuple(0.0 if steps else float(e["walk_rate_m2_s"]) for e in ent)


def _augment_bias(
    truth: Mapping[str, Any],
    motion: Any,
    eps: list[Epoch],
    prior_cov: Array,
    ids: list[str],
    given: GivenPrior | None = None,
    fixed: list[tuple[int, float, float]] | None = None,
    steps: bool = True,
) -> tuple[Any, list[Epoch], Array]:
    """The schedule, motion and prior information with one bias state per name in ``ids``
    (the model of :func:`_bias_parts`, every epoch's sensors augmented by its ``wrap``, one
    object per sensor object)."""
    bmodel, wrap, J0 = _bias_parts(
        truth, StateSpaceModel(motion, {}, frozenset()), prior_cov, ids, given, fixed, steps
    )
    cache: dict[int, Any] = {}

    def once(name: str, s: Any) -> Any:
        if id(s) not in cache:
            cache[id(s)] = wrap(name, s)
        return cache[id(s)]

    out = [Epoch(e.t, e.dt, e.u, [(nm, once(nm, s), z) for nm, s, z in e.updates]) for e in eps]
    return bmodel.motion, out, J0


def _bias_parts(
    truth: Mapping[str, Any],
    model: StateSpaceModel,
    prior_cov: Array,
    ids: list[str],
    given: GivenPrior | None = None,
    fixed: list[tuple[int, float, float]] | None = None,
    steps: bool = True,
) -> tuple[StateSpaceModel, Any, Array]:
    """The bias-state model: one bias state per name in ``ids``
    (:class:`~roboloc.models.augment.BiasWalkMotion`, :class:`BiasedRange`,
    :class:`BiasedTdoa`), every other sensor's state dimension widened; the augmented
    :class:`~roboloc.core.model.StateSpaceModel`, the ``wrap(name, sensor)`` that augments
    any further sensor object (an NLOS variant) the same way, and the prior information.
    ``steps``: the bias states do not walk (their steps are :func:`bias_step_variances`),
    else each walks at its truth's ``walk_rate_m2_s`` (:func:`_bias_walk_rates`)."""
    from roboloc.models.augment import BiasedRange, BiasedTdoa, BiasWalkMotion

    bp = dict(truth["bias_process"])
    ent = [dict(bp[nm.split("/", 1)[0]])[nm.split("/", 1)[1]] for nm in ids]
    n0 = int(model.motion.dim)
    n = n0 + len(ids)
    mot = BiasWalkMotion(model.motion, _bias_walk_rates(ent, steps))
    pos = {nm: n0 + i for i, nm in enumerate(ids)}

    def wrap(name: str, s: Any) -> Any:
        if name in pos:
            cls = BiasedRange if name.startswith("uwb_range/") else BiasedTdoa
            return cls(s, pos[name], n)
        return dataclasses.replace(s, state_dim=n)

    sensors = {nm: wrap(nm, s) for nm, s in model.sensors.items()}
    P = np.zeros((n, n))
    P[:n0, :n0] = prior_cov
    P[n0:, n0:] = np.diag([sd**2 for sd in _bias_prior_sds(truth, ids)])
    P = _fixed_prior(P, [*(fixed or []), *_range_fixed(truth, ids, n0, given)])
    J0 = np.linalg.inv(P)
    return StateSpaceModel(mot, sensors, model.controls), wrap, 0.5 * (J0 + J0.T)


def _nlos_slots(
    truth: Mapping[str, Any],
    true_sensors: Mapping[str, Any],
    base_sensors: Mapping[str, Any],
    sched: Any,
    wrap: Any,
) -> tuple[list[Any], NDArray[np.int64]]:
    """:func:`_nlos_schedule` on the engine's schedule, without per-epoch objects: the NLOS
    variants of the sensors (their Fisher-equivalent noise, then ``wrap``-ped like the bound
    model's sensors) as extra sensor slots after ``sched.sensor_names``, and each update's
    slot (U,)."""
    te = sched.t
    names = list(sched.sensor_names)
    us = np.array(sched.upd_sensor, dtype=np.int64)
    ep = np.asarray(sched.upd_epoch, dtype=np.int64)
    masks = {k: _nlos_masks(truth, k, te) for k in ("uwb_range", "uwb_tdoa")}
    fams: dict[str, Any] = {}
    for k in ("uwb_range", "uwb_tdoa"):
        nl = dict(truth.get("sensors", {})).get(k, {}).get("nlos")
        fams[k] = None if nl is None else noise_from_dict(nl, where=f"{TRUTH_FILE}: {k}.nlos")
    extra: list[Any] = []
    codes = sched.upd_sensor
    none = np.zeros(te.size, dtype=bool)
    for c, name in enumerate(names):
        kind = _kind(name)
        if kind not in masks or fams[kind] is None:
            continue
        sel = np.flatnonzero(codes == c)
        if sel.size == 0:
            continue
        ids = name.split("/", 1)[1].split("-")
        mk = masks[kind]
        if kind == "uwb_range":
            blk_b, blk_r = mk.get(ids[0], none)[ep[sel]], np.zeros(sel.size, dtype=bool)
        else:
            blk_b, blk_r = mk.get(ids[-1], none)[ep[sel]], mk.get(ids[0], none)[ep[sel]]
        sensor = base_sensors[name]
        for bb, br in ((True, False), (False, True), (True, True)):
            hit = sel[(blk_b == bb) & (blk_r == br)]
            if hit.size == 0:
                continue
            us[hit] = len(names) + len(extra)
            extra.append(
                wrap(name, _nlos_equivalent(sensor, true_sensors[name].noise, fams[kind], bb, br))
            )
    return extra, us


def _compiled_true_bound(
    truth: Mapping[str, Any],
    stored: StoredModel,
    model: StateSpaceModel,
    sub: Stream,
    tt: Array,
    X: Array,
    prior_cov: Array,
    ids: list[str],
    fisher_nlos: bool,
    where: str,
    given: GivenPrior | None = None,
    fixed: list[tuple[int, float, float]] | None = None,
    steps: bool = True,
) -> tuple[Array, Array] | None:
    """(epoch times (T,), bound (T, n, n)) of the bias-state / NLOS-Fisher bound in one
    compiled loop over the engine's schedule (:func:`~roboloc.eval.bounds._pcrlb_compiled`),
    or None when a model piece has no compiled form. Equal to the reference path of
    :func:`true_bound` (``_nlos_schedule``, ``_augment_bias``, :func:`pcrlb`) to round-off.
    ``steps``: the bias states step (:func:`bias_step_variances`), else walk."""
    sched = run_schedule(model, sub)
    te = sched.t
    t_first = float(te[0]) if stored.t0 is None else float(stored.t0)
    if te[0] < t_first:
        raise DataError(f"t0={t_first:.6f} s is after the first epoch t={te[0]:.6f} s")
    if tt[0] > t_first or tt[-1] < te[-1]:
        raise DataError(
            f"{where}: the true trajectory spans [{tt[0]:.6f}, {tt[-1]:.6f}] s but the "
            f"run spans [{t_first:.6f}, {te[-1]:.6f}] s"
        )
    J0 = np.linalg.inv(_fixed_prior(prior_cov, fixed or []))
    J0 = 0.5 * (J0 + J0.T)
    bmodel = model

    def wrap(name: str, s: Any) -> Any:
        return s

    jumps = None
    if ids:
        bmodel, wrap, J0 = _bias_parts(truth, model, prior_cov, ids, given, fixed, steps)
        if steps:
            jumps = _jump_rows(truth, ids, te, int(model.motion.dim))
    got = _bound_specs(bmodel)
    if got is None:
        return None
    specs, force = got
    extra: list[Any] = []
    us = None
    if fisher_nlos:
        extra, us = _nlos_slots(truth, stored.model.sensors, model.sensors, sched, wrap)
    extra_specs = []
    for s in extra:
        fn = getattr(s, "compiled_spec", None)
        sp = fn() if callable(fn) else None
        if sp is None:
            return None
        extra_specs.append(sp)
    ang = tuple(getattr(model.motion, "angle_indices", ()) or ())
    Xe = interpolate_states(te, tt, X, ang)
    x0 = interpolate_states(np.array([t_first]), tt, X, ang)[0]
    if ids:  # the bias block is linear: H ignores b
        Xe = np.hstack([Xe, np.zeros((Xe.shape[0], len(ids)))])
        x0 = np.concatenate([x0, np.zeros(len(ids))])
    if not np.all(np.isfinite(Xe)):
        raise DataError(f"{where}: the true states at the epochs contain non-finite values")
    B = _pcrlb_compiled(
        bmodel,
        specs,
        sched,
        Xe,
        x0,
        J0,
        t_first,
        None,
        "auto",
        force_linear=force,
        extra_sensors=extra_specs,
        upd_sensor=us,
        jump_var=jumps,
    )
    return None if B is None else (te, B)


def _jump_rows(truth: Mapping[str, Any], ids: list[str], te: Array, n0: int) -> Array:
    """:func:`bias_step_variances` placed in the bias columns of an (T, n0 + len(ids)) array."""
    out = np.zeros((te.size, n0 + len(ids)))
    out[:, n0:] = bias_step_variances(truth, ids, te)
    return out


def _with_qual(label: str, q: str) -> str:
    """``label`` with one more qualifier ``q`` in its parentheses."""
    return label[:-1] + f"; {q})" if label.endswith(")") else f"{label} ({q})"


def _bias_label(label: str, steps: bool = True, known: Iterable[str] = ()) -> str:
    """``label`` with the bias qualifier :data:`Q_BIAS_STATES` (``steps``) or
    :data:`Q_BIAS_WALK` (replacing :data:`Q_BIAS`), and :data:`Q_BIAS_OTHER` for the biased
    sensors ``known`` that have no bias state."""
    q = Q_BIAS_STATES if steps else Q_BIAS_WALK
    names = sorted(set(known))
    if names:
        q += "; " + Q_BIAS_OTHER.format(names=", ".join(names))
    if Q_BIAS in label:
        return label.replace(Q_BIAS, q)
    return label[:-1] + f"; {q})" if label.endswith(")") else f"{label} ({q})"


def _known_biased(model: StateSpaceModel, ids: Iterable[str]) -> list[str]:
    """The sensors of ``model`` with a non-zero noise mean and no bias state in ``ids``."""
    have = set(ids)
    out = []
    for nm, s in model.sensors.items():
        fam = getattr(s, "noise", None)
        if nm not in have and fam is not None and float(getattr(fam, "mean", 0.0)) != 0.0:
            out.append(nm)
    return out


def true_bound(
    log_dir: str | os.PathLike[str],
    stream: Stream,
    *,
    sensors_used: Iterable[str] | None = None,
    nlos: str = "fisher",
    bias: str = "states",
    backend: str = "auto",
    log: Log | None = None,
    given: GivenPrior | None = None,
    fixed_prior: str = "lmmse",
) -> TrueBound | str:
    """The PCRLB from the log's true model on the measurements of ``stream`` (the run's).

    Only the stream's rows of the bound model's sensors are kept (controls and sensors the
    bound's state cannot hold are left out, see the label). ``sensors_used`` defaults to the
    sensors of ``stream``.

    Parameters
    ----------
    nlos : {"fisher", "los"}
        NLOS anchor-epochs: ``"fisher"`` gives each the Fisher information of its true error
        (module docstring; reference recursion over the schedule); ``"los"`` keeps the
        line-of-sight information (the fixed model of :func:`bound_model_for`; compiled).
    bias : {"states", "walk", "known"}
        ``"states"``: every UWB range anchor / TDOA pair with a ``bias_process`` in the truth
        gets a bias state (:data:`Q_BIAS_STATES`): the yardstick of an estimator that does
        not know the biases. The state is constant between the steps of the true bias path
        and takes each step as a variance (:func:`bias_step_variances`): the bound knows when
        a link goes NLOS, not by how much. ``"walk"``: the former stand-in, each bias state a
        random walk at its path's maximum-likelihood rate (:data:`Q_BIAS_WALK`; it spreads a
        step over the whole run, so a filter that holds a bias constant between steps can go
        below it); ``"known"``: the biases treated as known (:data:`Q_BIAS`; a lower, looser
        bound). A truth without ``bias_process`` (written before it existed) falls back to
        ``"known"``.
    backend : {"auto", "reference", "compiled"}
        ``"auto"``: one compiled loop over the engine's schedule whenever the (bias-state)
        motion and every sensor have a compiled form (a bias walk with one rate per state
        over a linear motion included), else the reference recursion :func:`pcrlb` epoch by
        epoch; ``"reference"``: always the latter; ``"compiled"``: a :class:`ConfigError`
        when it cannot be compiled. Both give the same bound to round-off.
    log : Log, optional
        The log of ``log_dir`` when the caller has already read it (not read again).
    given : GivenPrior, optional
        Prior information the run gave the filter (:func:`given_prior` of its config): a
        given start heading / attitude sd replaces the truth's in the IMU bound's prior.
    fixed_prior : {"lmmse", "population"}
        ``"lmmse"``: the given heading and the filter's bias-state prior means give the
        quantities the scenario fixes the prior d d' + floor^2 (:func:`_fixed_prior`; a bound
        a filter cannot beat by a prior mean that happens to sit on the fixed truth);
        ``"population"``: the Bayesian prior of a population (the given heading sd, the
        truth's moment-matched bias priors), valid only when the seeds sample the truth
        from it (the scenarios fix it: a filter can go below this one).

    Returns
    -------
    TrueBound, or str
        The one-line reason when there is no bound.
    """
    if nlos not in ("fisher", "los"):
        raise ConfigError(f"nlos: expected 'fisher' or 'los', got {nlos!r}")
    if bias not in ("states", "walk", "known"):
        raise ConfigError(f"bias: expected 'states', 'walk' or 'known', got {bias!r}")
    steps = bias == "states"
    if backend not in ("auto", "reference", "compiled"):
        raise ConfigError(f"backend: expected 'auto', 'reference' or 'compiled', got {backend!r}")
    if fixed_prior not in ("lmmse", "population"):
        raise ConfigError(f"fixed_prior: expected 'lmmse' or 'population', got {fixed_prior!r}")
    if fixed_prior == "population" and given is not None:
        given = GivenPrior(heading_sd=given.heading_sd, attitude_sd=given.attitude_sd)
    truth = read_truth(log_dir)
    if truth is None:
        return REASON_NO_TRUTH
    lg = log if log is not None else read_log(Path(log_dir))
    used = list(stream.sensors) if sensors_used is None else list(sensors_used)
    use_imu = (
        any(_kind(u) == "imu" for u in used)
        and "imu" in dict(truth.get("sensors", {}))
        and int(truth["dims"]) in (2, 3)
        and "imu" in lg.tables
    )
    model, label = bound_model_for(truth, [u for u in used if _kind(u) != "imu"])
    if model is None:
        return label
    stored = true_model(truth)
    assert stored is not None
    names = list(stream.names)
    keep_code = np.array([n in model.sensors for n in names], dtype=bool)
    rows = keep_code[stream.codes] if len(names) else np.zeros(0, dtype=bool)
    if not np.any(rows):
        return "no bound: the run has no measurements of the true model's sensors"
    sub = Stream.from_arrays(
        stream.times[rows],
        stream.codes[rows],
        stream.values[rows],
        names=names,
        width=stream.widths[rows],
    )
    dims = int(truth["dims"])
    tt, X = _true_states(lg, dims)
    names_state = tuple(truth.get("state_names", ()))
    prior_cov = stored.prior.cov
    motion_for_gaps: Any = model.motion
    if use_imu and dims == 2:
        model, prior_cov, (t_u, u), walk, b_imu = _imu_parts(
            truth, lg, model, prior_cov, imu_bias=bias != "known", given=given
        )
        sub = _with_controls(sub, t_u, u, "imu")
        tt, X = _imu_states(lg)
        names_state = ("x", "y", "vx", "vy", "yaw")
        if b_imu is None:
            label = label.replace(Q_MOTION, Q_MOTION_IMU + (f"; {Q_IMU_WALK}" if walk else ""))
        else:
            X = np.hstack([X, np.broadcast_to(b_imu, (X.shape[0], 3))])
            label = label.replace(Q_MOTION, Q_MOTION_IMU_BIAS)
        motion_for_gaps = None  # the IMU epochs are the run's epochs: hold between them
    elif use_imu:
        model, prior_cov, (t_u, u), walk, b_imu = _imu3d_parts(
            truth, lg, model, prior_cov, imu_bias=bias != "known", given=given
        )
        sub = _with_controls(sub, t_u, u, "imu")
        tt, X = _imu3d_states(lg)
        names_state = ("x", "y", "z", "vx", "vy", "vz", "phix", "phiy", "phiz")
        if b_imu is None:
            q = Q_MOTION_IMU3D + (f"; {Q_IMU_WALK}" if walk else "")
        else:
            X = np.hstack([X, np.broadcast_to(b_imu, (X.shape[0], 6))])
            q = Q_MOTION_IMU3D_BIAS
        label = label.replace(Q_MOTION, q) if Q_MOTION in label else _with_qual(label, q)
        motion_for_gaps = None
    fixed: list[tuple[int, float, float]] = []
    if use_imu:
        yaw0 = float(
            np.interp(tt[0] if stored.t0 is None else stored.t0, tt, X[:, len(names_state) - 1])
        )
        fixed = _imu_fixed(names_state, b_imu, yaw0, truth, given)
    te = np.unique(sub.times)
    ids = _bias_ids(truth, model.sensors) if bias != "known" else []
    n_robot = int(model.motion.dim)
    all_names = (*names_state, *(("bax", "bay", "bgz") if dims == 2 else _IMU3D_BIAS_NAMES))
    fixed_names = [
        *(all_names[i] for i, _, _ in fixed),
        *(ids[i - n_robot] for i, _, _ in _range_fixed(truth, ids, n_robot, given)),
    ]
    if fixed_names:
        label = _with_qual(label, Q_FIXED_PRIOR.format(names=", ".join(fixed_names)))
    if not ids and fixed:  # the rank-one block over the robot state alone
        prior_cov = _fixed_prior(prior_cov, fixed)
        fixed = []
    fisher_nlos = nlos == "fisher" and Q_NLOS in label
    if (fisher_nlos or ids) and backend != "reference":
        got = _compiled_true_bound(
            truth,
            stored,
            model,
            sub,
            tt,
            X,
            prior_cov,
            ids,
            fisher_nlos,
            str(log_dir),
            given,
            fixed,
            steps,
        )
        if got is None and backend == "compiled":
            raise ConfigError(
                "backend='compiled': the true-model bound needs a compiled form "
                f"(compiled_spec()) of the motion {type(model.motion).__name__} (with its bias "
                "states) and of every sensor"
            )
        if got is not None:
            te, B = got
            if fisher_nlos:
                label = label.replace(Q_NLOS, Q_NLOS_FISHER)
            if ids:
                label = _bias_label(label, steps, _known_biased(model, ids))
            nk = len(names_state) or int(model.motion.dim)
            B = np.ascontiguousarray(B[:, :nk, :nk])
            return TrueBound(
                te, B, names_state, label, prior_cov[:nk, :nk], motion_for_gaps, stored.t0
            )
    if fisher_nlos or ids:
        eps = epoch_schedule(model, sub, t0=stored.t0)
        if fisher_nlos:
            eps, _ = _nlos_schedule(truth, stored.model.sensors, eps)
            label = label.replace(Q_NLOS, Q_NLOS_FISHER)
        t_first = float(eps[0].t) if stored.t0 is None else float(stored.t0)
        if tt[0] > t_first or tt[-1] < eps[-1].t:
            raise DataError(
                f"{log_dir}: the true trajectory spans [{tt[0]:.6f}, {tt[-1]:.6f}] s but the "
                f"run spans [{t_first:.6f}, {eps[-1].t:.6f}] s"
            )
        te = np.array([e.t for e in eps])
        ang = tuple(getattr(model.motion, "angle_indices", ()) or ())
        Xe = interpolate_states(te, tt, X, ang)
        x0 = interpolate_states(np.array([t_first]), tt, X, ang)[0]
        motion = model.motion
        J0 = np.linalg.inv(_fixed_prior(prior_cov, fixed))
        J0 = 0.5 * (J0 + J0.T)
        n0 = int(motion.dim)
        jumps = None
        if ids:
            motion, eps, J0 = _augment_bias(truth, motion, eps, prior_cov, ids, given, fixed, steps)
            pad = np.zeros((Xe.shape[0], len(ids)))  # the bias block is linear: H ignores b
            Xe = np.hstack([Xe, pad])
            x0 = np.concatenate([x0, np.zeros(len(ids))])
            label = _bias_label(label, steps, _known_biased(model, ids))
            if steps:
                jumps = _jump_rows(truth, ids, te, n0)
        nk = len(names_state) or n0  # the marginal of the robot state (no bias block)
        B = pcrlb(motion, eps, Xe, J0, x0=x0, jump_var=jumps)[:, :nk, :nk]
        return TrueBound(te, B, names_state, label, prior_cov[:nk, :nk], motion_for_gaps, stored.t0)
    B = pcrlb_for_run(model, sub, tt, X, prior_cov, t0=stored.t0)
    nk = len(names_state) or B.shape[1]
    return TrueBound(
        te, B[:, :nk, :nk], names_state, label, prior_cov[:nk, :nk], motion_for_gaps, stored.t0
    )


def pcrlb_for_estimate(
    log_dir: str | os.PathLike[str],
    stream: Stream,
    est_t: ArrayLike,
    n: int,
    pos_idx: ArrayLike,
    *,
    nlos: str = "fisher",
    bias: str = "states",
    log: Log | None = None,
    given: GivenPrior | None = None,
    fixed_prior: str = "lmmse",
) -> tuple[Array | None, str]:
    """The true-model PCRLB for ``metrics.evaluate(..., pcrlb=)``: one (n, n) matrix per
    result row, the position block (rows / columns ``pos_idx``) from :func:`true_bound`, NaN
    elsewhere; or ``(None, reason)``.

    Parameters
    ----------
    log_dir : log folder
    stream : Stream
        The measurements the run processed (``est.stream``).
    est_t : array_like, shape (T,)
        The estimate's result times, s.
    n : int
        The estimate's state dimension.
    pos_idx : array_like of int, shape (d,)
        The estimate's position entries.
    nlos, bias, log, fixed_prior :
        As :func:`true_bound`.
    given : GivenPrior, optional
        The prior the run gave the filter (:func:`given_prior` of the estimate's ``config``,
        ``resolved`` and ``state_names``, all recorded in ``run.toml``); it enters the bound.
    """
    tb = true_bound(
        log_dir, stream, nlos=nlos, bias=bias, log=log, given=given, fixed_prior=fixed_prior
    )
    if isinstance(tb, str):
        return None, tb
    idx = np.asarray(pos_idx, dtype=np.int64)
    if idx.size != tb.dims:
        return None, (
            f"no bound: the estimate has {idx.size} position entries, the true model {tb.dims}"
        )
    t = np.asarray(est_t, dtype=np.float64)
    P = tb.position_at(t)
    out = np.full((t.size, int(n), int(n)), np.nan)
    out[np.ix_(np.arange(t.size), idx, idx)] = P
    return out, tb.label
