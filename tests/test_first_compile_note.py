"""The first run of a compiled backend on a machine says that it is compiling.

Independent answer: numba's on-disk cache itself. With an empty ``NUMBA_CACHE_DIR`` the first
``roboloc run`` compiles the kernels (and must say so before the minute-long silence); the
second run in the same cache loads them (and must not). The grid is the backend with the
shortest compile (~15 s).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from roboloc.sim import simulate_to_dir
from roboloc.sim.scenario import parse_scenario

REPO = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-c", "import sys; from roboloc.cli.main import main; sys.exit(main())"]
NOTE = "compiling the grid backend's kernels for this machine"


@pytest.mark.slow
def test_first_run_says_it_compiles_and_the_second_does_not(tmp_path: Path) -> None:
    data = tomllib.loads((REPO / "examples" / "paper_lab.toml").read_text(encoding="utf-8"))
    data["trajectory"]["n_rays"] = 1
    sc = parse_scenario(data, file="examples/paper_lab.toml", base_dir=REPO / "examples")
    simulate_to_dir(sc, tmp_path / "log", 0, fmt="parquet")
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba-cache")}
    seen = []
    for k in (1, 2):
        r = subprocess.run(
            [
                *CLI,
                "run",
                str(tmp_path / "log"),
                "--filter",
                "grid",
                "--out",
                str(tmp_path / f"e{k}"),
            ],
            env=env,
            capture_output=True,
            text=True,
            timeout=900,
        )
        assert r.returncode == 0, r.stderr[-2000:]
        seen.append(NOTE in r.stderr)
    assert seen == [True, False]
    assert any((tmp_path / "numba-cache").rglob("*.nbi"))  # the cache the test relied on
