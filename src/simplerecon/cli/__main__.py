"""``python -m simplerecon.cli`` (used by torchrun: ``torchrun ... -m simplerecon.cli reconstruct ...``)."""

import sys

from simplerecon.cli import main

sys.exit(main())
