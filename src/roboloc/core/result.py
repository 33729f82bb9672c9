"""Results of a filter run as typed containers of time-stacked arrays that save and load.

A :class:`FilterResult` has one row per epoch (distinct timestamp) of the stream:
``t (T,)``, the filtered ``mean (T, n)`` / ``cov (T, n, n)``, the predicted ones, the cross
covariance the smoother needs, and per sensor a :class:`SensorTrace` of every update. Saving
writes one ``.npz`` file atomically (a temporary file renamed into place), so a result file is
complete or absent.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from roboloc.errors import DataError

__all__ = ["EVENT_KINDS", "FilterResult", "RunEvent", "SensorTrace"]

Array = NDArray[np.float64]

_FORMAT = "roboloc.FilterResult/1"


EVENT_KINDS = (
    "divergence",  # innovation or covariance checks say the filter has lost the target
    "inconsistency",  # innovations too large for the filter's covariance, track not lost
    "recovery",  # the filter was re-initialised (e.g. from multilateration) after divergence
    "reacquisition",  # a bias state's variance re-inflated after repeated gated measurements
    "weight_collapse",  # every particle weight underflowed / the ESS fell to ~1
    "covariance_floor",  # a reported covariance was raised to its floor (PF spread, grid cell)
    "numerical",  # a covariance was repaired (symmetrised, jittered) to stay positive definite
)
"""What a :class:`RunEvent` may report; new kinds are added here, never ad hoc."""


@dataclass(frozen=True)
class RunEvent:
    """One thing that happened to the filter during a run, at an epoch.

    Attributes
    ----------
    kind : one of :data:`EVENT_KINDS`
    t : float, time of the epoch, s
    row : int, the result row (epoch)
    detail : str, one line for people (what was seen, what was done)
    """

    kind: str
    t: float
    row: int
    detail: str = ""

    def __post_init__(self) -> None:
        if self.kind not in EVENT_KINDS:
            raise ValueError(f"RunEvent kind {self.kind!r}; expected one of {EVENT_KINDS}")


@dataclass(frozen=True, eq=False)
class SensorTrace:
    """Every update of one sensor during a run.

    Attributes
    ----------
    t : (K,) update times, s
    row : (K,) int, the result row (epoch) each update belongs to
    innovation : (K, m)
    S : (K, m, m) innovation covariances
    nis : (K,) normalised innovation squared
    loglik : (K,) log p(z_k | D_{k-1})
    accepted : (K,) bool, False where the chi-square gate rejected the measurement
    """

    t: Array
    row: NDArray[np.int64]
    innovation: Array
    S: Array
    nis: Array
    loglik: Array
    accepted: NDArray[np.bool_]

    @property
    def n_gated(self) -> int:
        """Number of measurements rejected by the gate."""
        return int(np.count_nonzero(~self.accepted))

    def select(self, keep: NDArray[np.bool_]) -> SensorTrace:
        """The updates where ``keep`` (K,) is True, every field alike."""
        return SensorTrace(
            t=self.t[keep],
            row=self.row[keep],
            innovation=self.innovation[keep],
            S=self.S[keep],
            nis=self.nis[keep],
            loglik=self.loglik[keep],
            accepted=self.accepted[keep],
        )


@dataclass(frozen=True, eq=False)
class FilterResult:
    """Time-stacked output of :func:`roboloc.filters.run.run_filter`.

    Attributes
    ----------
    t : (T,) epoch times, s
    mean, cov : (T, n), (T, n, n) filtered (posterior) moments at each epoch
    mean_pred, cov_pred : (T, n), (T, n, n) predicted (prior) moments at each epoch
    cross : (T, n, n) Cov(x_{k-1}, x_k | D_{k-1}); NaN where the filter does not provide it.
        ``mean_pred`` / ``cov_pred`` and ``cross`` have 0 rows, (0, n) / (0, n, n), when the
        run did not keep them (``run_filter(keep="predicted" | "filtered")``; see
        :attr:`keeps_predicted`, :attr:`keeps_cross`)
    traces : dict sensor -> SensorTrace
    ess : (T,) effective sample size after the epoch's updates, before resampling (NaN for
        non-particle filters)
    resampled : (T,) bool, whether the particle filter resampled at that epoch
    n_skipped : dict sensor -> number of measurements skipped (NaN values with on_nan="skip")
    filter_name : str
    runtime_s : float, wall time of the run loop
    backend : str
        The engine that ran the loop: ``"reference"`` or a compiled backend's name
        (``"gaussian"``, ``"particle"``, ``"grid"``)
    backend_reason : str
        Why the reference path ran when a compiled backend was possible (empty otherwise)
    events : tuple of RunEvent
        Divergence, recovery, weight collapse, covariance floors, in time order
    cov_pred_states : tuple of int or None
        None: ``cov_pred`` is the whole predicted covariance (T, n, n). Else the states whose
        block alone was kept (``run_filter(pred_cov_states=...)``): ``cov_pred`` is
        ``(T, d, d)``, entry ``[k, a, b]`` the predicted covariance of states
        ``cov_pred_states[a]`` and ``cov_pred_states[b]``
    """

    t: Array
    mean: Array
    cov: Array
    mean_pred: Array
    cov_pred: Array
    cross: Array
    traces: dict[str, SensorTrace] = field(default_factory=dict)
    ess: Array | None = None
    resampled: NDArray[np.bool_] | None = None
    n_skipped: dict[str, int] = field(default_factory=dict)
    filter_name: str = ""
    runtime_s: float = float("nan")
    backend: str = "reference"
    backend_reason: str = ""
    events: tuple[RunEvent, ...] = ()
    cov_pred_states: tuple[int, ...] | None = None

    def events_of(self, kind: str) -> tuple[RunEvent, ...]:
        """The events of one kind (see :data:`EVENT_KINDS`)."""
        return tuple(e for e in self.events if e.kind == kind)

    @property
    def keeps_predicted(self) -> bool:
        """Whether the predicted moments ``mean_pred`` / ``cov_pred`` were kept (one row per
        epoch; the error split of the evaluation needs them)."""
        return bool(self.mean_pred.shape[0] == self.t.shape[0] and self.t.shape[0] > 0)

    @property
    def keeps_cross(self) -> bool:
        """Whether the cross covariances were kept (what :func:`~roboloc.filters.rts_smooth`
        needs with the predicted moments)."""
        return bool(self.cross.shape[0] == self.t.shape[0] and self.t.shape[0] > 0)

    @property
    def n_gated(self) -> dict[str, int]:
        """Gated-out measurements per sensor."""
        return {k: v.n_gated for k, v in self.traces.items()}

    def save(self, path: str | os.PathLike[str], *, compress: bool = False) -> Path:
        """Write the result to ``path`` (``.npz``), atomically, mode 0644.

        Parameters
        ----------
        path : path
            The ``.npz`` file.
        compress : bool
            Deflate the arrays (``np.savez_compressed``). Default False (``np.savez``): a
            result is mostly random doubles, which barely compress (a few per cent) at a
            large cost in time. :meth:`load` reads both.
        """
        path = Path(path)
        arrays: dict[str, np.ndarray] = {}
        for name in ("t", "mean", "cov", "mean_pred", "cov_pred", "cross"):
            arrays[name] = getattr(self, name)
        if self.ess is not None:
            arrays["ess"] = self.ess
        if self.resampled is not None:
            arrays["resampled"] = self.resampled
        sensors = list(self.traces)
        for i, s in enumerate(sensors):
            for f in fields(SensorTrace):
                arrays[f"trace{i}.{f.name}"] = getattr(self.traces[s], f.name)
        meta = {
            "format": _FORMAT,
            "sensors": sensors,
            "n_skipped": self.n_skipped,
            "filter_name": self.filter_name,
            "runtime_s": self.runtime_s,
            "backend": self.backend,
            "backend_reason": self.backend_reason,
            "events": [[e.kind, e.t, e.row, e.detail] for e in self.events],
        }
        if self.cov_pred_states is not None:  # absent: the whole predicted covariance
            meta["cov_pred_states"] = [int(i) for i in self.cov_pred_states]
        arrays["meta"] = np.array(json.dumps(meta))
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                write = np.savez_compressed if compress else np.savez
                write(fh, **arrays)  # type: ignore[arg-type]
            os.chmod(tmp, 0o644)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> FilterResult:
        """Read a result written by :meth:`save`."""
        path = Path(path)
        try:
            data = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise DataError(f"{path}: not a readable roboloc result file ({exc})") from exc
        with data:
            try:
                return cls._from_npz(path, data)
            except (ValueError, KeyError, TypeError) as exc:
                # an object array (pickle refused), a missing member, a malformed meta
                raise DataError(f"{path}: not a readable roboloc result file ({exc})") from exc

    @classmethod
    def _from_npz(cls, path: Path, data: Any) -> FilterResult:
        if "meta" not in data:
            raise DataError(f"{path}: missing key 'meta'; not a roboloc result file")
        meta = json.loads(str(data["meta"]))
        if meta.get("format") != _FORMAT:
            raise DataError(f"{path}: format {meta.get('format')!r}, expected {_FORMAT!r}")
        traces = {}
        for i, s in enumerate(meta["sensors"]):
            traces[s] = SensorTrace(
                **{f.name: data[f"trace{i}.{f.name}"] for f in fields(SensorTrace)}
            )
        return cls(
            t=data["t"],
            mean=data["mean"],
            cov=data["cov"],
            mean_pred=data["mean_pred"],
            cov_pred=data["cov_pred"],
            cross=data["cross"],
            traces=traces,
            ess=data["ess"] if "ess" in data else None,
            resampled=data["resampled"] if "resampled" in data else None,
            n_skipped={k: int(v) for k, v in meta["n_skipped"].items()},
            filter_name=meta["filter_name"],
            runtime_s=float(meta["runtime_s"]),
            backend=str(meta.get("backend", "reference")),
            backend_reason=str(meta.get("backend_reason", "")),
            events=tuple(
                RunEvent(str(k), float(t), int(r), str(d)) for k, t, r, d in meta.get("events", [])
            ),
            cov_pred_states=(
                None
                if meta.get("cov_pred_states") is None
                else tuple(int(i) for i in meta["cov_pred_states"])
            ),
        )
