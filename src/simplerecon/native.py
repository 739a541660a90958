"""Moved to :mod:`simplerecon.core.native`; importing it from here keeps working (the same module object)."""

import sys

from simplerecon.core import native as _moved

sys.modules[__name__] = _moved
