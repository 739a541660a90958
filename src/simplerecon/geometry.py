"""Moved to :mod:`simplerecon.core.geometry`; importing it from here keeps working (the same module object)."""

import sys

from simplerecon.core import geometry as _moved

sys.modules[__name__] = _moved
