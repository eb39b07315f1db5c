"""Zenoh telemetry of the guidance service, and the tools that read it (and the simulator's truth).

:mod:`~service.telemetry.session`
    Opening a session from a JSON5 file, ``ZENOH_CONFIG`` and flags.
:mod:`~service.telemetry.schema`
    Key expressions, payload fields and their units, sample builders.
:mod:`~service.telemetry.publisher`
    :class:`TelemetryPublisher` (guidance), which never blocks the control thread; the
    simulator's truth publisher (``plant_sim.truth``) builds on its base.
:mod:`~service.telemetry.client`
    The ``watch`` table, the ``record`` writer, the config query.

``python -m service.telemetry {watch,record,plot,config}`` is the command line.
"""

from service.telemetry.publisher import (
    EnqueueCost,
    PublisherStats,
    TelemetryPublisher,
)
from service.telemetry.schema import (
    disturbance_sample,
    sim_state_sample,
    status_sample,
    tick_sample,
    tick_sample_from_timing,
)
from service.telemetry.session import SessionSettings, TelemetryError, open_session

__all__ = [
    "EnqueueCost",
    "PublisherStats",
    "SessionSettings",
    "TelemetryError",
    "TelemetryPublisher",
    "disturbance_sample",
    "open_session",
    "sim_state_sample",
    "status_sample",
    "tick_sample",
    "tick_sample_from_timing",
]
