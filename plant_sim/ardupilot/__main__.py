"""``python -m plant_sim.ardupilot ardupilot-physics --scenario FILE``."""

import sys

from plant_sim.ardupilot.cli import main

sys.exit(main())
