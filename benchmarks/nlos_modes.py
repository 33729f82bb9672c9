"""Prototype, not a feature: a LOS / NLOS mode per link in the reference EKF's range update.

docs/accuracy.md 3e. The shipped EKF updates a measurement on a bias state under two
hypotheses ("the bias walked", "it also jumped", :class:`~roboloc.filters.robust.BiasJump`)
with a constant jump prior and one noise variance R. This script replaces that update, on the
reference EKF only (``backend = "reference"``), by a two-mode jump-Markov model per link:

* mode L (line of sight): z = h(x) + b + v, v ~ N(0, R);
* mode N (NLOS), by default: z = h(x) + b + v', v' ~ N(0, R + ``--sigma-nlos`` ** 2) (the
  spread of the NLOS excess; its mean goes into the bias state b at the switch); with
  ``--skew``: z = h(x) + b + u + v, u ~ Exp(mean ``--sigma-nlos``) >= 0, the skewed excess
  itself, updated by variational Bayes over (x, u) (the skew-noise filter of Nurminen,
  Ardeshiri, Piche and Gustafsson, IEEE SPL 22(11), 2015: q(u) a normal truncated at 0, q(x)
  the Kalman update with z - E[u], the covariance taken with R + Var[u]) and weighed by the
  exponentially modified Gaussian density of the innovation;
* each link carries P(N), which a Markov chain with the jump prior p per measurement
  predicts; at a switch (L -> N or N -> L) the bias takes the jump variance.

Each measurement is updated under the four (previous, new) mode pairs, weighed by their prior
and predictive density (``--dof`` for the Gaussian ones: inf = Gaussian, else Student t),
merged by moment matching (GPB1, Bar-Shalom, Li and Kirubarajan 2001, sec. 11.6), and P(N) of
the link is carried to its next measurement. The gate is the walk-only hypothesis of the
likelier mode (under ``--skew`` the N mode's innovation less the excess's mean); with
``--gate-mix W`` a measurement is not gated where the posterior P(N | z) >= W (the N mode
takes the step). The ``--skew --gate-mix 0.99`` variant is now the product's option
``bias.nlos_scale`` (:func:`roboloc.filters.backends._gaussian_update.mode_update`); this
script keeps the variants docs/accuracy.md 3e measured.

Usage::

    python benchmarks/nlos_modes.py --off --examples corridor two_floor paper_lab_two_heights \
        paper_lab --seeds 0 1 2 3 4 5 6 7 8 9 --out off.json
    python benchmarks/nlos_modes.py --skew ... --out skew.json
    python benchmarks/accuracy.py --paired off.json skew.json

``--off`` runs the same reference EKF without the change (the paired baseline).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from roboloc.core.belief import Gaussian
from roboloc.filters.backends._gaussian_update import predictive_loglik
from roboloc.filters.ekf import ExtendedKalmanFilter
from roboloc.filters.kalman import (
    _innovation_stats,
    _linearized_update,
    _sym,
)
from roboloc.models.augment import bias_index_of

sys.path.insert(0, str(Path(__file__).resolve().parent))
from accuracy import run_rows, table  # the same logs and metrics as benchmarks/accuracy.py

_ORIGINAL = ExtendedKalmanFilter.update


def _emg_update(mean, cov, H, R, y, scale):
    """The NLOS mode with an exponential excess: z = h(x) + u + v, u ~ Exp(mean ``scale``),
    v ~ N(0, R) (scalar); E[u], Var[u] and log p(z) from the product's
    :func:`~roboloc.filters.backends._gaussian_update.nlos_moments` (10 variational sweeps
    of the skew-noise filter), then the Kalman update with z - E[u] and R + Var[u]. Returns
    (mean, cov, log p(z) under the mode)."""
    from roboloc.filters.backends._gaussian_update import nlos_moments

    r2 = float(R[0, 0])
    PHt = cov @ H.T
    Szz = float((H @ PHt)[0, 0])
    yy = float(y[0])
    Eu, Vu, ll = nlos_moments(yy, Szz, r2, scale)
    Re = r2 + Vu
    K = PHt[:, 0] / (Szz + Re)
    m1 = mean + K * (yy - Eu)
    P1 = cov - np.outer(K, K) * (Szz + Re)
    return m1, _sym(P1), ll


def install(
    sigma_nlos: float,
    dof: float,
    mu0: float,
    switch: float | None,
    skew: bool = False,
    gate_mix: float = 0.0,
) -> None:
    """Replace ExtendedKalmanFilter.update by the two-mode update."""
    s2 = sigma_nlos**2

    def update(
        self: ExtendedKalmanFilter,
        belief: Gaussian,
        sensor: Any,
        z: Any,
        rng: Any = None,
        gate: float | None = None,
        *,
        robust: Any = None,
    ) -> Any:
        b = bias_index_of(sensor)
        if b is None or self.jump is None:
            return _ORIGINAL(self, belief, sensor, z, rng, gate, robust=robust)
        modes: dict[int, float] = self.__dict__.setdefault("_nlos_mu", {})
        p = self.jump.prob if switch is None else switch
        mu = modes.get(b, mu0)
        mu_pred = mu * (1.0 - p) + (1.0 - mu) * p
        H, R, y = self._linearized(belief, sensor, z)
        m = y.shape[0]
        RN = R + s2 * np.eye(m)
        # gate: the walk-only hypothesis of the likelier mode
        Rg = RN if mu_pred >= 0.5 else R
        S = _sym(H @ belief.cov @ H.T + Rg)
        _, nis_g, ll_g, jit = _innovation_stats(y, S, "z")
        if skew and mu_pred >= 0.5 and m == 1:  # the NLOS mode's excess has mean sigma_nlos
            yg = y - sigma_nlos
            _, nis_g, ll_g, jit = _innovation_stats(yg, S, "z")
        P1 = np.array(belief.cov, dtype=np.float64, copy=True)
        P1[b, b] += self.jump.variance
        hyps = (  # (prior, covariance, noise, new mode is N)
            ((1.0 - mu) * (1.0 - p), belief.cov, R, False),
            ((1.0 - mu) * p, P1, RN, True),
            (mu * (1.0 - p), belief.cov, RN, True),
            (mu * p, P1, R, False),
        )
        posts, logw = [], []
        for prior, P, Rh, nlos in hyps:
            if skew and nlos and m == 1:
                mh, Ph, llh = _emg_update(belief.mean, P, H, R, y, sigma_nlos)
                posts.append((mh, Ph, nlos))
                logw.append(math.log(max(prior, 1e-300)) + llh)
                continue
            mh, Ph, ih = _linearized_update(belief.mean, P, H, Rh, y, None, "z", robust)
            posts.append((mh, Ph, nlos))
            logw.append(
                math.log(max(prior, 1e-300))
                + float(predictive_loglik(float(ih.nis), float(ih.loglik), m, dof))
            )
        lw = np.array(logw)
        w = np.exp(lw - lw.max())
        w /= w.sum()
        w_nlos = float(sum(wi for wi, ph in zip(w, posts, strict=True) if ph[2]))
        if gate_mix > 0.0 and skew and w_nlos >= gate_mix:
            gated = False  # the NLOS mode explains it: its update takes the excess into u
        else:
            gated = gate is not None and nis_g > gate
        if gated:
            modes[b] = mu_pred
            from roboloc.filters.base import UpdateInfo

            return belief, UpdateInfo(y, S, nis_g, ll_g, False, jitter=jit)
        mean = sum(wi * ph[0] for wi, ph in zip(w, posts, strict=True))
        cov = np.zeros_like(belief.cov)
        for wi, (mh, Ph, _) in zip(w, posts, strict=True):
            d = mh - mean
            cov += wi * (Ph + np.outer(d, d))
        modes[b] = float(sum(wi for wi, ph in zip(w, posts, strict=True) if ph[2]))
        from roboloc.filters.base import UpdateInfo

        info = UpdateInfo(y, S, nis_g, ll_g, True, 1.0, jit)
        return Gaussian.trusted(mean, _sym(cov)), info

    ExtendedKalmanFilter.update = update  # type: ignore[method-assign]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--sigma-nlos", type=float, default=0.3, help="NLOS mode's extra sd (m)")
    ap.add_argument("--dof", type=float, default=math.inf, help="weights' dof; inf = Gaussian")
    ap.add_argument("--mu0", type=float, default=0.1, help="P(NLOS) of a link at its start")
    ap.add_argument("--switch", type=float, default=None, help="switch prior (default: jump)")
    ap.add_argument("--off", action="store_true", help="the unchanged reference EKF")
    ap.add_argument("--skew", action="store_true", help="NLOS mode: exponential excess (VB)")
    ap.add_argument(
        "--gate-mix", type=float, default=0.0, help="no gate where P(NLOS | z) >= this (0: off)"
    )
    ap.add_argument("--examples", nargs="+", default=["corridor", "two_floor"])
    ap.add_argument("--seeds", nargs="+", type=int, default=list(range(10)))
    ap.add_argument("--set", nargs="*", default=[], help="KEY=VALUE overrides (TOML values)")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    if not a.off:
        install(a.sigma_nlos, a.dof, a.mu0, a.switch, a.skew, a.gate_mix)
    from accuracy import parse_set

    over = {"backend": "reference", **parse_set(a.set)}
    print(table(run_rows(a.examples, ["ekf"], a.seeds, over, a.out, "nlos_modes_")))


if __name__ == "__main__":
    main()
