"""``python -m sim_bridge.sitl``: the same as ``esaf2c-sitl``."""

import sys

from sim_bridge.sitl.cli import main

sys.exit(main())
