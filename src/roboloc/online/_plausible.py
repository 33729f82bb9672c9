"""The plausibility rules that judge one streamed row on its own.

The offline run checks a whole log (:func:`roboloc.pipeline.plausibility.check_log`). Of its
rules, four look at one row at a time and so apply to a live stream from its first row, with
the same thresholds (the constants of :mod:`roboloc.pipeline.plausibility`) and the same rule
names: ``negative_range``, ``range_beyond_reach`` (a range above the anchors' extent ``D``
plus ``max(REACH_MARGIN_M, REACH_MARGIN_FRACTION D)``), ``tdoa_beyond_baseline`` (``|tdoa|``
above the pair's baseline plus ``TDOA_MARGIN_M``) and ``control_out_of_range``
(``CONTROL_LIMITS``). A row is counted under the first rule it breaks, in the order of
:data:`~roboloc.pipeline.plausibility.RULES`. The rules that need many rows (units, rates,
stuck sensors, anchor consistency) run on the warm-up rows when the run is planned.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from roboloc.io.log import Log
from roboloc.pipeline.plausibility import (
    CONTROL_LIMITS,
    REACH_MARGIN_FRACTION,
    REACH_MARGIN_M,
    TDOA_MARGIN_M,
)

__all__ = ["ROW_RULES", "RowRules"]

#: The per-row rules, in the order they are tried.
ROW_RULES = ("negative_range", "range_beyond_reach", "tdoa_beyond_baseline", "control_out_of_range")


class RowRules:
    """The per-row rules over the anchors of a set-up (module docstring).

    Parameters
    ----------
    setup : Log
        Its ``anchors.csv`` gives the geometry.
    """

    def __init__(self, setup: Log) -> None:
        a = setup.anchors
        self._anchors: dict[str, Any] = {}
        if len(a):
            xyz = np.column_stack([np.asarray(a[c], dtype=np.float64) for c in ("x", "y", "z")])
            self._anchors = {str(k): xyz[i] for i, k in enumerate(a["anchor_id"].astype(str))}
        if len(self._anchors) >= 2:
            P = np.array(list(self._anchors.values()))
            self.extent = float(np.linalg.norm(P.max(axis=0) - P.min(axis=0)))
        else:
            self.extent = 0.0
        self.reach = (
            self.extent + max(REACH_MARGIN_M, REACH_MARGIN_FRACTION * self.extent)
            if self.extent > 0.0
            else math.inf
        )
        self._baseline: dict[tuple[str, str], float] = {}

    def _base(self, a: str, b: str) -> float:
        key = (a, b)
        v = self._baseline.get(key)
        if v is None:
            if a in self._anchors and b in self._anchors:
                v = float(np.linalg.norm(self._anchors[a] - self._anchors[b]))
            else:
                v = math.inf
            self._baseline[key] = v
        return v

    def check(self, table: str, row: dict[str, Any]) -> tuple[str, str] | None:
        """``(rule, message)`` of the first rule the row breaks, or None."""
        if table == "uwb_range":
            r = row["range_m"]
            if r < 0.0:
                return "negative_range", (
                    f"uwb_range: negative range (anchor {row['anchor_id']!r}, range_m {r!r})"
                )
            if r > self.reach:
                return "range_beyond_reach", (
                    f"uwb_range: range beyond the anchors' reach {self.reach:.3g} m (extent "
                    f"{self.extent:.3g} m + margin) (anchor {row['anchor_id']!r}, range_m {r!r})"
                )
            return None
        if table == "uwb_tdoa":
            a, b = row["anchor_a"], row["anchor_b"]
            base = self._base(a, b)
            v = row["tdoa_m"]
            if abs(v) > base + TDOA_MARGIN_M:
                return "tdoa_beyond_baseline", (
                    f"uwb_tdoa: TDOA longer than its anchors' baseline + {TDOA_MARGIN_M:g} m "
                    f"(pair {a}-{b}, tdoa_m {v!r}, baseline {base:.3g} m)"
                )
            return None
        limits = CONTROL_LIMITS.get(table)
        if limits:
            for c, lim in limits.items():
                v = row.get(c)
                if v is not None and abs(v) > lim:
                    return "control_out_of_range", (
                        f"{table}: reading beyond a physical bound ({c} {v!r}, bound |{c}| <= "
                        f"{lim:g})"
                    )
        return None
