"""Online localization: measurements in one at a time, an estimate out after each.

:class:`StreamSession` is the streaming face of the one door: it buffers the first
``warmup_s`` seconds of rows, plans the run with :func:`roboloc.pipeline.plan_run` exactly
as ``roboloc run`` would on a log holding those rows (the same model, noise, prior and
filter), and then applies every measurement as it arrives. A KF / EKF / UKF whose models have
compiled forms runs one compiled step per measurement (:mod:`roboloc.online._engine`, an
epoch of the offline compiled kernel); any other filter or model runs its Python steps through
:class:`~roboloc.filters.online.OnlineFilter`. Both apply late measurements within the
reordering window in time order (rolling back and replaying) and refuse older ones. A row is
converted by the run's own table builders (:data:`roboloc.pipeline.build.TABLE_BUILDERS`), so
a sensor is defined once for offline and online use; :mod:`roboloc.online._rows` learns each
builder's row-to-measurement map once per anchor / marker and applies it without building a
table per row. The per-row plausibility rules (:mod:`roboloc.online._plausible`) judge every
row under the run's ``on_implausible``. ``roboloc stream`` wraps it for JSON lines on
stdin/stdout.
"""

from roboloc.online.session import (
    StreamCounts,
    StreamEstimate,
    StreamSession,
    parse_row,
)

__all__ = ["StreamCounts", "StreamEstimate", "StreamSession", "parse_row"]
