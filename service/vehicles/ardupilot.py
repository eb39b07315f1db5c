"""ArduPilot Rover on an omni boat frame: the state from LOCAL_POSITION_NED and ATTITUDE, the force
as RC_CHANNELS_OVERRIDE in MANUAL (the only way a MAVLink peer commands sway on Rover; facts in
``../shared/ardupilot/README.md``).

State
    LOCAL_POSITION_NED (x north, y east, NED velocity) and ATTITUDE (yaw, yaw rate) carry the
    EKF's estimate. They are paired by ``time_boot_ms`` (within `PAIR_WINDOW`, as Rover sends
    both in the same stream cycle) and become one `VesselState` stamped with the position's
    time: body velocity ``u, v`` is the NED velocity turned by the heading (eq. 1 inverted) and
    ``r`` the body yaw rate (the boat stays level). Both streams are asked for at the control
    rate (MAV_CMD_SET_MESSAGE_INTERVAL); Rover caps them at 0.8 x SCHED_LOOP_RATE and says why
    in a STATUSTEXT, which the refusal's report quotes.
Commands
    The session asks for MANUAL (custom mode 0) and arms. A setpoint's force goes through the
    vessel file's frame model (`service.core.thrusters.rc_override_for_force`) into ch1
    (steering = yaw), ch3 (throttle = surge) and ch4 (lateral = sway); the other channels are
    left alone (UINT16_MAX).
Failsafe
    A failsafe setpoint releases the three channels (0: back to the pilot's RC). ArduPilot
    releases them itself after RC_OVERRIDE_TIME without an override and, with FS_GCS_ENABLE,
    holds the boat (FS_ACTION 2, Hold) when our HEARTBEAT stops: see
    ``deploy/ardupilot/cybership2-omni.parm`` and the README.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from typing import Any

from protocol.mavlink import dialect
from protocol.types import ForceSetpoint, VesselState, wrap_angle
from service.core.thrusters import ThrusterFrame, rc_override_for_force
from service.session import Actuate, Event, StateReceived, VehicleTraits
from service.vehicles.codec import NO_EVENTS, VehicleCodec

log = logging.getLogger("guidance")

ROVER_MANUAL = 0  # [-] Rover's custom mode number of MANUAL
PAIR_WINDOW = 5  # [ms] LOCAL_POSITION_NED and ATTITUDE this close in time_boot_ms are one state
MS_PER_S = 1000.0  # [ms/s]
RC_IGNORE = 65535  # [-] RC_CHANNELS_OVERRIDE: leave this channel as it is
RC_RELEASE = 0  # [-] RC_CHANNELS_OVERRIDE ch1-8: back to the RC radio

ARDUPILOT_TRAITS = VehicleTraits(
    name="ArduPilot Rover",
    state_streams=(
        (dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED, "LOCAL_POSITION_NED"),
        (dialect.MAVLINK_MSG_ID_ATTITUDE, "ATTITUDE"),
    ),
    mode=ROVER_MANUAL,
    mode_name="MANUAL",
)


class ArduPilotRoverCodec(VehicleCodec):
    """LOCAL_POSITION_NED + ATTITUDE to `StateReceived`; `Actuate` to RC_CHANNELS_OVERRIDE.

    Parameters are `VehicleCodec`'s plus ``frame``, the boat's thruster frame (the vessel
    file's ``frame:`` section).

    Raises
    ------
    ValueError
        Without a frame (the force cannot be turned into RC inputs).
    """

    traits = ARDUPILOT_TRAITS

    def __init__(
        self,
        mav: Any,
        target: tuple[int, int],
        own: tuple[int, int],
        *,
        frame: ThrusterFrame | None = None,
    ) -> None:
        super().__init__(mav, target, own, frame=frame)
        if frame is None:
            raise ValueError(
                "vehicle profile ardupilot: the vessel file has no frame: section (thrusters, "
                "PWM, RC), needed to turn forces into RC overrides"
            )
        self.frame = frame
        self._position: Any = None  # the latest LOCAL_POSITION_NED not yet paired
        self._attitude: Any = None  # the latest ATTITUDE not yet paired
        self.saturated = 0  # setpoints beyond the frame (scaled down)
        self.last_override: Any = None  # the latest RcOverride (force as the boat gets it)

    def decode_state(self, msg: Any, kind: str) -> Sequence[Event]:
        if kind == "LOCAL_POSITION_NED":
            self._position = msg
        elif kind == "ATTITUDE":
            self._attitude = msg
        else:
            return NO_EVENTS
        pos, att = self._position, self._attitude
        if pos is None or att is None or abs(pos.time_boot_ms - att.time_boot_ms) > PAIR_WINDOW:
            return NO_EVENTS
        self._position = self._attitude = None
        return (StateReceived(state_from_ekf(pos, att)),)

    def encode_actuate(self, output: Actuate) -> Sequence[Any]:
        sp = output.setpoint
        assert isinstance(sp, ForceSetpoint)
        ts, tc = self.target
        if sp.failsafe:
            steering = throttle = lateral = RC_RELEASE
        else:
            rc = rc_override_for_force(self.frame, (sp.surge, sp.sway, sp.yaw))
            self.last_override = rc
            if rc.saturated:
                self.saturated += 1
                if self.saturated == 1:
                    log.warning(
                        "force beyond the frame (%.2f N, %.2f N, %.2f N m), scaled down to "
                        "%.2f N, %.2f N, %.2f N m (reported once; further ones are counted)",
                        sp.surge, sp.sway, sp.yaw, *rc.force,
                    )  # fmt: skip
            steering, throttle, lateral = rc.steering_us, rc.throttle_us, rc.lateral_us
        i = RC_IGNORE
        return (
            self.mav.rc_channels_override_encode(
                ts, tc, steering, i, throttle, lateral, i, i, i, i,
            ),
        )  # fmt: skip


def state_from_ekf(position: Any, attitude: Any) -> VesselState:
    """The `VesselState` of a LOCAL_POSITION_NED and an ATTITUDE of the same instant.

    ``u, v`` [m/s] are the NED velocity in the body frame (``R(psi)^T [vx, vy]``, eq. 1);
    ``r`` [rad/s] is ATTITUDE's body yaw rate (the boat is level).
    """
    psi = wrap_angle(float(attitude.yaw))
    c, s = math.cos(psi), math.sin(psi)
    vx, vy = float(position.vx), float(position.vy)
    state = VesselState(
        position.time_boot_ms / MS_PER_S,
        float(position.x),
        float(position.y),
        psi,
        c * vx + s * vy,
        -s * vx + c * vy,
        float(attitude.yawspeed),
    )
    state.validate()
    return state
