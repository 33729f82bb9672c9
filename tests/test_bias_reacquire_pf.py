"""Bias re-acquisition of the particle filter (issue 10, two_floor; docs/robust.md).

The log and the count are those of ``tests/test_bias_reacquire.py`` (anchors 1 and 3 jump by
1.5 m and -1.2 m). After ``after`` consecutive gate rejections of the ranges on one bias
state, every particle's entry of that state gets an independent ``N(0, variance)`` draw at
the end of the epoch. Checked here, on the compiled backend and on the reference loop:

* the flagged updates are exactly those where an independent count of the anchor's
  consecutive rejections (from its own trace) reaches ``after``, and the events say so;
* at a flagged epoch with one (gated) range the set's spread in that bias state grows by
  ``variance``: exactly (its expected covariance) on the compiled path, within a bound of the
  sampling error of the draw on the reference path;
* with it the PF learns the jumped biases; without it it does not;
* off (None) gives bit for bit the numbers of a re-acquisition that never fires;
* the compiled run in blocks of any size gives the numbers of one block (the counts cross
  the blocks);
* the pipeline gives the PF the packaged default.
"""

from __future__ import annotations

import numpy as np
import pytest

from roboloc.core.result import FilterResult
from roboloc.core.schedule import compile_stream
from roboloc.filters.backends import particle as backend
from roboloc.filters.particle import ParticleFilter
from roboloc.filters.robust import REACQUIRE_EVENT, BiasReacquire
from roboloc.filters.run import run_filter
from roboloc.models.augment import bias_index_of
from test_bias_reacquire import GATES, JUMPS, MODEL, SPEC, STREAM, expected_flags, prior

N = 4000


def pf(spec: BiasReacquire | None = SPEC, n: int = N) -> ParticleFilter:
    return ParticleFilter(n, regularize=True, reacquire=spec)


def go(filt: ParticleFilter, be: str, seed: int = 5) -> FilterResult:
    return run_filter(filt, MODEL, prior(), STREAM, rng=seed, gate_prob=GATES, backend=be)


@pytest.fixture(scope="module", params=["reference", "compiled"])
def on(request: pytest.FixtureRequest) -> FilterResult:
    res = go(pf(), request.param)
    assert res.backend == ("reference" if request.param == "reference" else "particle")
    return res


def test_flags_follow_the_trace_count(on: FilterResult) -> None:
    flagged = []
    for s in JUMPS:
        name = f"uwb/{s}"
        tr = on.traces[name]
        flags = expected_flags(tr.accepted, SPEC.after)
        assert len(flags) >= 1, name
        flagged += [(int(r), name) for r in tr.row[flags]]
    ev = [e for e in on.events if e.kind == REACQUIRE_EVENT]
    assert sorted((e.row, e.detail.split("'")[1]) for e in ev) == sorted(flagged)
    assert all("re-acquired after 3 consecutive gated updates" in e.detail for e in ev)


def _single_gated_flagged_epochs(res: FilterResult) -> list[tuple[int, int]]:
    """(epoch, bias state) of the flagged epochs whose only update is that gated range."""
    rows_all = np.concatenate([tr.row for tr in res.traces.values()])
    per_epoch = np.bincount(rows_all, minlength=res.t.shape[0])
    out = []
    for e in res.events:
        if e.kind == REACQUIRE_EVENT and per_epoch[e.row] == 1:
            name = e.detail.split("'")[1]
            b = bias_index_of(MODEL.sensors[name])
            assert b is not None
            out.append((e.row, b))
    assert out
    return out


def test_the_spread_grows_by_the_variance(on: FilterResult) -> None:
    v = SPEC.variance
    for k, b in _single_gated_flagged_epochs(on):
        grown = on.cov[k, b, b] - on.cov_pred[k, b, b]
        if on.backend == "particle":
            # the broadened set's expected covariance; nothing else moves
            assert grown == pytest.approx(v, rel=1e-9)
            d = on.cov[k] - on.cov_pred[k]
            d[b, b] = 0.0
            np.testing.assert_allclose(d, 0.0, atol=1e-12)
            np.testing.assert_array_equal(on.mean[k], on.mean_pred[k])
        else:
            # realised: the sample variance of the draws plus twice their sample covariance
            # with the state; sd ~ v sqrt(2 / ess) + 2 sqrt(P_bb v / ess)
            ess = float(on.ess[k])
            sd = v * np.sqrt(2.0 / ess) + 2.0 * np.sqrt(on.cov_pred[k, b, b] * v / ess)
            assert abs(grown - v) < 5.0 * sd, (k, b, grown, sd)


def test_reacquisition_re_estimates_the_jumped_bias(on: FilterResult) -> None:
    be = "reference" if on.backend == "reference" else "compiled"
    off = go(pf(None), be)
    for s, (_, b_after) in JUMPS.items():
        assert abs(on.mean[-1, 4 + s] - b_after) < 0.2
        assert abs(off.mean[-1, 4 + s] - b_after) > 0.5


@pytest.mark.parametrize("be", ["reference", "compiled"])
def test_off_changes_nothing(be: str) -> None:
    off = go(pf(None, 1000), be)
    never = go(pf(BiasReacquire(after=10**9, variance=0.09), 1000), be)
    assert not any(e.kind == REACQUIRE_EVENT for e in off.events + never.events)
    np.testing.assert_array_equal(off.mean, never.mean)
    np.testing.assert_array_equal(off.cov, never.cov)


def test_blocks_carry_the_counts() -> None:
    sched = compile_stream(STREAM, MODEL, "raise")
    gates = {nm: float(v) for nm, v in _gates().items()}

    def run(block: int | None) -> FilterResult:
        return backend.run(
            pf(), MODEL, prior(), sched, rng=np.random.default_rng(5), gates=gates, block=block
        )

    whole = run(10**9)
    assert sum(e.kind == REACQUIRE_EVENT for e in whole.events) >= 2
    for block in (1, 4):
        r = run(block)
        np.testing.assert_array_equal(whole.mean, r.mean)
        np.testing.assert_array_equal(whole.cov, r.cov)
        assert whole.events == r.events


def _gates() -> dict[str, float]:
    from roboloc.filters.run import gate_thresholds

    return gate_thresholds(GATES, MODEL)


def test_the_pipeline_gives_the_pf_the_default() -> None:
    from roboloc.pipeline.build import _pf
    from roboloc.pipeline.config import RunConfig

    class Ctx:
        def __init__(self, cfg: RunConfig) -> None:
            self.cfg, self.dims = cfg, 2

    # (the bias jumps read the log's measurement intervals, which this context has not)
    cfg = RunConfig.load(overrides={"bias": {"jump_time": 0.0}})
    got = _pf(Ctx(cfg), MODEL.motion, MODEL.sensors, prior())  # type: ignore[arg-type]
    assert got.reacquire == BiasReacquire(4, cfg.bias.range_sigma0**2)
    off = RunConfig.load(overrides={"bias": {"reacquire_after": 0, "jump_time": 0.0}})
    assert _pf(Ctx(off), MODEL.motion, MODEL.sensors, prior()).reacquire is None  # type: ignore[arg-type]


def test_no_reacquisition_without_redundancy() -> None:
    """Fewer than dims + 2 biased sensors: re-opening one bias leaves no redundancy, so the
    pipeline does not re-acquire (any filter)."""
    from roboloc.pipeline.build import reacquire_choice, reacquire_option
    from roboloc.pipeline.config import RunConfig

    class Ctx:
        def __init__(self, cfg: RunConfig, dims: int) -> None:
            self.cfg, self.dims = cfg, dims

    cfg = RunConfig.load()
    four = {f"uwb/{i}": MODEL.sensors[f"uwb/{i}"] for i in range(4)}
    three = {f"uwb/{i}": MODEL.sensors[f"uwb/{i}"] for i in range(3)}
    with_fix = {**three, "qr": MODEL.sensors["qr"]}  # a sensor without a bias state
    assert reacquire_option(Ctx(cfg, 2), four)["reacquire"].after == 4  # type: ignore[arg-type]
    assert reacquire_option(Ctx(cfg, 3), four) == {}  # type: ignore[arg-type]
    spec, why = reacquire_choice(Ctx(cfg, 3), four)  # type: ignore[arg-type]
    assert spec is None and why.startswith("off: 4 sensors with a bias state in 3-D; it needs >= 5")
    assert reacquire_option(Ctx(cfg, 2), three) == {}  # type: ignore[arg-type]
    assert reacquire_option(Ctx(cfg, 2), with_fix) == {}  # type: ignore[arg-type]
