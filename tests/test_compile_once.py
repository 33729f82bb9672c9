"""A kernel is compiled once per type it needs, not once more per literal or array flag.

Independent answer: numba's own list of the signatures each dispatcher holds, read in a fresh
interpreter on an empty ``NUMBA_CACHE_DIR`` (``benchmarks/cold_compile.py``; on a warm cache
a kernel loaded with its caller never loads its own entries, so the list would be empty)
after the offline EKF / UKF and the online EKF / UKF single steps have run on one log. The
only kernels allowed more than one signature are the deliberate flag specialisations of the
Gaussian update (the EKF's ``joseph = True``, the UKF's ``False``; ``filters.backends._runtime``
says why) and two small helpers. Before the fix the online steps compiled ``run_unscented``
and ``jump_update`` once more (int literals ``0`` / ``1`` and a writable copy of the motion
parameters): a first online session compiled for 28 s instead of 11 s. That check compiles
for about a minute, so it is in the exhaustive tier; the default suite checks the array part,
which needs no compiling: the step kernels get the motion parameters with the type the offline
kernels get.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numba
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
FLAG = "Literal[bool](True) / Literal[bool](False)"
ALLOWED = {  # helpers of a few kB of code
    "roboloc.filters.backends._gaussian_update.stop_at",
    "roboloc.filters.backends._runtime.runtime_int",
}


def test_the_step_kernels_get_the_offline_kernels_parameter_types() -> None:
    from roboloc.core import StateSpaceModel
    from roboloc.filters.backends._step import step_tables
    from roboloc.filters.backends.gaussian import model_specs
    from roboloc.filters.ekf import ExtendedKalmanFilter
    from roboloc.models import ConstantVelocity, UwbRange

    model = StateSpaceModel(
        ConstantVelocity(dims=2, accel_psd=0.1),
        {"r": UwbRange(np.array([1.0, 2.0, 2.0]), state_dim=4)},
    )
    tables = step_tables(ExtendedKalmanFilter(), model, None)
    assert not isinstance(tables, str), tables
    got = model_specs(model)
    assert not isinstance(got, str), got
    offline = np.ascontiguousarray(got[0].params)  # what filters.backends.gaussian.run passes
    assert numba.typeof(tables.args[1]) == numba.typeof(offline)
    assert not offline.flags.writeable  # the read-only type both compile for


@pytest.mark.exhaustive
def test_no_kernel_is_compiled_again_for_a_literal_or_an_array_flag(tmp_path: Path) -> None:
    import os

    r = subprocess.run(
        [
            sys.executable,
            str(REPO / "benchmarks" / "cold_compile.py"),
            "--stages",
            "ekf",
            "ukf",
            "online-ekf",
            "online-ukf",
        ],
        capture_output=True,
        text=True,
        timeout=1800,
        cwd=REPO,
        env={**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba-cache")},
    )
    assert r.returncode == 0, r.stderr[-2000:]
    m = re.search(r"kernels compiled more than once: (\d+)\n((?:  .*\n?)*)", r.stdout)
    assert m, r.stdout
    repeated = [line.strip() for line in m.group(2).splitlines() if line.strip()]
    names = {line.split(":")[0] for line in repeated}
    assert len(names) == int(m.group(1))
    for line in repeated:
        name, _, diff = line.partition(": ")
        if name in ALLOWED:
            continue
        args = diff.split("; ")
        assert len(args) == 1 and args[0].endswith(FLAG), (
            f"{name} was compiled for another type than the filter's flag: {diff}"
        )
    # the listing sees the kernels it guards: the update kernels do hold their two flag
    # specialisations (an empty listing would pass anything)
    assert "roboloc.filters.backends._gaussian_update.jump_update" in names
