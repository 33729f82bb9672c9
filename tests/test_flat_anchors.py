"""A 3-D log whose anchors all stand at one height, with nothing but ranges: the tag's height
is not observable, so ``roboloc run`` runs 2-D at a tag height and says so
(``pipeline.localize.height_unobservable``).

Oracles: the rule's decision on logs built to lie on either side of it; the recorded LIAS
trolley run (8 anchors within 4 mm of 1.044 m) against its motion-capture truth, with the
figure the 3-D run gave before (0.63 m, 7 % of epochs in NEES bounds).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pandas as pd
import pytest

from roboloc.cli.main import main
from roboloc.io import read_log
from roboloc.pipeline import RunConfig
from roboloc.pipeline.localize import FLAT_ANCHORS, height_unobservable, plan_run
from roboloc.sim import simulate_to_dir

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """paper_lab_two_heights seed 0 (anchors at two heights), and a copy whose anchors are
    moved to one height (2.5 m) or to within a spread just above the rule's limit."""
    root = tmp_path_factory.mktemp("flat")
    log = simulate_to_dir(ROOT / "examples" / "paper_lab_two_heights.toml", root / "log", 0)
    out = {"two_heights": log}
    a = pd.read_csv(log / "anchors.csv")
    d_xy = (a.x.values[:, None] - a.x.values) ** 2 + (a.y.values[:, None] - a.y.values) ** 2
    extent = float(d_xy.max() ** 0.5)
    for name, z in (
        ("flat", [2.5] * len(a)),
        (
            "just_tilted",
            [2.5 + (1.01 * FLAT_ANCHORS * extent if i == 0 else 0.0) for i in range(len(a))],
        ),
    ):
        d = root / name
        shutil.copytree(log, d)
        b = a.copy()
        b["z"] = z
        b.to_csv(d / "anchors.csv", index=False)
        out[name] = d
    return out


def _why(log_dir: Path, **over: object) -> object:
    cfg = RunConfig.load(overrides={"sensors": ["uwb_range"], **over})
    lg = read_log(log_dir)
    return height_unobservable(cfg, lg, 3 if cfg.dims is None else int(cfg.dims), list(cfg.sensors))


def test_the_rule_decides_on_the_anchors_and_the_sensors(logs: dict[str, Path]) -> None:
    flat = _why(logs["flat"])
    assert isinstance(flat, tuple) and flat[1] == pytest.approx(2.5)
    assert "within 0.000 m in height" in flat[0]
    assert _why(logs["two_heights"]) is None  # 1.2 m apart in height
    assert _why(logs["just_tilted"]) is None  # the spread just above FLAT_ANCHORS
    assert _why(logs["flat"], dims=3) is None  # forced 3-D
    cfg = RunConfig.load(overrides={"sensors": ["uwb_range", "qr"]})
    assert height_unobservable(cfg, read_log(logs["flat"]), 3, ["uwb_range", "qr"]) is None


def test_the_plan_runs_2d_at_the_anchors_height(logs: dict[str, Path]) -> None:
    lg = read_log(logs["flat"])
    plan = plan_run(lg, RunConfig.load(overrides={"sensors": ["uwb_range"]}))
    # the log's own tag height (meta.toml) where it has one, else the anchors' (LIAS below)
    assert plan.resolved["dims"] == 2 and plan.resolved["tag_height"] == lg.meta["tag_height"]
    assert plan.resolved["dims_from"].startswith("log (3), run 2-D: the 4 anchors")
    given = RunConfig.load(overrides={"sensors": ["uwb_range"], "tag_height": 1.1})
    assert plan_run(read_log(logs["flat"]), given).resolved["tag_height"] == 1.1
    three = plan_run(
        read_log(logs["two_heights"]), RunConfig.load(overrides={"sensors": ["uwb_range"]})
    )
    assert three.resolved["dims"] == 3 and three.resolved["dims_from"] == "log"


@pytest.mark.dataset
def test_lias_trolley_with_no_flags(
    datasets_dir: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """``roboloc convert dataset lias_planar``, ``roboloc run LOG --out EST``, ``roboloc
    evaluate``: 2-D at the anchors' mean height 1.045 m, horizontal RMSE 0.072 m and NEES in
    bounds 0.82 (the 3-D run: 0.63 m, 0.07; 2-D at tag height 0: 0.15 m, 0.16)."""
    import tomllib

    from roboloc.io.datasets import DATASETS

    if not (datasets_dir / DATASETS["lias_planar"].folder).is_dir():
        pytest.skip(f"dataset folder {DATASETS['lias_planar'].folder} not found in {datasets_dir}")
    log, est, m_file = tmp_path / "lias", tmp_path / "est", tmp_path / "m.json"
    conv = ["convert", "dataset", "lias_planar", "--path", str(datasets_dir), "--out", str(log)]
    assert main(conv) == 0
    with caplog.at_level("WARNING"):
        assert main(["run", str(log), "--out", str(est)]) == 0
    assert "running 2-D at tag height 1.045 m" in caplog.text  # the anchors' mean height
    assert "dims = 3" in caplog.text
    res = tomllib.loads((est / "run.toml").read_text())["resolved"]
    assert res["dims"] == 2 and res["dims_from"].startswith("log (3), run 2-D")
    assert main(["--quiet", "evaluate", str(est), "--truth", str(log), "--out", str(m_file)]) == 0
    m = json.loads(m_file.read_text())["metrics"]
    assert m["rmse_m"] == pytest.approx(0.0717, abs=0.002)
    assert m["nees_in_bounds_frac"] == pytest.approx(0.820, abs=0.02)
