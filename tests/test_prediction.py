"""Prediction to the moment the force acts, and the observer at sample times (issue 11)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
import yaml

from plant_sim.closed_loop import plant_rhs
from plant_sim.delayed import DelayedRun, Link, run_delayed
from plant_sim.disturbance import NoDisturbance
from plant_sim.integrator import integrate, rk4_step
from plant_sim.scenario import Scenario, load_scenario
from plant_sim.simulate import simulate
from protocol.types import VesselState
from service.config.fields import ConfigError
from service.config.guidance import load_guidance
from service.core.model import coriolis_damping_force, mass_matrix, vessel_derivative
from service.core.observer import DisturbanceObserver
from service.core.prediction import ForceHistory, Predictor, SampledObserver, vessel_rk4
from service.node import GuidanceNode
from service.record.timeseries import tracking_errors
from tests.conftest import CYBERSHIP2, PAPER

TICKS = 1000  # [-] 10 s at 100 Hz
STEADY_FROM = 10.0  # [s]
CELL = 35.0  # [s]


def _doc(**guidance: object) -> dict:
    doc = yaml.safe_load(PAPER.read_text())
    doc["vessel"] = str(CYBERSHIP2)
    doc["guidance"].update(guidance)
    return doc


def _load(tmp_path: Path, doc: dict, name: str = "s.yaml") -> Scenario:
    p = tmp_path / name
    p.write_text(yaml.safe_dump(doc))
    return load_scenario(p)


def _lockstep(paper: Scenario, times: str, prediction: bool = True) -> list[tuple[float, ...]]:
    """Node and plant in lockstep; ``times``: 'none', 'equal' or 'act_later'."""
    g = paper.guidance
    g = dataclasses.replace(g, prediction=dataclasses.replace(g.prediction, enabled=prediction))
    node = GuidanceNode(g)
    node.start(0.0)
    x = (*paper.eta0, *paper.nu0)
    b = paper.disturbance()
    out: list[tuple[float, ...]] = []
    for k in range(TICKS):
        t = k * g.period
        state = VesselState(t, *x)
        if times == "none":
            o = node.track(state, t, fresh=True, armed=True)
        elif times == "equal":
            o = node.track(state, t, fresh=True, armed=True, sampled_at=t, act_at=t)
        else:
            o = node.track(state, t, fresh=True, armed=True, sampled_at=t, act_at=t + 0.1)
        tau = (o.setpoint.surge, o.setpoint.sway, o.setpoint.yaw)
        out.append((*x, *tau))
        x = integrate(plant_rhs(paper.truth, b, tau), t, x, g.period, paper.substeps)
    return out


def test_lockstep_times_are_bit_identical(paper):
    """sampled_at == act_at == the state's time is the undelayed loop to the last bit, and the
    undelayed loop is the in-process simulation's."""
    plain = _lockstep(paper, "none")
    assert _lockstep(paper, "equal") == plain
    ts = simulate(dataclasses.replace(paper, duration=TICKS * paper.guidance.period))
    assert np.array_equal(np.array(plain)[:, 0], ts["x"][:TICKS])
    assert np.array_equal(np.array(plain)[:, 6], ts["tau_surge"][:TICKS])


def test_prediction_off_ignores_the_act_time(paper):
    assert _lockstep(paper, "act_later", prediction=False) == _lockstep(paper, "none")


def test_tick_output_carries_prediction(paper):
    node = GuidanceNode(paper.guidance)
    node.start(0.0)  # the reference starts at the first state's sample time
    first = VesselState(0.0, 1.0, 1.0, 0.5, 0.1, 0.0, 0.0)
    out = node.track(first, 0.02, fresh=True, armed=True, sampled_at=0.0, act_at=0.07)
    assert out.predicted is not None
    assert out.horizon == pytest.approx(0.07) and not out.horizon_clipped
    assert out.predicted.time_s == pytest.approx(0.07)
    # Surge 0.1 m/s at heading 0.5 rad for 70 ms: x moves about 0.1 cos(0.5) 0.07 m.
    assert out.predicted.x - 1.0 == pytest.approx(0.1 * math.cos(0.5) * 0.07, rel=0.05)
    assert out.reference_time == pytest.approx(0.07)
    second = VesselState(0.01, 1.0, 1.0, 0.5, 0.1, 0.0, 0.0)
    clipped = node.track(second, 0.03, fresh=True, armed=True, sampled_at=0.01, act_at=2.0)
    assert clipped.horizon_clipped and clipped.horizon == 0.5
    third = VesselState(0.02, 1.0, 1.0, 0.5, 0.1, 0.0, 0.0)
    back = node.track(third, 0.04, fresh=True, armed=True, sampled_at=0.02, act_at=0.01)
    assert back.horizon_clipped and back.horizon == 0.0
    assert node.horizon_clips == 2


def test_predictor_equals_the_plant_to_rounding(paper):
    """Perfect model, disturbance equal to the estimate held: the prediction is the plant's own
    RK4 over the same zero-order-hold pieces, to rounding."""
    hist = ForceHistory()
    for t, tau in ((-0.1, (1.0, -2.0, 0.3)), (0.013, (2.0, 0.5, -0.1)), (0.045, (-1.0, 1.0, 0.2))):
        hist.record(t, tau)
    b_hat = (0.4, -0.7, 0.05)
    x0 = (1.0, 2.0, 0.8, 0.3, -0.05, 0.02)
    segments = hist.segments(0.0, 0.1)
    assert [round(a, 6) for a, _, _ in segments] == [0.0, 0.013, 0.045]
    pred = Predictor(paper.truth, 0.01).predict(x0, segments, b_hat)
    x = x0
    for a, b, tau in segments:
        n = math.ceil((b - a) / 0.01 - 1e-9)
        for i in range(n):
            x = rk4_step(
                plant_rhs(paper.truth, lambda t: b_hat, tau), a + i * (b - a) / n, x, (b - a) / n
            )
    assert np.allclose(pred, x, rtol=0.0, atol=1e-13)


def test_vessel_rk4_is_the_model(paper):
    step = vessel_rk4(paper.truth)
    x = (0.5, -1.0, 2.0, 0.4, -0.2, 0.3)
    f = (3.0, -1.0, 0.5)
    ref = rk4_step(lambda t, s: vessel_derivative(paper.truth, s, f), 0.0, x, 0.01)
    assert np.allclose(step(x, *f, 0.01), ref, rtol=0.0, atol=1e-15)


def test_sampled_observer_is_eq8_exactly(vessel):
    """Any interval, force steps inside it: the closed form against eq. 8 integrated by
    solve_ivp (velocity part of the bracket held), for a full symmetric K0."""
    K0 = ((2.0, 0.3, 0.1), (0.3, 1.5, 0.2), (0.1, 0.2, 3.0))
    obs = DisturbanceObserver.create(vessel, K0, 0.01)
    so = SampledObserver(obs)
    beta0, nu = (0.3, -0.2, 0.1), (0.4, 0.05, -0.02)
    segs = [(0.0, 0.004, (1.0, 2.0, -1.0)), (0.004, 0.011, (-2.0, 0.5, 0.3)),
            (0.011, 0.0137, (0.1, 0.2, 0.3))]  # fmt: skip
    n = np.array(coriolis_damping_force(vessel, *nu))
    k0, k0m = np.array(K0), np.array(K0) @ mass_matrix(vessel)

    def rhs(t: float, beta: np.ndarray) -> np.ndarray:
        tau = next(np.array(f) for a, b, f in segs if a <= t < b or b == segs[-1][1] == t)
        return -k0 @ (beta + (-n + tau + k0m @ np.array(nu)))

    beta = np.array(beta0)
    for a, b, _ in segs:
        beta = scipy.integrate.solve_ivp(rhs, (a, b), beta, rtol=1e-12, atol=1e-14).y[:, -1]
    assert np.allclose(so.advance(beta0, nu, segs), beta, rtol=0.0, atol=1e-10)
    phi, _ = so.matrices(0.0137)
    assert np.allclose(phi, scipy.linalg.expm(-k0 * 0.0137), atol=1e-15)
    # One force over one period is DisturbanceObserver.propagate, bit for bit.
    one = [(5.0, 5.01, (1.0, 2.0, 3.0))]
    assert so.advance(beta0, nu, one) == obs.propagate(beta0, nu, (1.0, 2.0, 3.0))


def test_force_history():
    h = ForceHistory()
    assert h.acting(0.0) == (0.0, 0.0, 0.0)
    h.record(1.0, (1.0, 0.0, 0.0))
    h.record(2.0, (2.0, 0.0, 0.0))
    h.record(3.0, (3.0, 0.0, 0.0))
    assert h.segments(0.5, 2.5) == [
        (0.5, 1.0, (0.0, 0.0, 0.0)), (1.0, 2.0, (1.0, 0.0, 0.0)), (2.0, 2.5, (2.0, 0.0, 0.0))
    ]  # fmt: skip
    h.record(2.0, (5.0, 0.0, 0.0))  # a new force for an act time already held supersedes
    assert h.times == [1.0, 2.0] and h.acting(2.5) == (5.0, 0.0, 0.0)
    h.forget_before(2.1)
    assert h.times == [2.0]


@pytest.mark.parametrize(
    ("prediction", "message"),
    [
        ({"enabled": "yes"}, "guidance.prediction.enabled: expected true or false"),
        ({"max_horizon": -0.1}, "guidance.prediction.max_horizon: must be positive"),
        ({"max_horizon": 9.0}, "guidance.prediction.max_horizon: must be at most 2"),
        ({"horizon": 0.5}, "guidance.prediction.horizon: unknown field"),
        ([1, 2], "guidance.prediction: expected a mapping"),
    ],
)
def test_prediction_config_errors(tmp_path, prediction, message):
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(_doc(prediction=prediction)))
    with pytest.raises(ConfigError, match=message) as info:
        load_guidance(p)
    assert "\n" not in str(info.value) and str(p) in str(info.value)


def test_prediction_config_defaults(paper, tmp_path):
    assert paper.guidance.prediction.enabled and paper.guidance.prediction.max_horizon == 0.5
    s = _load(tmp_path, _doc(prediction={"enabled": False, "max_horizon": 0.25}))
    assert not s.guidance.prediction.enabled and s.guidance.prediction.max_horizon == 0.25


# The in-process delayed link -------------------------------------------------------------------


def _cell(tmp_path: Path, scale: float = 1.0, disturbance: bool = True) -> Scenario:
    """The fault study's cell: on the reference at its velocity, the observer at b(0)."""
    import sys

    sys.path.insert(0, str(PAPER.parents[2] / "bench"))
    from study_faults import cell_scenario

    path = cell_scenario(tmp_path, CELL, STEADY_FROM, True, scale)
    if not disturbance:
        doc = yaml.safe_load(path.read_text())
        doc["simulation"]["disturbance"] = [{"type": "none"}]
        doc["guidance"]["initial_b_hat"] = [0.0, 0.0, 0.0]
        path.write_text(yaml.safe_dump(doc))
    return load_scenario(path)


def _steady(run: DelayedRun) -> tuple[float, float]:
    ts = run.timeseries
    ex, ey, _ = tracking_errors(ts)
    pos = np.hypot(ex, ey)[ts["t"] >= STEADY_FROM]
    return float(np.sqrt(np.mean(pos * pos))), float(np.max(pos))


def test_zero_delay_link_is_the_in_process_loop(tmp_path):
    """No delay, state at the control rate, phase 0: the event model is the undelayed loop."""
    s = dataclasses.replace(_cell(tmp_path), duration=8.0)
    run = run_delayed(s, Link(state_rate=s.guidance.rate))
    ts = simulate(s)
    n = run.timeseries["t"].size
    assert n == 801
    assert np.allclose(run.timeseries["x"], ts["x"][:n], rtol=0.0, atol=1e-12)
    # Recorded at the tick, before the tick's own setpoint reaches the vehicle.
    assert np.allclose(run.timeseries["tau_sway"][1:], ts["tau_sway"][: n - 1], atol=1e-9)


def test_perfect_model_prediction_error_is_the_observer_residual(tmp_path):
    """No disturbance, perfect model, 100 ms horizon: the predicted position at act_at equals
    the true one but for the sampled observer's residual estimate b_hat (nonzero only by its
    discretisation), which the prediction holds over h: |error| <= h^2 |b_hat|max / (2 m_min)."""
    s = _cell(tmp_path, disturbance=False)
    rate = s.guidance.rate
    run = run_delayed(s, Link.symmetric(0.05, state_rate=rate), duration=8.0)
    ts = run.timeseries
    b_hat = np.hypot(ts["bhat_surge"], ts["bhat_sway"]).max()
    m_min = min(s.truth.m11, s.truth.m22)  # [kg]
    bound = 0.5 * 0.1**2 * b_hat / m_min
    assert 0.0 < np.nanmax(run.prediction_error) <= 1.5 * bound
    assert np.nanmax(run.prediction_error) < 1e-7  # [m]


@pytest.mark.slow
def test_delayed_run_with_prediction_meets_the_targets(tmp_path):
    """Issue 11's targets at 100 Hz: 50 ms each way RMS within 2x of zero delay; 100 ms each
    way stable (worst steady error within 5x of zero delay's, far below the 10 cm that marks
    divergence); 20 % model mismatch at 50 ms below 2 cm RMS. Without prediction 50 ms each
    way diverges (the analysis' spectral radius there is 1.08)."""
    s = _cell(tmp_path)
    rms0, max0 = _steady(run_delayed(s, Link()))
    rms50, _ = _steady(run_delayed(s, Link.symmetric(0.05)))
    assert rms50 <= 2.0 * rms0
    _, max100 = _steady(run_delayed(s, Link.symmetric(0.1)))
    assert max100 < 5.0 * max0
    for scale in (0.8, 1.2):
        rms, _ = _steady(run_delayed(_cell(tmp_path, scale), Link.symmetric(0.05)))
        assert rms < 0.02  # [m]
    _, worst = _steady(run_delayed(s, Link.symmetric(0.05), prediction=False))
    assert worst > 1.0  # [m]


@pytest.mark.slow
def test_delayed_run_with_jitter_and_loss_stays_bounded(tmp_path):
    """+-10 ms jitter at 50 ms each way and 20 % loss: the prediction uses the actual sample
    times, so the loop stays within 2 cm RMS; nothing fails safe."""
    s = _cell(tmp_path)
    run = run_delayed(s, Link.symmetric(0.05, jitter=0.01, loss=0.2, seed=3))
    rms, _ = _steady(run)
    assert rms < 0.02 and run.failsafes == 0 and run.timeouts == 0
    assert NoDisturbance()(0.0) == (0.0, 0.0, 0.0)
