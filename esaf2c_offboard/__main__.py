"""``python -m esaf2c_offboard``: the same as ``esaf2c-offboard``."""

from __future__ import annotations

import sys

from esaf2c_offboard.cli import main

sys.exit(main())
