"""Prototype, not a feature: the bias-jump hypotheses weighed with another density.

docs/accuracy.md 3d. Under ``robust = "student_t"`` the EKF / UKF weigh the two hypotheses of
a bias jump (:class:`~roboloc.filters.robust.BiasJump`: "the bias only walked" and "it also
jumped") by their Student-t predictive densities with the update's ``robust_dof`` (4). This
script weighs them with ``--dof`` instead (``inf`` = the Gaussian densities) on the reference
EKF / UKF: the merge of the two hypotheses (``filters.kalman._jump_merge``, as bound into
``filters.ekf`` and ``filters.ukf``) is replaced, and the run uses ``backend = "reference"``,
which equals the compiled one to 1e-9 (``tests/test_bias_jump.py``). Nothing of it is in the
product. The campaign figures of docs/accuracy.md 3d were measured with the same change made
in the compiled kernel (the two ``predictive_loglik`` calls of
``filters.backends._gaussian_update.jump_update``).

Usage::

    python benchmarks/jump_weights.py --dof inf --examples corridor --seeds 0 1 2 3 4 5 6 7 8 9
    python benchmarks/jump_weights.py --dof 4      # the defaults, through the same wrapper

It writes the rows to ``--out`` (``benchmarks/accuracy.py --table`` / ``--paired`` read it)
and prints the table.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

import roboloc.filters.ekf as ekf_mod
import roboloc.filters.ukf as ukf_mod
from roboloc.filters.kalman import _sym
from roboloc.filters.robust import jump_weight

sys.path.insert(0, str(Path(__file__).resolve().parent))
from accuracy import run_rows, table  # the same logs and metrics as benchmarks/accuracy.py


def weigh_with(dof: float) -> None:
    """Replace the EKF / UKF jump merge by one whose weights use ``dof``."""

    def merge(post: Any, jumped: Any, jump: Any, robust: Any = None) -> Any:
        (m0, P0, i0), (m1, P1, i1) = post, jumped
        nu = dof if robust is not None else math.inf  # without the robust update: Gaussian
        m = int(np.atleast_1d(np.asarray(i0.innovation)).size)
        w1 = jump_weight(jump.prob, (i0.nis, i0.loglik), (i1.nis, i1.loglik), m, nu)
        if not w1 > 0.0:
            return m0, P0
        d = m0 - m1
        return m0 - w1 * d, _sym((1.0 - w1) * P0 + w1 * P1 + (1.0 - w1) * w1 * np.outer(d, d))

    for mod in (ekf_mod, ukf_mod):
        mod._jump_merge = merge  # type: ignore[attr-defined]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--dof", type=float, default=math.inf, help="weights' dof; inf = Gaussian")
    ap.add_argument("--examples", nargs="+", default=["corridor", "two_floor"])
    ap.add_argument("--filters", nargs="+", default=["ekf"], choices=["ekf", "ukf"])
    ap.add_argument("--seeds", nargs="+", type=int, default=list(range(10)))
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    weigh_with(a.dof)
    over = {"backend": "reference"}
    print(table(run_rows(a.examples, a.filters, a.seeds, over, a.out, "jump_weights_")))


if __name__ == "__main__":
    main()
