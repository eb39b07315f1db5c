"""What an operator asks of the running service from shore: an actuator lost, or back.

A thruster that trips or fouls is known first to the people watching it (the drive's alarm,
the crew, the shore's ESC telemetry): the operator tells the service over zenoh, the query
``vessel/<sysid>/guidance/actuators`` (`service.telemetry.publisher`; ``python -m
service.telemetry actuator``), with ``lose=NAME`` or ``restore=NAME`` (none: only the state).
The query's thread hands the request to the control loop (`OperatorRequests.submit`) and waits
for its answer; the loop takes it before its next tick (`OperatorRequests.take`) and the
allocation reconfigures from that tick on (`service.core.allocation.Allocator.lose`).
`reconfigure` is that step, sans IO: it changes the allocation and says in one line what it
did, what the actuators left can give on each axis alone (`Allocator.capacity`) and which axes
they cannot give alone at all (the allocation still gives what it can of those together with
the others: its weighted least squares within reach, the observer fed what is made).

Why not a MAVLink command: the service's MAVLink link is to its vehicle, not to a ground
station (ArduPilot's GCS talks to ArduPilot), and zenoh is already the service's shore side,
with its TLS and access control. Why not the observer: a lost thruster looks to it exactly
like a step of the disturbance (eq. 8 estimates whatever force is not commanded), and which
thruster it was is not in the motion within a tick; a drive's own feedback is.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from service.core.actuation import AllocatedActuation
from service.core.allocation import AXES, Allocator, axes_not_alone

__all__ = ["ACTIONS", "OperatorRequest", "OperatorRequests", "reconfigure"]

ACTIONS = ("lose", "restore")
ANSWER_TIMEOUT = 2.0  # [s] a query waits this long for the loop (it ticks at tens of Hz)


@dataclass
class OperatorRequest:
    """One request: ``action`` of `ACTIONS` on actuator ``name`` (None, None: the state)."""

    action: str | None
    name: str | None
    capacity: tuple[tuple[float, float], ...] | None = None  # after it, worked out beforehand
    done: threading.Event = field(default_factory=threading.Event)
    reply: dict[str, Any] = field(default_factory=dict)


def reconfigure(
    actuation: AllocatedActuation | None, request: OperatorRequest, tick: int
) -> tuple[dict[str, Any], str | None]:
    """Apply ``request`` to the allocation from tick ``tick`` on; return the reply (JSON-able)
    and the line to log and announce (None: nothing changed).

    A bad request (no allocation, an unknown actuator or action) changes nothing; its reply
    has ``error``, one line naming what is wrong.
    """
    if actuation is None:
        return {"error": "actuators: this service does not allocate (no guidance.actuators)"}, None
    alloc = actuation.allocator
    names = list(alloc.names)
    line = None
    if request.action is not None:
        if request.action not in ACTIONS:
            return {
                "error": f"action: expected one of {list(ACTIONS)}, got {request.action!r}"
            }, None
        if request.name not in names:
            return {"error": f"{request.action}: {request.name!r} is not one of {names}"}, None
        if request.action == "lose":
            alloc.lose(request.name)
            line = f"actuator {request.name} lost: allocating without it from tick {tick}; "
        else:
            alloc.restore(request.name)
            line = f"actuator {request.name} restored: allocating to it from tick {tick}; "
    capacity = request.capacity if request.capacity is not None else alloc.capacity()
    lost = axes_not_alone(capacity, alloc.settings.shortfall_tolerance)
    if line is not None:
        alone = ", ".join(
            f"{axis} {lo:.2f}..{hi:.2f} {unit}"
            for axis, (lo, hi), unit in zip(AXES, capacity, ("N", "N", "N m"), strict=True)
        )
        line += f"alone the actuators give {alone}"
        if lost:
            line += f"; {', '.join(lost)} not alone"
    reply = {
        "actuators": names,
        "lost": sorted(alloc.lost),
        "capacity": {axis: list(ends) for axis, ends in zip(AXES, capacity, strict=True)},
        "not_alone": lost,
        "from_tick": tick,
    }
    if line is not None:
        reply["text"] = line
    return reply, line


class OperatorRequests:
    """Requests handed from a query's thread to the control loop (module notes).

    Parameters
    ----------
    allocator : Allocator, optional
        The service's: the query's thread works out what the actuators can give after the
        request (`Allocator.capacity`, tens of ms) before handing it over, so that the loop
        only applies it. None: the service does not allocate (every request is refused).
    """

    def __init__(self, allocator: Allocator | None = None) -> None:
        self.allocator = allocator
        self._queue: queue.SimpleQueue[OperatorRequest] = queue.SimpleQueue()

    def submit(
        self, parameters: Mapping[str, str], timeout: float = ANSWER_TIMEOUT
    ) -> dict[str, Any]:
        """The reply to a query's ``parameters`` (``lose=NAME``, ``restore=NAME`` or none),
        once the loop has taken it; ``error`` if it is malformed or the loop did not answer."""
        asked = [a for a in ACTIONS if a in parameters]
        unknown = sorted(set(parameters) - set(ACTIONS))
        if unknown or len(asked) > 1:
            got = dict(parameters)
            return {"error": f"parameters: expected one of lose=NAME, restore=NAME, got {got}"}
        action = asked[0] if asked else None
        request = OperatorRequest(action, parameters[action] if action else None)
        alloc = self.allocator
        if alloc is not None and (action is None or request.name in alloc.names):
            lost = set(alloc.lost)  # a copy: the loop owns the set
            if request.name is not None:
                (lost.add if action == "lose" else lost.discard)(request.name)
            request.capacity = alloc.capacity(lost)
        self._queue.put(request)
        if not request.done.wait(timeout):
            return {"error": f"the control loop did not take the request within {timeout:g} s"}
        return request.reply

    def take(self) -> list[OperatorRequest]:
        """The requests waiting (the loop answers each and sets its ``done``)."""
        out = []
        while True:
            try:
                out.append(self._queue.get_nowait())
            except queue.Empty:
                return out
