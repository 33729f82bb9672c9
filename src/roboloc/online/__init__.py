"""Online localization: measurements in one at a time, an estimate out after each.

:class:`StreamSession` is the streaming face of the one door: it buffers the first
``warmup_s`` seconds of rows, plans the run with :func:`roboloc.pipeline.plan_run` exactly
as ``roboloc run`` would on a log holding those rows (the same model, noise, prior and
filter), and then feeds every measurement to :class:`~roboloc.filters.online.OnlineFilter`,
which applies late measurements within its reordering window in time order (rolling back
and replaying) and refuses older ones. A row is converted by the run's own table builders
(:data:`roboloc.pipeline.build.TABLE_BUILDERS`), so a sensor is defined once for offline and
online use. ``roboloc stream`` wraps it for JSON lines on stdin/stdout.
"""

from roboloc.online.session import (
    StreamCounts,
    StreamEstimate,
    StreamSession,
    parse_row,
)

__all__ = ["StreamCounts", "StreamEstimate", "StreamSession", "parse_row"]
