"""`python -m tools.dashboard ARGS`: the dashboard without the `swarm` command line."""

import sys

from tools.dashboard import main

sys.exit(main())
