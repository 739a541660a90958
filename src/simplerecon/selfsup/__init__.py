"""Self-supervision from a scan's own frames and poses: the losses and test-time adaptation.

Below ``pipeline`` (``reconstruct --adapt``) and ``training`` (``train --self-supervised``), which both use it.
"""

from simplerecon.selfsup.config import ADAPT_PARTS, AdaptConfig

__all__ = ["ADAPT_PARTS", "AdaptConfig"]
