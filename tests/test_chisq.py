"""The run path's chi-square (``roboloc.core.chisq``) and the lazy ``scipy.stats``.

Independent answer: ``scipy.stats.chi2`` itself, to the bit; and the interpreter's module
table, which says whether ``scipy.stats`` was executed by a ``roboloc run``.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
from scipy.stats import chi2

from roboloc.core import chisq


def test_ppf_and_sf_equal_scipy_stats_to_the_bit() -> None:
    rng = np.random.default_rng(3)
    p = np.r_[0.0, 1.0, 1e-300, 1.0 - 1e-16, 0.5, 0.95, 0.999, 0.999999, rng.uniform(0, 1, 5000)]
    k = np.r_[[1, 2, 3, 40, 1, 2, 1, 42], rng.integers(1, 80, 5000)].astype(float)
    np.testing.assert_array_equal(chisq.ppf(p, k), chi2.ppf(p, k))
    x = np.r_[0.0, -1.0, 1e-12, 1e3, rng.uniform(0, 120, 5000)]
    kk = np.r_[[1, 3, 2, 5], rng.integers(1, 80, 5000)].astype(float)
    np.testing.assert_array_equal(chisq.sf(x, kk), chi2.sf(x, kk))
    # scalars, and what scipy gives outside the domain
    assert chisq.ppf(0.999, 1) == chi2.ppf(0.999, 1) and np.ndim(chisq.ppf(0.999, 1)) == 0
    for p_bad, k_bad in ((1.5, 2), (-0.1, 2), (0.5, 0), (0.5, -1)):
        assert np.isnan(chisq.ppf(p_bad, k_bad)) and np.isnan(chi2.ppf(p_bad, k_bad))
    assert np.isnan(chisq.sf(1.0, 0)) and np.isnan(chi2.sf(1.0, 0))


def test_a_run_does_not_execute_scipy_stats(tmp_path) -> None:
    """``roboloc run`` on a simulated log (gates, NIS checks, Student-t, the 2-D prior): the
    0.55 s import of scipy.stats is not paid; ``roboloc evaluate`` and ``calibrate`` load it
    on first use."""
    from conftest import REPO

    code = (
        "import sys\n"
        "from roboloc.cli.main import main\n"
        "from roboloc.sim import simulate_to_dir\n"
        f"log = simulate_to_dir({str(REPO / 'examples' / 'paper_lab.toml')!r}, "
        f"{str(tmp_path / 'log')!r}, 0)\n"
        "before = 'scipy.stats._continuous_distns' in sys.modules\n"
        f"rc = main(['run', str(log), '--out', {str(tmp_path / 'est')!r}])\n"
        "after = 'scipy.stats._continuous_distns' in sys.modules\n"
        "from roboloc.calibrate import stats as cs\n"
        "ci = cs.describe_errors(__import__('numpy').linspace(-1, 1, 50), rng=0)\n"
        "loaded = 'scipy.stats._continuous_distns' in sys.modules\n"
        "print('RESULT', rc, before, after, loaded)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    line = next(ln for ln in r.stdout.splitlines() if ln.startswith("RESULT"))
    assert line == "RESULT 0 False False True", (line, r.stderr[-2000:])
