"""Chi-square quantiles and tail probabilities for the run path, without ``scipy.stats``.

``scipy.stats`` costs about 0.55 s to import (``python -X importtime``), a tenth of a 3-D
``roboloc run``, and the filters need only the chi-square quantile of their gates and NIS
checks. These are the formulas ``scipy.stats.chi2`` evaluates (``_ppf``: 2 gammaincinv(k/2,
p); ``_sf``: chdtrc(k, x)), called on ``scipy.special`` directly: equal to the bit
(``tests/test_chisq.py``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy import special

__all__ = ["ppf", "sf"]


def ppf(p: Any, k: Any) -> Any:
    """The p-quantile of a chi-square with k degrees of freedom (``scipy.stats.chi2.ppf``) for
    p in [0, 1] and k > 0, elementwise; NaN outside."""
    pa = np.asarray(p, dtype=np.float64)
    ka = np.asarray(k, dtype=np.float64)
    ok = (pa >= 0.0) & (pa <= 1.0) & (ka > 0.0)
    out = np.where(ok, 2.0 * special.gammaincinv(np.where(ok, ka, 1.0) / 2.0, pa), np.nan)
    return out[()] if out.ndim == 0 else out


def sf(x: Any, k: Any) -> Any:
    """P(X > x) for a chi-square X with k degrees of freedom (``scipy.stats.chi2.sf``), x >= 0
    and k > 0, elementwise (1 below 0; NaN for k <= 0)."""
    xa = np.asarray(x, dtype=np.float64)
    ka = np.asarray(k, dtype=np.float64)
    out = np.where(
        ka > 0.0, np.where(xa < 0.0, 1.0, special.chdtrc(ka, np.maximum(xa, 0.0))), np.nan
    )
    return out[()] if out.ndim == 0 else out
