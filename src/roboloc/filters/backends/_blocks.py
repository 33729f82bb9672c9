"""Transitional alias: this module moved to :mod:`roboloc.models._blocks` (import it from there)."""

import sys

from roboloc.models._blocks import __name__ as _target_name

sys.modules[__name__] = sys.modules[_target_name]
