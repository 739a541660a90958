"""Moved to :mod:`simplerecon.core.io`; importing it from here keeps working (the same module object)."""

import sys

from simplerecon.core import io as _moved

sys.modules[__name__] = _moved
