"""Entry point of ``python -m imu_bridge_bench``."""

import sys

from .cli import main

sys.exit(main())
