"""The MAVLink numbers both ends reason about, typed, and the time units of the wire.

One home each: the values come from the generated dialect (common.xml and ours), so the enums
cannot drift from what goes on the wire; the sessions and codecs of both ends use these names
instead of writing the numbers out.
"""

from __future__ import annotations

import enum

from protocol.mavlink import dialect

__all__ = [
    "MS_PER_S",
    "NS_PER_S",
    "US_PER_S",
    "EstimatorType",
    "MavCmd",
    "MavResult",
    "MavState",
    "ModeFlag",
    "MsgId",
    "Severity",
]

MS_PER_S = 1000.0  # [ms/s]
US_PER_S = 1_000_000  # [us/s]
NS_PER_S = 1e9  # [ns/s]


class MavCmd(enum.IntEnum):
    """MAV_CMD values sent or answered."""

    DO_SET_MODE = dialect.MAV_CMD_DO_SET_MODE
    COMPONENT_ARM_DISARM = dialect.MAV_CMD_COMPONENT_ARM_DISARM
    SET_MESSAGE_INTERVAL = dialect.MAV_CMD_SET_MESSAGE_INTERVAL
    REQUEST_MESSAGE = dialect.MAV_CMD_REQUEST_MESSAGE


class MavResult(enum.IntEnum):
    """MAV_RESULT of a COMMAND_ACK."""

    ACCEPTED = dialect.MAV_RESULT_ACCEPTED
    TEMPORARILY_REJECTED = dialect.MAV_RESULT_TEMPORARILY_REJECTED
    DENIED = dialect.MAV_RESULT_DENIED
    UNSUPPORTED = dialect.MAV_RESULT_UNSUPPORTED
    FAILED = dialect.MAV_RESULT_FAILED
    IN_PROGRESS = dialect.MAV_RESULT_IN_PROGRESS


class MavState(enum.IntEnum):
    """MAV_STATE of a HEARTBEAT's system_status."""

    STANDBY = dialect.MAV_STATE_STANDBY
    ACTIVE = dialect.MAV_STATE_ACTIVE
    CRITICAL = dialect.MAV_STATE_CRITICAL


class Severity(enum.IntEnum):
    """MAV_SEVERITY of a STATUSTEXT."""

    WARNING = dialect.MAV_SEVERITY_WARNING
    NOTICE = dialect.MAV_SEVERITY_NOTICE
    INFO = dialect.MAV_SEVERITY_INFO


class ModeFlag(enum.IntFlag):
    """MAV_MODE_FLAG bits of a HEARTBEAT's base_mode."""

    CUSTOM_MODE_ENABLED = dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    SAFETY_ARMED = dialect.MAV_MODE_FLAG_SAFETY_ARMED


class EstimatorType(enum.IntEnum):
    """MAV_ESTIMATOR_TYPE of an ODOMETRY: what produced it (a sensor reading's source)."""

    UNKNOWN = dialect.MAV_ESTIMATOR_TYPE_UNKNOWN
    NAIVE = dialect.MAV_ESTIMATOR_TYPE_NAIVE
    GPS = dialect.MAV_ESTIMATOR_TYPE_GPS
    MOCAP = dialect.MAV_ESTIMATOR_TYPE_MOCAP


class MsgId(enum.IntEnum):
    """Message ids that a command names (a stream asked for, a message requested)."""

    ATTITUDE = dialect.MAVLINK_MSG_ID_ATTITUDE
    GPS_GLOBAL_ORIGIN = dialect.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN
    LOCAL_POSITION_NED = dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    ODOMETRY = dialect.MAVLINK_MSG_ID_ODOMETRY
    SYS_STATUS = dialect.MAVLINK_MSG_ID_SYS_STATUS
