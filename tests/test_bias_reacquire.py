"""Bias re-acquisition of the Gaussian filters (issue 10, two_floor; docs/robust.md).

After ``after`` consecutive gate rejections of the measurements on one bias state, the run
adds ``variance`` to that state's variance at the end of the epoch and restarts the count
(:class:`~roboloc.filters.robust.BiasReacquire`). Checked here:

* by hand on a log whose anchor biases jump (1.5 m and -1.2 m): the flagged epochs are those
  where an independent count of the anchor's consecutive rejections (from the trace) reaches
  ``after``, restarting after each; at those epochs (one range each) the filtered covariance
  is the predicted one plus ``variance`` on exactly that diagonal entry; at the other gated
  epochs it is the predicted one;
* the compiled Gaussian backend equals the reference loop to 1e-9 with it firing (EKF, UKF,
  the default blocks and the chunked ``pred_cov_states`` path), events included;
* off (None) gives bit for bit the numbers of a re-acquisition that never fires, on both
  paths (the bookkeeping changes no arithmetic);
* the configuration key, its default and its validation.
"""

from __future__ import annotations

import numpy as np
import pytest

from roboloc.core.belief import Gaussian
from roboloc.core.model import StateSpaceModel
from roboloc.core.result import FilterResult
from roboloc.core.stream import Measurement, Stream
from roboloc.errors import ConfigError
from roboloc.filters.ekf import ExtendedKalmanFilter
from roboloc.filters.robust import REACQUIRE_EVENT, BiasReacquire
from roboloc.filters.run import run_filter
from roboloc.filters.ukf import UnscentedKalmanFilter
from roboloc.models import ConstantVelocity, PositionFix, UwbRange
from roboloc.models.augment import BiasedRange, RangeBiasMotion, bias_index_of
from roboloc.models.noise import Gaussian1D
from roboloc.pipeline.config import RunConfig

ANCHORS = [(0.0, 0.0), (8.0, 0.0), (8.0, 6.0), (0.0, 6.0)]
JUMPS = {1: (4.0, 1.5), 3: (7.0, -1.2)}  # anchor: (time s, its bias after it, m)
GATES = {f"uwb/{i}": 0.999 for i in range(4)}


def model() -> StateSpaceModel:
    motion = RangeBiasMotion(ConstantVelocity(2, 0.5), 4, 0.01)
    sens: dict[str, object] = {
        f"uwb/{i}": BiasedRange(UwbRange(a, state_dim=4, noise=Gaussian1D(0.1)), 4 + i, 8)
        for i, a in enumerate(ANCHORS)
    }
    sens["qr"] = PositionFix(state_dim=8, sigma=0.05)
    return StateSpaceModel(motion, sens)


def stream(
    seed: int = 3,
    T: int = 120,
    dt: float = 0.1,
    steps: dict[int, tuple[float, float]] | None = None,
) -> Stream:
    """A robot at 0.3 m/s; anchor i ranged at k dt + 0.02 i (one range per epoch), a position
    fix every 0.5 s; the biases of anchors 1 and 3 jump (``steps``: anchor -> (time s, its
    bias from then on, m); default JUMPS)."""
    steps = JUMPS if steps is None else steps
    rng = np.random.default_rng(seed)
    ms = []
    for k in range(T):
        t = k * dt
        p = np.array([2.0 + 0.3 * t, 2.0 + 0.1 * t])
        for i, a in enumerate(ANCHORS):
            ti = t + 0.02 * i
            b = steps[i][1] if i in steps and ti >= steps[i][0] else 0.0
            z = float(np.hypot(*(p - np.asarray(a)))) + b + 0.1 * rng.standard_normal()
            ms.append(Measurement(ti, f"uwb/{i}", np.array([z])))
        if k % 5 == 0:
            ms.append(Measurement(t + 0.09, "qr", p + 0.05 * rng.standard_normal(2)))
    return Stream(ms)


def prior() -> Gaussian:
    return Gaussian(
        np.array([2.0, 2.0, 0.3, 0.1, 0.0, 0.0, 0.0, 0.0]),
        np.diag([0.04, 0.04, 0.25, 0.25, 0.09, 0.09, 0.09, 0.09]),
    )


MODEL, STREAM = model(), stream()
SPEC = BiasReacquire(3, 0.04)


def expected_flags(accepted: np.ndarray, after: int) -> list[int]:
    """Positions in one sensor's trace where the count of consecutive rejections reaches
    ``after`` (the count restarts there and at every accepted update)."""
    out, c = [], 0
    for i, acc in enumerate(accepted.tolist()):
        c = 0 if acc else c + 1
        if c == after:
            out.append(i)
            c = 0
    return out


@pytest.fixture(scope="module")
def ekf_ref() -> FilterResult:
    filt = ExtendedKalmanFilter(reacquire=SPEC)
    return run_filter(filt, MODEL, prior(), STREAM, gate_prob=GATES, backend="reference")


def test_injection_by_hand(ekf_ref: FilterResult) -> None:
    res = ekf_ref
    flagged_rows: list[int] = []
    for s, (_, _) in JUMPS.items():
        name = f"uwb/{s}"
        tr = res.traces[name]
        b = bias_index_of(MODEL.sensors[name])
        assert b == 4 + s
        flags = expected_flags(tr.accepted, SPEC.after)
        # the jumps are large against 0.2 m: the count restarts and triggers again
        assert len(flags) >= 2, (name, flags)
        rows = tr.row[flags]
        flagged_rows += rows.tolist()
        E = np.zeros((8, 8))
        E[b, b] = SPEC.variance
        for k in rows.tolist():  # one range in the epoch, gated: P = P_pred + v e_b e_b^T
            np.testing.assert_allclose(res.cov[k] - res.cov_pred[k], E, rtol=0, atol=1e-12)
            np.testing.assert_array_equal(res.mean[k], res.mean_pred[k])
        others = sorted(set(tr.row[~tr.accepted].tolist()) - set(rows.tolist()))
        assert others
        for k in others:  # gated, no re-acquisition: the predicted moments
            np.testing.assert_array_equal(res.cov[k], res.cov_pred[k])
    ev = [e for e in res.events if e.kind == REACQUIRE_EVENT]
    assert sorted(e.row for e in ev) == sorted(flagged_rows)
    assert all("re-acquired after 3 consecutive gated updates" in e.detail for e in ev)
    assert {e.detail.split("'")[1] for e in ev} == {"uwb/1", "uwb/3"}


def test_reacquisition_re_estimates_the_jumped_bias(ekf_ref: FilterResult) -> None:
    """With it the jumped biases are learnt; without it they are not (the gate holds them)."""
    off = run_filter(ExtendedKalmanFilter(), MODEL, prior(), STREAM, gate_prob=GATES)
    for s, (_, b_after) in JUMPS.items():
        assert abs(ekf_ref.mean[-1, 4 + s] - b_after) < 0.2
        assert abs(off.mean[-1, 4 + s] - b_after) > 0.5


def _same(a: FilterResult, b: FilterResult, atol: float = 1e-9) -> None:
    for f in ("t", "mean", "cov", "mean_pred", "cov_pred"):
        x, y = getattr(a, f), getattr(b, f)
        assert x.shape == y.shape, f
        np.testing.assert_allclose(x, y, rtol=0, atol=atol, err_msg=f)
    for s in a.traces:
        assert np.array_equal(a.traces[s].accepted, b.traces[s].accepted), s
        np.testing.assert_allclose(a.traces[s].nis, b.traces[s].nis, rtol=0, atol=atol)
    assert a.events == b.events


@pytest.mark.parametrize("cls", [ExtendedKalmanFilter, UnscentedKalmanFilter])
def test_compiled_equals_reference_with_reacquisition(cls: type) -> None:
    filt = cls(reacquire=SPEC)
    ref = run_filter(filt, MODEL, prior(), STREAM, gate_prob=GATES, backend="reference")
    fast = run_filter(filt, MODEL, prior(), STREAM, gate_prob=GATES, backend="compiled")
    assert ref.backend == "reference" and fast.backend == "gaussian"
    assert sum(e.kind == REACQUIRE_EVENT for e in ref.events) >= 4
    _same(ref, fast)
    # the chunked path (only a block of the predicted covariance kept)
    r2, f2 = (
        run_filter(
            filt, MODEL, prior(), STREAM, gate_prob=GATES, backend=be, pred_cov_states=(0, 1)
        )
        for be in ("reference", "compiled")
    )
    _same(r2, f2)
    np.testing.assert_array_equal(f2.mean, fast.mean)


@pytest.mark.parametrize("backend", ["reference", "compiled"])
@pytest.mark.parametrize("cls", [ExtendedKalmanFilter, UnscentedKalmanFilter])
def test_off_changes_nothing(cls: type, backend: str) -> None:
    """Off (None) gives bit for bit the numbers of a re-acquisition that never fires (a count
    the run cannot reach): the bookkeeping alone changes no arithmetic, on either path."""
    off = run_filter(cls(), MODEL, prior(), STREAM, gate_prob=GATES, backend=backend)
    idle = cls(reacquire=BiasReacquire(after=10**9, variance=0.09))
    never = run_filter(idle, MODEL, prior(), STREAM, gate_prob=GATES, backend=backend)
    assert not any(e.kind == REACQUIRE_EVENT for e in off.events + never.events)
    np.testing.assert_array_equal(off.mean, never.mean)
    np.testing.assert_array_equal(off.cov, never.cov)
    # and the log does gate: with re-acquisition on (after 3) the numbers move
    on = run_filter(
        cls(reacquire=BiasReacquire(after=3, variance=0.09)),
        MODEL,
        prior(),
        STREAM,
        gate_prob=GATES,
        backend=backend,
    )
    assert np.max(np.abs(on.mean - off.mean)) > 1e-3


def test_config_key_default_and_validation() -> None:
    from roboloc.pipeline.build import reacquire_option

    class Ctx:
        def __init__(self, cfg: RunConfig) -> None:
            self.cfg = cfg

    cfg = RunConfig.load()
    assert cfg.bias.reacquire_after == 4 and cfg.bias.reacquire_sigma == 0.0
    got = reacquire_option(Ctx(cfg))["reacquire"]  # type: ignore[arg-type]
    assert got == BiasReacquire(4, cfg.bias.range_sigma0**2)
    off = RunConfig.load(overrides={"bias": {"reacquire_after": 0}})
    assert reacquire_option(Ctx(off)) == {}  # type: ignore[arg-type]
    sd = RunConfig.load(overrides={"bias": {"reacquire_after": 2, "reacquire_sigma": 0.5}})
    assert reacquire_option(Ctx(sd))["reacquire"] == BiasReacquire(2, 0.25)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="reacquire_after"):
        RunConfig.load(overrides={"bias": {"reacquire_after": -1}})
    with pytest.raises(ConfigError, match="reacquire_sigma"):
        RunConfig.load(overrides={"bias": {"reacquire_sigma": -0.1}})
    for bad in (0, -2, 1.5, True):
        with pytest.raises(ConfigError, match="reacquire_after"):
            BiasReacquire(bad, 0.1)  # type: ignore[arg-type]
    for bad_v in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ConfigError, match="variance"):
            BiasReacquire(2, bad_v)
    with pytest.raises(ConfigError, match="reacquire"):
        ExtendedKalmanFilter(reacquire=3)  # type: ignore[arg-type]


def test_error_state_ekf_refuses_it() -> None:
    """The compiled ESKF does not carry the count: refused rather than run differently."""
    from roboloc.filters.eskf import ErrorStateEKF

    with pytest.raises(ConfigError, match="ErrorStateEKF does not re-acquire"):
        run_filter(ErrorStateEKF(reacquire=SPEC), MODEL, prior(), STREAM, gate_prob=GATES)
