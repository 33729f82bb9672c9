"""Transitional alias: this module moved to :mod:`roboloc.core.schedule` (import it from there)."""

import sys

from roboloc.core.schedule import __name__ as _target_name

sys.modules[__name__] = sys.modules[_target_name]
