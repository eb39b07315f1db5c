"""Key expressions and JSON payloads of the telemetry, with their units.

Every payload is one flat JSON object (``application/json``, UTF-8). Names match the columns of
``timeseries.csv`` (:data:`service.record.timeseries.COLUMNS`) where the quantity is the same, so a
recording is written without translation. SI units; angles in radians. A value that is not
known is ``null`` (never NaN, which JSON does not have).

Key expressions (``<sysid>`` is the vessel's MAVLink system id)
-----------------------------------------------------------------
======================================= =========== =============================================
key expression                          kind        content
======================================= =========== =============================================
``vessel/<sysid>/guidance/telemetry``   put         one :data:`TELEMETRY_FIELDS` sample per
                                                    published control tick (every
                                                    ``decimation``-th tick)
``vessel/<sysid>/guidance/status``      put         :data:`STATUS_FIELDS`, on every change of
                                                    mode, arming, failsafe or link, and at 1 Hz
``vessel/<sysid>/guidance/alive``       liveliness  while the guidance service runs
``vessel/<sysid>/guidance/config``      queryable   the active configuration, software version
                                                    and units of every field
``vessel/<sysid>/guidance/actuators``   queryable   with ``guidance.actuators``: the actuators,
                                                    those lost and the axes given up; with
                                                    ``lose=NAME`` or ``restore=NAME``, the
                                                    operator's report of a loss
                                                    (`service.operator`)
``vessel/<sysid>/sim/state``            put         :data:`SIM_STATE_FIELDS`, the simulator's
                                                    true state
``vessel/<sysid>/sim/disturbance``      put         :data:`DISTURBANCE_FIELDS`, the true ``b``
``vessel/<sysid>/sim/alive``            liveliness  while the simulator runs
======================================= =========== =============================================

``vessel/<sysid>/guidance/telemetry``
-------------------------------------
================= ======= =====================================================================
field             unit    meaning
================= ======= =====================================================================
``seq``           \\-      sample number of this publisher, 0, 1, 2, ...: a gap is a lost sample
``t``             s       time of validity of the state the tick used, vehicle clock (the
                          simulator's time in SITL: the ``t`` of ``timeseries.csv``)
``t_node``        s       the guidance service's clock at the tick
``t_ref``         s       time since the reference trajectory started
``x``, ``y``      m       position, north and east (local NED)
``psi``           rad     heading, not wrapped
``u``, ``v``      m/s     surge and sway speed (body)
``r``             rad/s   yaw rate
``x_d``, ``y_d``  m       reference position the law ran on, at ``t_ref`` (null in failsafe); with
                          prediction, at the moment the force acts
``psi_d``         rad     reference heading, not wrapped (null in failsafe)
``x_e``, ``y_e``  m       tracking error the law ran on: ``x - x_d``, ``y - y_d``, or with
                          prediction ``x_p - x_d``, ``y_p - y_d`` (null in failsafe)
``psi_e``         rad     heading error wrapped to (-pi, pi] (null in failsafe)
``x_p``, ``y_p``  m       with prediction, the position predicted to the moment the force acts
                          (`service.core.prediction`), else null
``psi_p``         rad     predicted heading, or null
``tau_cmd_surge`` N       commanded surge force: the setpoint sent (saturated; 0 in failsafe
                          and while disarmed)
``tau_cmd_sway``  N       commanded sway force
``tau_cmd_yaw``   N m     commanded yaw moment
``tau_surge``     N       surge force the vehicle applied, where known, else null
``tau_sway``      N       applied sway force, or null
``tau_yaw``       N m     applied yaw moment, or null
``bhat_surge``    N       disturbance estimate, surge (null in failsafe: the observer is frozen)
``bhat_sway``     N       disturbance estimate, sway
``bhat_yaw``      N m     disturbance estimate, yaw
``failsafe``      bool    the setpoint is a zero-force failsafe
``saturated``     bool    the law asked for more than the actuator limits
``overruns``      \\-      control deadlines missed since start
``state_age``     s       age of the state when the tick used it: since the vehicle sampled it
                          once TIMESYNC has synced the clocks (real time), else since receipt
``lateness``      s       how late the tick ran after its deadline
``time_to_act``   s       from the tick to the moment its force acts on the vehicle (half the
                          TIMESYNC round trip; 0 in lockstep; null before the clocks are synced)
``horizon``       s       what the law predicted the state over, from its sampling to the moment
                          the force acts (null without prediction; `service.core.prediction`)
``thrust``        N       with ``guidance.actuators``: each actuator's commanded thrust, a list
                          in the actuator file's order (null otherwise)
``angle``         rad     each actuator's commanded angle (rudder, azimuth; 0 for fixed ones)
================= ======= =====================================================================

``vessel/<sysid>/guidance/status``
----------------------------------
===================== ====== ==================================================================
field                 unit   meaning
===================== ====== ==================================================================
``seq``               \\-     sample number of this publisher
``t``                 s      the guidance service's clock
``mode``              \\-     ``WAITING_FOR_VEHICLE``, ``WAITING_FOR_STATE``, ``TRACKING`` or
                             ``FAILSAFE``
``armed``             bool   guidance may command non-zero force
``failsafe``          bool   mode is ``FAILSAFE``
``vehicle_connected`` bool   MAVLink link health: the vehicle's HEARTBEAT is current
``state_valid``       bool   the latest state is valid and fresh
``saturated``         bool   the latest setpoint was clipped
``state_age``         s      age of the latest state (null before the first; since sampling once
                             the clocks are synced)
``overruns``          \\-     control deadlines missed since start
``ticks``             \\-     control ticks since start
``rejected``          \\-     MAVLink messages rejected since start
``telemetry_sent``    \\-     telemetry samples published since start
``telemetry_dropped`` \\-     telemetry samples dropped because the queue was full
``telemetry_unsent``  \\-     telemetry samples discarded while no session was open
``zenoh_peers``       \\-     zenoh peers and routers connected
===================== ====== ==================================================================

``rejected_signature`` [-], after ``rejected``: of the rejected messages, those rejected by MAVLink
2 signing (unsigned, bad signature, replayed, timestamp out of window; 0 without a key).
Then ``peer`` (the MAVLink peer's ``host:port``, null before one has proven itself or on a
serial link; a change is published at once), ``peer_changes`` [-] (times it was set or
replaced) and ``peer_dropped`` [-] (datagrams and messages the peer rule dropped: strangers and
senders that have not proven themselves; see `protocol.peer`), ``time_to_act`` [s] (half the
TIMESYNC round trip) and ``clock_offset`` [s] (the vehicle's clock minus the service's; both null
until TIMESYNC has answered).

``vessel/<sysid>/sim/state`` and ``vessel/<sysid>/sim/disturbance``
-------------------------------------------------------------------
``seq``, ``t`` [s] (simulation time), then ``x``, ``y`` [m], ``psi`` [rad], ``u``, ``v`` [m/s],
``r`` [rad/s] and the applied ``tau_surge``, ``tau_sway`` [N], ``tau_yaw`` [N m] (null where
unknown); or ``b_surge``, ``b_sway`` [N], ``b_yaw`` [N m], the true disturbance.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from types import MappingProxyType
from typing import Any, Protocol

from protocol.types import GuidanceMode, GuidanceStatus, GuidanceStatusFlags
from service.core.actuation import AllocatedCommands
from service.node import TickOutput

__all__ = [
    "CHANGE_FIELDS",
    "DISTURBANCE_FIELDS",
    "SIM_STATE_FIELDS",
    "STATUS_FIELDS",
    "TELEMETRY_FIELDS",
    "UNITS",
    "disturbance_sample",
    "key",
    "parse_key",
    "sim_state_sample",
    "status_sample",
    "tick_sample",
]

VESSEL_PREFIX = "vessel"
TELEMETRY = "guidance/telemetry"
STATUS = "guidance/status"
GUIDANCE_ALIVE = "guidance/alive"
CONFIG = "guidance/config"
ACTUATORS = "guidance/actuators"
SIM_STATE = "sim/state"
SIM_DISTURBANCE = "sim/disturbance"
SIM_ALIVE = "sim/alive"
CHANNELS = (
    TELEMETRY, STATUS, GUIDANCE_ALIVE, CONFIG, ACTUATORS, SIM_STATE, SIM_DISTURBANCE, SIM_ALIVE,
)  # fmt: skip

_NAN = math.nan

TELEMETRY_FIELDS: tuple[tuple[str, str], ...] = (
    ("seq", "-"), ("t", "s"), ("t_node", "s"), ("t_ref", "s"),
    ("x", "m"), ("y", "m"), ("psi", "rad"), ("u", "m/s"), ("v", "m/s"), ("r", "rad/s"),
    ("x_d", "m"), ("y_d", "m"), ("psi_d", "rad"),
    ("x_e", "m"), ("y_e", "m"), ("psi_e", "rad"),
    ("x_p", "m"), ("y_p", "m"), ("psi_p", "rad"),
    ("tau_cmd_surge", "N"), ("tau_cmd_sway", "N"), ("tau_cmd_yaw", "N m"),
    ("tau_surge", "N"), ("tau_sway", "N"), ("tau_yaw", "N m"),
    ("bhat_surge", "N"), ("bhat_sway", "N"), ("bhat_yaw", "N m"),
    ("failsafe", "bool"), ("saturated", "bool"),
    ("overruns", "-"), ("state_age", "s"), ("lateness", "s"), ("time_to_act", "s"),
    ("horizon", "s"), ("thrust", "N"), ("angle", "rad"),
)  # fmt: skip
"""``(name, unit)`` of each field of a guidance telemetry sample, in order."""

STATUS_FIELDS: tuple[tuple[str, str], ...] = (
    ("seq", "-"), ("t", "s"), ("mode", "-"),
    ("armed", "bool"), ("failsafe", "bool"), ("vehicle_connected", "bool"),
    ("state_valid", "bool"), ("saturated", "bool"),
    ("state_age", "s"), ("overruns", "-"), ("ticks", "-"), ("rejected", "-"),
    ("rejected_signature", "-"), ("peer", "-"), ("peer_changes", "-"), ("peer_dropped", "-"),
    ("time_to_act", "s"), ("clock_offset", "s"),
    ("telemetry_sent", "-"), ("telemetry_dropped", "-"), ("telemetry_unsent", "-"),
    ("zenoh_peers", "-"),
)  # fmt: skip
"""``(name, unit)`` of each field of a guidance status sample."""

CHANGE_FIELDS = (
    "mode", "armed", "failsafe", "vehicle_connected", "state_valid", "saturated", "peer",
)  # fmt: skip
"""Status fields whose change is published at once (the others ride on the 1 Hz sample)."""

SIM_STATE_FIELDS: tuple[tuple[str, str], ...] = (
    ("seq", "-"), ("t", "s"),
    ("x", "m"), ("y", "m"), ("psi", "rad"), ("u", "m/s"), ("v", "m/s"), ("r", "rad/s"),
    ("tau_surge", "N"), ("tau_sway", "N"), ("tau_yaw", "N m"),
)  # fmt: skip
"""``(name, unit)`` of each field of a simulator state sample."""

DISTURBANCE_FIELDS: tuple[tuple[str, str], ...] = (
    ("seq", "-"), ("t", "s"), ("b_surge", "N"), ("b_sway", "N"), ("b_yaw", "N m"),
)  # fmt: skip
"""``(name, unit)`` of each field of a simulator disturbance sample."""

UNITS = MappingProxyType(
    {
        TELEMETRY: MappingProxyType(dict(TELEMETRY_FIELDS)),
        STATUS: MappingProxyType(dict(STATUS_FIELDS)),
        SIM_STATE: MappingProxyType(dict(SIM_STATE_FIELDS)),
        SIM_DISTURBANCE: MappingProxyType(dict(DISTURBANCE_FIELDS)),
    }
)
"""Channel -> field -> unit (read-only)."""


def key(sysid: int | str, channel: str) -> str:
    """The key expression of ``channel`` (e.g. ``"guidance/telemetry"``) of vessel ``sysid``.

    ``sysid`` may be ``"*"`` to match every vessel.
    """
    return f"{VESSEL_PREFIX}/{sysid}/{channel}"


def parse_key(key_expr: str) -> tuple[int, str] | None:
    """``(sysid, channel)`` of a concrete key expression, or None if it is not one of ours."""
    parts = str(key_expr).split("/")
    if len(parts) != 4 or parts[0] != VESSEL_PREFIX:
        return None
    try:
        sysid = int(parts[1])
    except ValueError:
        return None
    channel = f"{parts[2]}/{parts[3]}"
    return (sysid, channel) if channel in CHANNELS else None


def _opt(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


class _Timing(Protocol):
    lateness: float
    state_age: float
    overruns: int
    time_to_act: float


def tick_sample(
    out: TickOutput,
    now: float,
    *,
    lateness: float = _NAN,
    state_age: float = _NAN,
    overruns: int = 0,
    tau_applied: Sequence[float] | None = None,
    time_to_act: float = _NAN,
) -> dict[str, Any]:
    """The telemetry sample of one tick (without ``seq``, which the publisher adds).

    Parameters
    ----------
    out : TickOutput
        What :meth:`service.node.GuidanceNode.tick` returned.
    now : float
        The node clock at the tick [s].
    lateness, state_age : float
        Tick lateness and the age of the state it used [s] (NaN: unknown, sent as null).
    overruns : int
        Deadlines missed since start.
    tau_applied : (3,), optional
        Force the vehicle applied [N, N, N m], where known.
    time_to_act : float
        From the tick to the moment its force acts on the vehicle [s] (NaN: unknown).
    """
    st, sp, step, ref, p = out.state, out.setpoint, out.step, out.reference, out.predicted
    s: dict[str, Any] = {
        "t": st.time_s,
        "t_node": now,
        "t_ref": out.reference_time,
        "x": st.x,
        "y": st.y,
        "psi": st.psi,
        "u": st.u,
        "v": st.v,
        "r": st.r,
    }
    law = (*ref.pos, *step.eta_e) if ref is not None and step is not None else None
    s |= _fields(_LAW_FIELDS, law)
    s |= _fields(_PREDICTED_FIELDS, (p.x, p.y, p.psi) if p is not None else None)
    s |= _fields(_COMMANDED_FIELDS, (sp.surge, sp.sway, sp.yaw))
    applied = None if tau_applied is None else (_opt(v) for v in tau_applied)
    s |= _fields(_APPLIED_FIELDS, applied)
    s |= _fields(_ESTIMATE_FIELDS, step.b_hat if step is not None else None)
    s["failsafe"] = sp.failsafe
    s["saturated"] = step is not None and step.tau != step.tau_requested
    s["overruns"] = overruns
    s["state_age"] = _opt(state_age)
    s["lateness"] = _opt(lateness)
    s["time_to_act"] = _opt(time_to_act)
    s["horizon"] = _opt(out.horizon)
    commands = out.command.commands if isinstance(out.command, AllocatedCommands) else None
    s["thrust"] = None if commands is None else [c.thrust for c in commands]
    s["angle"] = None if commands is None else [c.angle for c in commands]
    return s


# Groups of telemetry fields set together, in the order they are sent (null together when
# what they hold is not known).
_LAW_FIELDS = ("x_d", "y_d", "psi_d", "x_e", "y_e", "psi_e")  # the reference and the error
_PREDICTED_FIELDS = ("x_p", "y_p", "psi_p")
_COMMANDED_FIELDS = ("tau_cmd_surge", "tau_cmd_sway", "tau_cmd_yaw")
_APPLIED_FIELDS = ("tau_surge", "tau_sway", "tau_yaw")
_ESTIMATE_FIELDS = ("bhat_surge", "bhat_sway", "bhat_yaw")


def _fields(names: tuple[str, ...], values: Iterable[Any] | None) -> dict[str, Any]:
    """``names`` with ``values`` in order, or all null when the values are not known."""
    if values is None:
        return dict.fromkeys(names)
    return dict(zip(names, values, strict=True))


def tick_sample_from_timing(out: TickOutput, now: float, timing: _Timing) -> dict[str, Any]:
    """:func:`tick_sample` with lateness, state age and overruns from a ``TickTiming``."""
    return tick_sample(
        out,
        now,
        lateness=timing.lateness,
        state_age=timing.state_age,
        overruns=timing.overruns,
        time_to_act=timing.time_to_act,
    )


def status_sample(status: GuidanceStatus) -> dict[str, Any]:
    """The status sample of a :class:`~protocol.types.GuidanceStatus` (publisher fields aside)."""
    flags = status.flags
    return {
        "t": status.time_s,
        "mode": GuidanceMode(status.mode).name,
        "armed": bool(flags & GuidanceStatusFlags.ARMED),
        "failsafe": status.mode == GuidanceMode.FAILSAFE,
        "vehicle_connected": bool(flags & GuidanceStatusFlags.VEHICLE_CONNECTED),
        "state_valid": bool(flags & GuidanceStatusFlags.STATE_VALID),
        "saturated": bool(flags & GuidanceStatusFlags.SATURATED),
        "state_age": _opt(status.state_age),
        "overruns": status.overruns,
        "ticks": status.ticks,
        "rejected": status.rejected,
        "rejected_signature": status.rejected_signature,
        "peer": status.peer,
        "peer_changes": status.peer_changes,
        "peer_dropped": status.peer_dropped,
        "time_to_act": _opt(status.time_to_act),
        "clock_offset": _opt(status.clock_offset),
    }


def sim_state_sample(
    t: float, state: Sequence[float], tau_applied: Sequence[float] | None = None
) -> dict[str, Any]:
    """A simulator state sample: ``state`` is ``(x, y, psi, u, v, r)`` at time ``t`` [s]."""
    x, y, psi, u, v, r = (float(c) for c in state)
    tau = (None, None, None) if tau_applied is None else tuple(_opt(c) for c in tau_applied)
    return {
        "t": float(t),
        "x": x,
        "y": y,
        "psi": psi,
        "u": u,
        "v": v,
        "r": r,
        "tau_surge": tau[0],
        "tau_sway": tau[1],
        "tau_yaw": tau[2],
    }


def disturbance_sample(t: float, b: Sequence[float]) -> dict[str, Any]:
    """A simulator disturbance sample: the true ``b`` [N, N, N m] at time ``t`` [s]."""
    return {"t": float(t), "b_surge": float(b[0]), "b_sway": float(b[1]), "b_yaw": float(b[2])}
