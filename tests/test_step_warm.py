"""The online engine's warm-up step reads only inside its inputs.

``filters.backends._step.warm`` runs one compiled EKF / UKF step on hand-made tables before a
session. Its control vector was one entry long where the random walk reads two (its
``n_control``), so the compiled step read past the array's end; when that garbage was NaN the
warm-up raised and the session fell back to the Python engine (seen once on CI: "the compiled
single step is unavailable (LinAlgError ...)"). Independent answer: the same functions run as
plain Python (``NUMBA_DISABLE_JIT=1``), where a read past the end is an IndexError instead of
a silent garbage value.
"""

from __future__ import annotations

import os
import subprocess
import sys


def test_warm_up_reads_no_entry_past_its_arrays() -> None:
    code = (
        "from roboloc.filters.backends import _step\n_step.warm(unscented=True)\nprint('warm ok')\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code],
        env={**os.environ, "NUMBA_DISABLE_JIT": "1"},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0 and "warm ok" in r.stdout, r.stderr[-1500:]
