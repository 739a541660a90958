"""Structure from motion for captures without poses: frame sampling and COLMAP registration (pycolmap).

* :mod:`simplerecon.sfm.config` -- :class:`PoseConfig`, the defaults.
* :mod:`simplerecon.sfm.frames` -- video decoding, sharpness, frame sampling, EXIF focal length.
* :mod:`simplerecon.sfm.mapping` -- features, matching, mapping, the model written as ``sparse/0``.

The metric scale and the whole ``pose`` command live in :mod:`simplerecon.pipeline.posing` (the scale
estimate needs the depth network).
"""

from simplerecon.sfm.config import MAPPERS, MATCHERS, PoseConfig

__all__ = ["MAPPERS", "MATCHERS", "PoseConfig"]
