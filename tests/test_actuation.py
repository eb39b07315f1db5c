"""The observer is fed the force the vehicle applies, not the one the law asked for (issue 17).

In process, on the paper's scenario and gains, against a plant whose force is what ArduPilot's
omni frame makes of the RC inputs the profile's actuation sends (`force_from_rc`, the forward
model from PWM): no EKF, no link, no delay, so what is left is the observer's input alone.

* With CyberShip II's frame the observer error is the direct run's (ideal actuators) to within
  2x per axis.
* With a frame of half the thrust the transient and the disturbance ask for more than it can
  give and it scales the force down most of the time: fed the applied force, the observer still
  tracks the disturbance as on the direct run; fed the force asked for (the vehicle's model
  swapped for one that reports the request as applied), its estimate runs off by hundreds of
  newtons and the tracking with it. A node that fed the request would fail the first check.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from plant_sim.closed_loop import plant_rhs
from plant_sim.integrator import integrate
from plant_sim.scenario import Scenario
from protocol.types import Vec3, VesselState
from service.config.frame import load_frame
from service.core.actuation import Actuation, Applied, ForceActuation, OmniFrameActuation
from service.core.thrusters import ThrusterFrame, force_from_rc
from service.node import GuidanceNode
from service.record.timeseries import Timeseries
from tests.conftest import CYBERSHIP2

pytestmark = pytest.mark.slow  # 10 000 ticks of the frame model twice a tick

DURATION = 100.0  # [s]
OBSERVER_AFTER = 50.0  # [s] as the summary's observer error
FRAME = load_frame(CYBERSHIP2)


def half_thrust(frame: ThrusterFrame) -> ThrusterFrame:
    weaker = [
        dataclasses.replace(t, max_forward=0.5 * t.max_forward, max_reverse=0.5 * t.max_reverse)
        for t in frame.thrusters
    ]
    return dataclasses.replace(frame, thrusters=tuple(weaker))


class ReportsTheRequest:
    """The wrong model: the frame's command, but the request reported as applied."""

    def __init__(self, frame: ThrusterFrame) -> None:
        self.omni = OmniFrameActuation(frame)

    def apply(self, tau: Vec3, surge_speed: float = 0.0) -> Applied:
        applied = self.omni.apply(tau, surge_speed)
        return Applied(tau, applied.scaled, applied.command)


def run(paper: Scenario, frame: ThrusterFrame, actuation: Actuation) -> tuple[np.ndarray, float]:
    """The closed loop through ``frame`` (the plant applies what its PWM give); the observer's
    RMS error per axis after `OBSERVER_AFTER` and the RMS position error of the last 20 s."""
    g = paper.guidance
    node = GuidanceNode(g, actuation=actuation)
    node.start(0.0)
    x = (*paper.eta0, *paper.nu0)
    b = paper.disturbance()
    errors, position = [], []
    for k in range(round(DURATION / g.period)):
        t = k * g.period
        out = node.track(VesselState(t, *x), t, fresh=True, armed=True)
        assert out.command is not None and out.step is not None
        rc = out.command
        applied = force_from_rc(frame, rc.steering_us, rc.throttle_us, rc.lateral_us)
        if t >= OBSERVER_AFTER:
            errors.append(np.subtract(out.step.b_hat, b(t)))
        if t >= DURATION - 20.0:
            ref = g.reference(t).pos
            position.append(math.hypot(x[0] - ref[0], x[1] - ref[1]))
        x = integrate(plant_rhs(paper.truth, b, applied), t, x, g.period, paper.substeps)
    rms = np.sqrt(np.mean(np.square(errors), axis=0))
    return rms, float(np.sqrt(np.mean(np.square(position))))


def direct_observer_error(paper_run: Timeseries) -> np.ndarray:
    late = (paper_run["t"] >= OBSERVER_AFTER) & (paper_run["t"] <= DURATION)
    return np.array([
        np.sqrt(np.mean((paper_run[f"bhat_{a}"] - paper_run[f"b_{a}"])[late] ** 2))
        for a in ("surge", "sway", "yaw")
    ])  # fmt: skip


def test_the_force_actuation_applies_what_it_is_sent() -> None:
    assert ForceActuation().apply((1.0, -2.0, 3.0)) == Applied((1.0, -2.0, 3.0), False, None)


def test_through_cybership2s_frame_the_observer_is_the_direct_runs(paper, paper_run) -> None:
    direct = direct_observer_error(paper_run)
    observer, _ = run(paper, FRAME, OmniFrameActuation(FRAME))
    print(f"\nobserver RMS error, frame {observer}, direct {direct}")
    assert np.all(observer <= 2.0 * direct), (observer, direct)


def test_a_frame_that_scales_the_force_down_needs_the_applied_force(paper, paper_run) -> None:
    direct = direct_observer_error(paper_run)
    weak = half_thrust(FRAME)
    applied, tracking = run(paper, weak, OmniFrameActuation(weak))
    requested, tracking_requested = run(paper, weak, ReportsTheRequest(weak))
    print(
        f"\nhalf thrust: observer RMS error fed the applied force {applied} (position "
        f"{tracking:.3f} m), fed the request {requested} (position {tracking_requested:.3f} m)"
    )
    assert np.all(applied <= 2.0 * direct), (applied, direct)
    assert np.all(requested > 10.0 * direct), "the wrong observer input went unnoticed"
    assert tracking < tracking_requested
