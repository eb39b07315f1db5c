"""What an operator asks of the running service from shore: an actuator lost, or back.

A thruster that trips or fouls is known first to the people watching it (the drive's alarm,
the crew, the shore's ESC telemetry): the operator tells the service over zenoh, the query
``vessel/<sysid>/guidance/actuators`` (`service.telemetry.publisher`; ``python -m
service.telemetry actuator``), with ``lose=NAME`` or ``restore=NAME`` (none: only the state).
The query's thread hands the request to the control loop (`OperatorRequests.submit`) and waits
for its answer; the loop takes it before its next tick (`OperatorRequests.take`) and the
allocation reconfigures from that tick on (`service.core.allocation.Allocator.lose`).
`reconfigure` is that step, sans IO: it changes the allocation and says in one line what it
did, and which axes the actuators left cannot give (the allocation gives those up: their force
error is not chased, the others are still met).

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

__all__ = ["ACTIONS", "OperatorRequest", "OperatorRequests", "reconfigure"]

ACTIONS = ("lose", "restore")
ANSWER_TIMEOUT = 2.0  # [s] a query waits this long for the loop (it ticks at tens of Hz)


@dataclass
class OperatorRequest:
    """One request: ``action`` of `ACTIONS` on actuator ``name`` (None, None: the state)."""

    action: str | None
    name: str | None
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
    names = [a.name for a in alloc.actuators.actuators]
    line = None
    if request.action is not None:
        if request.action not in ACTIONS:
            return {
                "error": f"action: expected one of {list(ACTIONS)}, got {request.action!r}"
            }, None
        if request.name not in names:
            return {"error": f"{request.action}: {request.name!r} is not one of {names}"}, None
        if request.action == "lose":
            given_up = alloc.lose(request.name)
            left = (
                f"{', '.join(given_up)} cannot be given without it and are given up"
                if given_up
                else "every axis still controllable"
            )
            line = f"actuator {request.name} lost: allocating without it from tick {tick}; {left}"
        else:
            alloc.restore(request.name)
            line = f"actuator {request.name} restored: allocating to it from tick {tick}"
    reply = {
        "actuators": names,
        "lost": sorted(alloc.lost),
        "uncontrollable": alloc.uncontrollable(),
        "from_tick": tick,
    }
    if line is not None:
        reply["text"] = line
    return reply, line


class OperatorRequests:
    """Requests handed from a query's thread to the control loop (module notes)."""

    def __init__(self) -> None:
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
        request = (
            OperatorRequest(asked[0], parameters[asked[0]])
            if asked
            else OperatorRequest(None, None)
        )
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
