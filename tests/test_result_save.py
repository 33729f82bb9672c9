"""FilterResult.save: uncompressed by default, compressed on request; load reads both.

Independent answer: the zip directory of the written file (``zipfile``: how each member is
stored) and the arrays written, compared bit for bit after ``load``.
"""

from __future__ import annotations

import stat
import zipfile
from pathlib import Path

import numpy as np
import pytest

from roboloc.core.result import FilterResult, SensorTrace
from roboloc.errors import DataError


def _result(seed: int = 0, T: int = 300, n: int = 4) -> FilterResult:
    rng = np.random.default_rng(seed)
    trace = SensorTrace(
        t=np.arange(T, dtype=float),
        row=np.arange(T),
        innovation=rng.normal(size=(T, 1)),
        S=np.ones((T, 1, 1)),
        nis=rng.random(T),
        loglik=rng.normal(size=T),
        accepted=rng.random(T) > 0.3,
    )
    return FilterResult(
        t=np.arange(T, dtype=float),
        mean=rng.normal(size=(T, n)),
        cov=rng.normal(size=(T, n, n)),
        mean_pred=rng.normal(size=(T, n)),
        cov_pred=rng.normal(size=(T, n, n)),
        cross=np.full((T, n, n), np.nan),
        traces={"uwb_range/A1": trace},
        n_skipped={"uwb_range/A1": 1},
        filter_name="ekf",
        runtime_s=0.25,
    )


def _same(a: FilterResult, b: FilterResult) -> None:
    for name in ("t", "mean", "cov", "mean_pred", "cov_pred", "cross"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    for f in ("t", "row", "innovation", "S", "nis", "loglik", "accepted"):
        np.testing.assert_array_equal(
            getattr(a.traces["uwb_range/A1"], f), getattr(b.traces["uwb_range/A1"], f)
        )
    assert a.n_skipped == b.n_skipped and a.filter_name == b.filter_name


def _methods(p: Path) -> set[int]:
    with zipfile.ZipFile(p) as z:
        return {i.compress_type for i in z.infolist()}


@pytest.mark.parametrize("compress", [False, True])
def test_save_stores_or_deflates_and_loads_back(tmp_path: Path, compress: bool) -> None:
    r = _result()
    p = r.save(tmp_path / "result.npz", compress=compress)
    want = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    assert _methods(p) == {want}
    assert stat.S_IMODE(p.stat().st_mode) == 0o644
    assert [x.name for x in tmp_path.iterdir()] == ["result.npz"]  # no temp file left
    _same(FilterResult.load(p), r)


def test_default_is_uncompressed_and_old_compressed_files_read(tmp_path: Path) -> None:
    r = _result(1)
    p = r.save(tmp_path / "new.npz")
    assert _methods(p) == {zipfile.ZIP_STORED}
    # a file as the writer made it before (np.savez_compressed of the same members)
    old = tmp_path / "old.npz"
    with np.load(p, allow_pickle=False) as d:
        members = {k: d[k] for k in d.files}
    np.savez_compressed(old, **members)  # type: ignore[arg-type]
    assert _methods(old) == {zipfile.ZIP_DEFLATED}
    _same(FilterResult.load(old), r)
    # object arrays (pickles) are refused: allow_pickle=False
    bad = tmp_path / "bad.npz"
    np.savez(bad, meta=np.array([{"a": 1}], dtype=object))
    with pytest.raises(DataError, match=r"bad\.npz: not a readable roboloc result file"):
        FilterResult.load(bad)
