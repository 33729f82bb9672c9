"""The warnings of ``roboloc run``'s summary, read from run.toml.

The particle filter on the 3-D strapdown model is the one technique the default campaign shows
failing on every replicate (docs/comparison.md: 1-50 m in a 9 m x 6 m room), so its summary
says so whatever the run's own events were, and only for that combination.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from roboloc.cli._summary import read_run_summary


def _run_toml(folder: Path, filt: str, motion: str) -> Path:
    folder.mkdir()
    (folder / "run.toml").write_text(
        f'[resolved]\nfilter = "{filt}"\nmotion = "{motion}"\ndims = 3\n'
        "[n_updates]\nqr = 17\n[n_gated]\nqr = 0\n",
        encoding="utf-8",
    )
    return folder


@pytest.mark.parametrize(
    ("filt", "motion", "warned"),
    [
        ("pf", "inertial3d", True),
        ("ekf", "inertial3d", False),
        ("pf", "inertial", False),
        ("pf", "constant_velocity", False),
    ],
)
def test_pf_on_the_strapdown_model_is_flagged(
    tmp_path: Path, filt: str, motion: str, warned: bool
) -> None:
    s = read_run_summary(_run_toml(tmp_path / "est", filt, motion))
    flagged = [w for w in s["warnings"] if "3-D strapdown model" in w]
    assert bool(flagged) is warned
    assert s["warnings"] == flagged  # nothing else in this clean run.toml is worth a warning
