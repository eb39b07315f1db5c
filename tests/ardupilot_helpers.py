"""What the ArduPilot integration tests share: finding ``ardurover`` and free instance ports.

Both come from `plant_sim.ardupilot.sitl`, which the one-command runner uses too; here a missing
binary or a lack of free ports skips the test with a one-line reason.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from plant_sim.ardupilot import sitl


def ardurover_binary() -> Path:
    """The ``ardurover`` to test (``ARDUROVER``, else the build script's place), or skip saying
    how to build one."""
    binary = sitl.ardurover_binary()
    if binary is None:
        pytest.skip(sitl.build_hint())
    return binary


def free_instance() -> int:
    """An ``-I`` instance whose MAVLink TCP and JSON UDP ports are free, or skip."""
    instance = sitl.free_instance()
    if instance is None:
        pytest.skip("no free ArduPilot instance ports (-I 3..39: TCP 5790-6152, UDP 9032-9392)")
    return instance
