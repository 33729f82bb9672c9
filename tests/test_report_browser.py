"""The demo report is a web page, so it is tested as one: headless Chromium renders it, every
figure must have loaded, no console error may appear, and a screenshot is saved.

Skipped with a message where no Chromium is installed (CI installs Debian's ``chromium``).
The checker is first shown to catch a broken image and a console error on a small bad page.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

from test_demo_cli import quick_demo

pytestmark = pytest.mark.xdist_group("roboloc_quick_demo")

_CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")

# Inserted at the start of the body of a copy of the page (the report itself has no
# scripts): records failed loads and console errors, and after the load event writes the
# image census into the DOM.
_PROBE = """
<script>
window.__errs = [];
window.addEventListener('error', function (e) {
  var t = e.target && e.target.tagName ? e.target.tagName + ' ' : '';
  window.__errs.push('error: ' + t + (e.message || ''));
}, true);
var __ce = console.error;
console.error = function () {
  window.__errs.push('console.error: ' + Array.prototype.join.call(arguments, ' '));
  __ce.apply(console, arguments);
};
window.addEventListener('load', function () {
  var imgs = Array.prototype.slice.call(document.images);
  var ok = imgs.filter(function (i) { return i.complete && i.naturalWidth > 0; }).length;
  var d = document.createElement('pre');
  d.id = 'roboloc-probe';
  d.textContent = 'images=' + imgs.length + ' loaded=' + ok + ' errors=' + window.__errs.length
    + '\\n' + window.__errs.join('\\n');
  document.body.appendChild(d);
});
</script>
"""


def _chromium() -> str | None:
    for name in _CANDIDATES:
        path = shutil.which(name)
        if path:
            return path
    return None


def _render(page: Path, work: Path) -> tuple[int, int, int, str, str]:
    """(images, loaded, errors, probe text, chromium stderr) of ``page`` with the probe."""
    exe = _chromium()
    assert exe is not None
    probed = work / f"probed-{page.name}"
    html = page.read_text(encoding="utf-8")
    probed.write_text(
        re.sub(r"<body[^>]*>", lambda m: m.group(0) + _PROBE, html, count=1), encoding="utf-8"
    )
    args = [
        exe,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--enable-logging=stderr",
        "--v=0",
        f"--user-data-dir={work / 'profile'}",
        "--virtual-time-budget=10000",
        "--dump-dom",
        probed.as_uri(),
    ]
    proc = subprocess.run(args, capture_output=True, text=True, timeout=180, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    m = re.search(r"images=(\d+) loaded=(\d+) errors=(\d+)([^<]*)", proc.stdout)
    assert m, "the probe did not run: " + proc.stdout[-500:] + proc.stderr[-1000:]
    return int(m[1]), int(m[2]), int(m[3]), m[4], proc.stderr


def _console_errors(stderr: str) -> list[str]:
    """Console messages and load errors Chromium logs for the page (``--enable-logging``
    writes every console message as an ``INFO:CONSOLE`` line without its level; the report
    has no scripts, so any console line is a problem). Its own dbus / GPU noise is not."""
    return [
        line
        for line in stderr.splitlines()
        if ":CONSOLE" in line or "Uncaught" in line or "Failed to load resource" in line
    ]


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    if _chromium() is None:
        pytest.skip(
            "no Chromium found (looked for " + ", ".join(_CANDIDATES) + "); "
            "install Debian's chromium to run the browser test of the report"
        )
    return quick_demo(tmp_path_factory)[0]


def test_the_probe_catches_a_broken_image_and_a_console_error(demo_dir, tmp_path):
    bad = tmp_path / "bad.html"
    bad.write_text(
        "<!DOCTYPE html><html><body>"
        '<img src="data:image/png;base64,bm90IGEgcG5n">'
        '<img src="data:image/png;base64,'
        "iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAYAAAAfFcSJAAAADUlEQVR42mNk+M9QDwADhgGAWjR9awAAAABJRU5ErkJggg=="
        '">'
        '<script>console.error("boom")</script></body></html>',
        encoding="utf-8",
    )
    n, ok, n_err, text, stderr = _render(bad, tmp_path)
    assert (n, ok) == (2, 1)
    assert n_err >= 2 and "boom" in text and "error: IMG" in text
    assert any("boom" in line for line in _console_errors(stderr)), stderr[-3000:]


def test_report_renders_with_every_figure_and_no_console_error(demo_dir, tmp_path):
    page = demo_dir / "report.html"
    n_png = len(list((demo_dir / "figures").glob("*.png")))
    n, ok, n_err, text, stderr = _render(page, tmp_path)
    assert n == n_png and ok == n, f"{ok} of {n} images loaded ({n_png} figures)"
    assert n_err == 0, text
    assert _console_errors(stderr) == []


def test_report_screenshot(demo_dir, tmp_path):
    exe = _chromium()
    shot = tmp_path / "report.png"
    proc = subprocess.run(
        [
            exe or "chromium",
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--hide-scrollbars",
            f"--user-data-dir={tmp_path / 'profile'}",
            "--window-size=1200,4000",
            f"--screenshot={shot}",
            (demo_dir / "report.html").as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=180,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    from matplotlib.image import imread

    img = imread(shot)
    assert img.shape[:2] == (4000, 1200)
    # not a blank page: the rendered text and figures give many distinct grey levels
    grey = (img[..., :3].mean(axis=2) * 255).astype(int)
    assert len(set(grey.ravel().tolist())) > 50
    print(f"screenshot: {shot}")
