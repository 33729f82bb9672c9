"""``roboloc demo``: the report folder, its numbers against theory, the CLI contract.

One quick demo (``--quick --seed 3``) is run per test session and shared with
``test_report_browser.py`` through :func:`quick_demo`.
"""

from __future__ import annotations

import copy
import io
import json
import math
import re
import stat
from contextlib import redirect_stdout
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

import pytest
from scipy.stats import chi2

from roboloc.cli.main import main

pytestmark = pytest.mark.xdist_group("roboloc_quick_demo")


def quick_demo(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    """The session's quick demo folder and the ``--json`` document it printed."""
    base = tmp_path_factory.getbasetemp() / "roboloc-quick-demo"
    out = base / "out"
    if not (out / "report.html").exists():
        base.mkdir(exist_ok=True)
        buf = io.StringIO()
        with redirect_stdout(buf):
            rc = main(
                ["--json", "demo", "--out", str(out), "--quick", "--seed", "3", "--workers", "1"]
            )
        assert rc == 0
        (base / "stdout.json").write_text(buf.getvalue(), encoding="utf-8")
    return out, json.loads((base / "stdout.json").read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    return quick_demo(tmp_path_factory)


@pytest.fixture(scope="module")
def summary(demo):
    return json.loads((demo[0] / "summary.json").read_text(encoding="utf-8"))


# --------------------------------------------------------------------------------------------
# an independent reader of the page's numbers
# --------------------------------------------------------------------------------------------

_NUM = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


class _Cells(HTMLParser):
    """(tag, attrs, text) of every td and span.num of a page."""

    def __init__(self) -> None:
        super().__init__()
        self.items: list[tuple[str, dict[str, str], str]] = []
        self._open: list[tuple[str, dict[str, str], list[str]]] = []

    def handle_starttag(self, tag, attrs):
        a = {k: v or "" for k, v in attrs}
        if tag == "td" or (tag == "span" and "num" in a.get("class", "").split()):
            self._open.append((tag, a, []))

    def handle_data(self, data):
        for _, _, buf in self._open:
            buf.append(data)

    def handle_endtag(self, tag):
        if self._open and self._open[-1][0] == tag:
            t, a, buf = self._open.pop()
            self.items.append((t, a, "".join(buf).strip()))


def _lookup(summary: Any, key: str) -> Any:
    cur = summary
    for part in key.split("."):
        cur = cur[int(part)] if isinstance(cur, list) else cur[part]
    return cur


def _flatten(v: Any) -> list[Any]:
    return [x for item in v for x in _flatten(item)] if isinstance(v, list) else [v]


def _matches(text: str, value: float) -> bool:
    """``text`` is ``value`` rounded to the significant digits the text shows."""
    shown = float(text)
    mant = text.lower().split("e")[0].lstrip("+-").replace(".", "").lstrip("0")
    sig = max(len(mant), 1)
    if value == 0.0:
        return shown == 0.0
    exp = math.floor(math.log10(abs(shown))) if shown != 0.0 else 0
    half_ulp = 0.5 * 10.0 ** (exp - sig + 1)
    return abs(shown - value) <= half_ulp * (1 + 1e-9) + 1e-300


def check_page_numbers(page: str, summary: dict[str, Any]) -> list[str]:
    """Every number shown in a table cell or a sentence's number span, against summary.json;
    returns the problems (empty: all numbers trace back to the file)."""
    p = _Cells()
    p.feed(page)
    bad: list[str] = []
    n_checked = 0
    for tag, attrs, text in p.items:
        if "label" in attrs.get("class", "").split():
            continue
        key = attrs.get("data-key")
        if key is None:
            if _NUM.search(text):
                bad.append(f"<{tag}> {text!r} shows a number without a data-key")
            continue
        try:
            values = _flatten(_lookup(summary, key))
        except (KeyError, IndexError, TypeError, ValueError):
            bad.append(f"<{tag} data-key={key!r}>: not in summary.json")
            continue
        if text in ("yes", "no"):
            if values != [text == "yes"]:
                bad.append(f"{key}: shows {text!r}, summary.json has {values}")
            continue
        shown = _NUM.findall(text)
        expected = [v for v in values if isinstance(v, int | float) and not isinstance(v, bool)]
        n_na = text.count("n/a")
        if len(shown) + n_na != len(values):
            bad.append(f"{key}: shows {text!r}, summary.json has {values}")
            continue
        finite = [v for v in values if v is not None and not isinstance(v, str)]
        if len(finite) != len(shown) or not all(
            _matches(s, float(v)) for s, v in zip(shown, finite, strict=True)
        ):
            bad.append(f"{key}: shows {text!r}, summary.json has {values}")
        del expected
        n_checked += 1
    if n_checked == 0:
        bad.append("no numbers found on the page")
    return bad


# --------------------------------------------------------------------------------------------
# the folder
# --------------------------------------------------------------------------------------------


def test_demo_writes_one_report_folder_readable_by_others(demo):
    out, _ = demo
    assert sorted(p.name for p in out.iterdir()) == [
        "comparison",
        "figures",
        "noise.toml",
        "report.html",
        "summary.json",
    ]
    assert sorted(p.name for p in (out / "comparison").iterdir()) == [
        "comparisons.csv",
        "not_applicable.csv",
        "summary.csv",
    ]
    pngs = sorted(out.glob("figures/*.png"))
    assert len(pngs) >= 12
    for png in pngs:
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for p in [out, *out.rglob("*")]:
        mode = stat.S_IMODE(p.stat().st_mode)
        assert mode == (0o755 if p.is_dir() else 0o644), (p, oct(mode))
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".out.")]


def test_report_is_self_contained_and_embeds_every_figure(demo):
    out, _ = demo
    page = (out / "report.html").read_text(encoding="utf-8")
    srcs = re.findall(r'<img[^>]*\ssrc="([^"]*)"', page)
    assert len(srcs) == len(list(out.glob("figures/*.png")))
    assert all(s.startswith("data:image/png;base64,") for s in srcs)
    assert "<script" not in page and "<link" not in page
    assert not re.search(r'(?:src|href)="(?:https?:)?//', page)
    for needle in ("Fig. 3", "Fig. 5", "Fig. 6", "Fig. 7, 8", "Table I", "NEES", "NIS", "95 % CI"):
        assert needle in page, needle


def test_every_number_on_the_page_comes_from_summary_json(demo, summary):
    page = (demo[0] / "report.html").read_text(encoding="utf-8")
    assert check_page_numbers(page, summary) == []


def test_the_number_check_catches_a_changed_cell(demo, summary):
    page = (demo[0] / "report.html").read_text(encoding="utf-8")
    v = summary["uwb"]["per_anchor"]["A2"]["bias"]
    cell = 'data-key="uwb.per_anchor.A2.bias">'
    i = page.index(cell) + len(cell)
    j = page.index("<", i)
    tampered = page[:i] + f"{v + 0.01:.4g}" + page[j:]
    assert any("uwb.per_anchor.A2.bias" in b for b in check_page_numbers(tampered, summary))
    unkeyed = page.replace('<td class="label">A3</td>', "<td>0.123</td>", 1)
    assert any("without a data-key" in b for b in check_page_numbers(unkeyed, summary))


def test_json_output_is_the_summary_and_names_the_report(demo, summary):
    out, doc = demo
    assert doc["report"] == str(out / "report.html")
    assert doc["summary"] == summary
    assert doc["headline"]["advisor: UWB ranging"] == summary["advisor"]["uwb"]["name"]


# --------------------------------------------------------------------------------------------
# the numbers against independent answers
# --------------------------------------------------------------------------------------------


def test_calibrations_recover_the_simulated_parameters(summary):
    from roboloc.calibrate.protocols import ImuTruth, UwbTruth

    truth = UwbTruth().anchor_bias
    per = summary["uwb"]["per_anchor"]
    assert set(per) == set(truth)
    for a, b in truth.items():
        lo, hi = per[a]["bias_ci"]
        se = (hi - lo) / (2 * 1.96)
        assert abs(per[a]["bias"] - b) < 4 * se + 1e-4, a
    imu = ImuTruth().imu
    s = summary["imu"]
    for est, ci, true in (
        ("accel_sigma", "accel_sigma_ci", imu.accel_sigma),
        ("accel_bias_x", "accel_bias_x_ci", imu.accel_bias[0]),
        ("gyro_bias", "gyro_bias_ci", imu.gyro_bias[2]),
    ):
        lo, hi = s[ci]
        assert abs(s[est] - true) < 2 * (hi - lo), est


def test_table1_mean_squares_agree_with_the_recursion(summary):
    t = summary["table1"]
    n = t["n_runs"]
    lo, hi = chi2.ppf([0.0005, 0.9995], n) / n
    assert lo < t["mse_e_final"] / t["C_final"] < hi
    assert lo < t["mse_p_final"] / t["P_final"] < hi
    assert t["K_final"] == pytest.approx(t["K_steady"], rel=1e-6)
    assert t["Q"] == pytest.approx(t["sigma_r"] ** 2)
    # C / P = 1 - K at the optimal gain (eq. 24)
    assert t["reduction_predicted"] == pytest.approx(1.0 - t["K_final"], rel=1e-9)


def test_lab_sis_degenerates_and_sir_tracks(summary):
    tech = summary["lab"]["techniques"]
    sis, sir = tech["PF (SIS, no resampling)"], tech["PF (SIR)"]
    assert sis["degenerate"] and sis["ess_final"] < 2
    assert not sir["degenerate"]
    assert sis["rmse_m"] > 3 * sir["rmse_m"]
    assert sir["rmse_m"] < 1.2 * tech["EKF"]["rmse_m"]


def test_calibrated_noise_file_beats_the_defaults_and_is_consistent(summary):
    c, u = summary["calibrated_run"]["calibrated"], summary["calibrated_run"]["uncalibrated"]
    assert c["rmse_m"] < u["rmse_m"]
    # about 95 % of single-run NEES values inside the 95 % interval of chi-square(2)
    assert 0.85 < c["nees_in_bounds_frac"] <= 1.0
    for k, v in c["nis"].items():
        assert v["n"] > 100, k


def test_self_navigation_nees_counts_match_the_bounds(summary):
    s = summary["self_navigation"]
    n = s["n_seeds"]
    lo, hi = chi2.ppf([0.025, 0.975], 2 * n) / n
    assert s["nees_bounds"] == pytest.approx([lo, hi])
    assert [d["speed"] for d in s["speeds"]] == [1.0, 0.5]
    for d in s["speeds"]:
        assert d["ci_t_mm"][0] < d["mean_error_mm"] < d["ci_t_mm"][1]


def test_comparison_rows_match_the_campaign_csv_and_name_what_cannot_run(demo, summary):
    import pandas as pd

    c = summary["comparison"]
    assert c["status"] == "done"
    csv = pd.read_csv(demo[0] / "comparison" / "summary.csv")
    by = {(r.filter, r.sensors, int(r.dims)): r for r in csv.itertuples()}
    assert len(c["rows"]) == len(csv) >= 4
    for row in c["rows"]:
        r = by[(row["filter"], row["sensors"], row["dims"])]
        assert row["n"] == r.n_ok == c["n_seeds"]
        assert row["rmse_mean"] == pytest.approx(r.rmse_m_mean, rel=1e-12)
        # the seeds' mean RMSE inside its bootstrap interval
        assert row["rmse_ci"][0] <= row["rmse_mean"] <= row["rmse_ci"][1]
    # a linear KF cannot take ranges: listed with its reason, never silently dropped
    assert any(s.startswith("kf / uwb_range / 2-D") and "linear" in s for s in c["not_applicable"])
    assert [r["rmse_mean"] for r in c["rows"]] == sorted(r["rmse_mean"] for r in c["rows"])


# --------------------------------------------------------------------------------------------
# the sentences are computed from the numbers
# --------------------------------------------------------------------------------------------


def test_sentences_follow_the_numbers(demo, summary):
    from roboloc.report.demo import demo_report_html

    figs = {p.stem: p.read_bytes() for p in (demo[0] / "figures").glob("*.png")}
    s = copy.deepcopy(summary)
    s["process"]["x"]["mean_ci"] = [-0.01, 0.02]
    s["self_navigation"]["welch_p"] = 0.5
    s["self_navigation"]["perm_p"] = 0.5
    page = demo_report_html(s, figs)
    assert "includes 0: no significant bias" in page
    assert "the difference is not significant" in page
    s["process"]["x"]["mean_ci"] = [0.001, 0.02]
    s["self_navigation"]["welch_p"] = 0.001
    s["self_navigation"]["perm_p"] = 0.001
    fast, slow = s["self_navigation"]["speeds"]
    slow["mean_error_mm"] = fast["mean_error_mm"] - 1.0  # now the slow run is better
    page = demo_report_html(s, figs)
    assert "excludes 0, so the drive overshoots" in page
    assert "0.5 m/s is better, the opposite of the paper" in page
    assert check_page_numbers(page, s) == []


# --------------------------------------------------------------------------------------------
# the CLI contract
# --------------------------------------------------------------------------------------------


def test_demo_refuses_to_overwrite_with_the_cli_words(demo, capsys):
    out, _ = demo
    before = sorted(p.name for p in out.rglob("*"))
    assert main(["demo", "--out", str(out), "--quick"]) == 1
    err = capsys.readouterr().err
    assert "already exists" in err and "--overwrite" in err and err.count("\n") == 1
    assert sorted(p.name for p in out.rglob("*")) == before


def test_a_failed_write_leaves_the_old_folder_and_no_debris(demo, summary, tmp_path, monkeypatch):
    import roboloc.experiments.demo as dm
    from roboloc.calibrate.noisefile import NoiseModel

    figs = {p.stem: p.read_bytes() for p in (demo[0] / "figures").glob("*.png")}
    nm = NoiseModel.load(demo[0] / "noise.toml")
    out = tmp_path / "demo"
    out.mkdir()
    (out / "keep.txt").write_text("old", encoding="utf-8")

    def boom(root):
        assert (root / "report.html").exists()  # fails after the page is written
        raise OSError("disk full")

    monkeypatch.setattr(dm, "_chmod_tree", boom)
    with pytest.raises(OSError, match="disk full"):
        dm.write_demo(out, summary, figs, nm, overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demo"]
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]
    monkeypatch.undo()
    dm.write_demo(out, summary, figs, nm, overwrite=True)
    assert sorted(p.name for p in out.iterdir()) == [
        "figures",
        "noise.toml",
        "report.html",
        "summary.json",
    ]
    assert json.loads((out / "summary.json").read_text(encoding="utf-8")) == summary


def test_exit_codes_and_bad_arguments(capsys):
    assert main(["no-such-command"]) == 2
    assert main(["demo", "--seed", "x"]) == 2
    assert main(["demo", "--seed", "-1", "--out", "/nonexistent-roboloc/x"]) == 1
    assert "--seed" in capsys.readouterr().err


def test_help_shows_an_example_and_is_fast_to_import():
    """`roboloc --help` must not import the numeric stack (lazy imports)."""
    import subprocess
    import sys

    code = (
        "import sys; from roboloc.cli.main import app; "
        "print(any(m in sys.modules for m in ('scipy', 'numba', 'pandas', 'matplotlib')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
    buf = io.StringIO()
    with redirect_stdout(buf):
        main(["demo", "--help"])
    assert "Example: roboloc demo" in buf.getvalue()
