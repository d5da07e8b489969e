"""``python -m benchmarks``: rlcourse's agents against Stable-Baselines3 (see benchmarks.agents)."""

import sys

from benchmarks.agents import main

sys.exit(main())
