"""The simulator's truth on zenoh: the true state and disturbance under ``vessel/<sysid>/sim/``.

The keys and payloads are the telemetry contract's (:mod:`service.telemetry.schema`); the
background machinery (queues that never block the loop, retries, liveliness) is the guidance
publisher's (:class:`service.telemetry.publisher.BackgroundPublisher`). Only the simulator
publishes the truth, so the class lives here.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Unpack

from service.telemetry import schema
from service.telemetry.publisher import BackgroundPublisher, PublisherOptions

__all__ = ["SimTruthPublisher"]


class SimTruthPublisher(BackgroundPublisher):
    """The simulator's true state and disturbance, and its liveliness token.

    Parameters are those of :class:`TelemetryPublisher` except ``config`` and
    ``status_period``. ``decimation`` applies to both channels.
    """

    role = "sim"

    def __init__(self, sysid: int, **options: Unpack[PublisherOptions]) -> None:
        super().__init__(sysid, **options)
        self._state = self._add_channel(schema.SIM_STATE, self.decimation)
        self._disturbance = self._add_channel(schema.SIM_DISTURBANCE, self.decimation)

    def publish_state(self, sample: Mapping[str, Any]) -> bool:
        """Queue a true-state sample (:func:`~service.telemetry.schema.sim_state_sample`)."""
        return self._state.offer(sample)

    def _primary(self, sample: Mapping[str, Any]) -> bool:
        return self.publish_state(sample)

    def publish_disturbance(self, sample: Mapping[str, Any]) -> bool:
        """Queue a true-disturbance sample (see :func:`.schema.disturbance_sample`)."""
        return self._disturbance.offer(sample)

    def publish(
        self,
        t: float,
        state: Any,
        b: Any,
        tau_applied: Any = None,
    ) -> None:
        """Queue both samples of one simulator step.

        Parameters
        ----------
        t : float
            Simulation time [s].
        state : (6,)
            ``x, y, psi, u, v, r`` [m, m, rad, m/s, m/s, rad/s].
        b : (3,)
            True disturbance [N, N, N m].
        tau_applied : (3,), optional
            Force applied over the step [N, N, N m].
        """
        if self._state.due():  # samples are built only for the steps that are sent
            self._state.keep(schema.sim_state_sample(t, state, tau_applied))
        if self._disturbance.due():
            self._disturbance.keep(schema.disturbance_sample(t, b))
