"""Behaviour the paper's theory implies, in closed loop on the project's sampled loop.

* Constant disturbance: b~ = b - b_hat obeys b~_dot = -K0 b~ (eq. 11 with b_dot = 0) whatever
  the ship does, so b~(t) = expm(-K0 t) b~(0) up to the sampling error of the observer, and
  then the tracking error goes to zero (eq. 27 with b~ -> 0) at lambda = C1 + 1/C2.
* Actuator limits: tau stays inside them, the observer still converges (it is fed the applied
  force), and the SATURATED flag shows in the status and in the telemetry samples.
* A mismatched nominal model: the observer estimates the lumped disturbance b + Delta, Delta
  the model error along the motion; the error stays bounded by the matched-model figures plus
  the ISS gain times |Delta|.
* Circle, line and waypoints references from YAML are tracked; full 3x3 gains load and run.

Every expected value below is derived (the paper's theory, or ``tests/independent.py``), with
the parameters typed in, not read from the code under test.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg

from plant_sim.closed_loop import plant_rhs
from plant_sim.integrator import integrate
from plant_sim.scenario import Scenario, load_scenario
from plant_sim.simulate import simulate
from protocol.mapping import decode_guidance_status, encode_guidance_status
from protocol.mavlink import new_mav
from protocol.types import GuidanceStatusFlags, VesselState
from service.events import StateReceived, Ticked, VehicleHeartbeat
from service.options import ServiceOptions
from service.record.timeseries import Timeseries, summary, tracking_errors
from service.session import GuidanceSession
from service.telemetry.schema import status_sample, tick_sample
from tests import independent as ind
from tests.conftest import CYBERSHIP2_ALT
from tests.sitl_helpers import scenario_file

T = 0.01  # [s] the paper scenario's period (100 Hz)
B_CONST = (1.0, -0.8, 0.3)  # [N, N, N m] a constant disturbance
K0_FULL = [[2.0, 0.3, 0.1], [0.3, 1.5, 0.0], [0.1, 0.0, 2.5]]  # symmetric, eigenvalues > 1.3
C1_FULL = [[0.06, 0.01, 0.0], [0.01, 0.05, 0.005], [0.0, 0.005, 0.05]]
C2_FULL = [[120.0, 5.0, 0.0], [5.0, 110.0, 2.0], [0.0, 2.0, 120.0]]
LAMBDA = 0.05 + 1.0 / 120.0  # [1/s] decay rate of the position error (C1 + 1/C2)
AXES = ("surge", "sway", "yaw")


def b_tilde(ts: Timeseries) -> np.ndarray:
    return np.column_stack([ts[f"b_{a}"] - ts[f"bhat_{a}"] for a in AXES])


def position_error(ts: Timeseries) -> np.ndarray:
    ex, ey, _ = tracking_errors(ts)
    return np.hypot(ex, ey)


def constant_scenario(tmp_path: Path, name: str, **changes) -> Scenario:
    path = scenario_file(
        tmp_path,
        f"{name}.yaml",
        simulation__disturbance=[{"type": "sinusoids", "bias": list(B_CONST)}],
        simulation__duration=300.0,
        simulation__steady_window=[200.0, 300.0],
        **changes,
    )
    return load_scenario(path)


def observer_sampling_error(ts: Timeseries, k0: np.ndarray) -> np.ndarray:
    """Bound on |b~_k - expm(-K0 t_k) b~_0| per axis from holding eq. 8's bracket.

    Over a period the observer holds w = K0 M nu - n(nu) + tau; tau is held anyway, the rest
    drifts by w_dot T. Each period then adds an error of K0 T^2 / 2 |w_dot| to beta, which the
    observer forgets at K0 T per period: the error settles below (T / 2) max |w_dot|. w_dot is
    taken from the record with the independent model (finite differences of nu).
    """
    nu = np.column_stack([ts["u"], ts["v"], ts["r"]])
    w = (k0 @ ind.mass_matrix() @ nu.T).T - ind.hydro_force(nu)
    w_dot = np.gradient(w, T, axis=0)
    return 0.5 * T * np.max(np.abs(w_dot), axis=0)


def check_exponential_decay(ts: Timeseries, k0: np.ndarray, what: str) -> None:
    t = ts["t"]
    first = t <= 20.0  # 40 observer time constants: the decay is over
    predicted = np.array([scipy.linalg.expm(-k0 * tk) @ np.array(B_CONST) for tk in t[first]])
    deviation = np.max(np.abs(b_tilde(ts)[first] - predicted), axis=0)
    bound = observer_sampling_error(ts, k0) * math.sqrt(np.linalg.cond(k0))
    for i, axis in enumerate(AXES):
        assert deviation[i] <= bound[i], (
            f"{what}: b~_{axis} left expm(-K0 t) b~(0) by {deviation[i]:.4g}, "
            f"more than the sampling error {bound[i]:.4g}"
        )


def test_constant_disturbance_estimate_decays_as_exp_minus_k0_t(tmp_path):
    ts = simulate(constant_scenario(tmp_path, "const"))
    check_exponential_decay(ts, np.diag([2.0, 2.0, 2.0]), "constant b")
    # A wrong observer gain would leave the band: exp(-1.5 t) - exp(-2 t) peaks at 0.11, against
    # sampling bounds of 0.02-0.06 N on the axes.


def test_constant_disturbance_tracking_error_goes_to_zero(tmp_path):
    ts = simulate(constant_scenario(tmp_path, "const"))
    e = position_error(ts)
    t = ts["t"]
    # The exponential phase: the error decays at C1 + 1/C2 once b~ and chi_e are quasi-static.
    rate = math.log(e[t.searchsorted(40.0)] / e[t.searchsorted(100.0)]) / 60.0
    assert 0.97 * LAMBDA <= rate <= 1.03 * LAMBDA, (
        f"decay rate of the position error moved: {rate:.5f} 1/s, theory {LAMBDA:.5f}"
    )
    # Then zero, up to the sampling floor: the observer's hold error on the ellipse (w_dot of
    # about 0.1 N/s, so (T/2) 0.1 = 0.5 mN) through the ISS gain 1 / (C2 lambda) = 0.14 m/N
    # gives about 0.07 mm; the sinusoidal disturbance of the paper gives 6.5 mm RMS.
    late = np.max(e[t >= 200.0])
    assert late < 1e-4, f"position error with constant b does not vanish: {late:.3g} m"
    assert np.max(np.abs(b_tilde(ts)[t >= 20.0])) < 2e-3, "b~ does not vanish for constant b"


def test_full_gains_load_and_run(tmp_path):
    """Full (non-diagonal) C1, C2 and K0 from YAML: loaded as written, the estimate decays as
    the matrix exponential expm(-K0 t) b~(0), and the ship converges."""
    gains = {"C1": C1_FULL, "C2": C2_FULL, "K0": K0_FULL}
    scen = constant_scenario(tmp_path, "full", guidance__gains=gains)
    g = scen.guidance
    for name, value in gains.items():
        np.testing.assert_array_equal(getattr(g, name), value, err_msg=f"gains.{name} as loaded")
    ts = simulate(scen)
    check_exponential_decay(ts, np.array(K0_FULL), "full K0")
    late = np.max(position_error(ts)[ts["t"] >= 200.0])
    assert late < 1e-4, f"full gains: position error does not vanish: {late:.3g} m"


LIMITS = {"surge": 3.0, "sway": 3.0, "yaw": 2.0}  # [N, N, N m], below the first commands


def test_actuator_limits_hold_and_the_observer_sees_the_applied_force(tmp_path):
    """The first sway command (6.86 N) is clipped to 3 N. With the applied force fed to it the
    observer's identity b~_dot = -K0 b~ does not involve tau at all, so the estimate decays
    exactly as without limits; fed the requested force it would absorb the clipped part."""
    scen = constant_scenario(tmp_path, "lim", guidance__actuator_limits=LIMITS)
    ts = simulate(scen)
    for axis, lim in LIMITS.items():
        peak = np.max(np.abs(ts[f"tau_{axis}"]))
        assert peak <= lim, f"|tau_{axis}| reached {peak} beyond its limit {lim}"
    assert np.max(np.abs(ts["tau_sway"])) == LIMITS["sway"], "the sway limit never bound"
    check_exponential_decay(ts, np.diag([2.0, 2.0, 2.0]), "with actuator limits")
    late = np.max(position_error(ts)[ts["t"] >= 200.0])
    assert late < 1e-4, f"with limits: position error does not vanish: {late:.3g} m"


def test_saturated_flag_in_status_and_telemetry(tmp_path):
    """The session, driven tick by tick (lockstep, sans IO) against the simulated vessel: while
    the law asks for more than the limits the status carries SATURATED (also after a MAVLink
    round trip) and each telemetry sample says ``saturated``; once the commands are inside,
    both clear."""
    scen = constant_scenario(tmp_path, "flag", guidance__actuator_limits=LIMITS)
    options = ServiceOptions(arm=False, lockstep=True, status_rate=0.0)
    session = GuidanceSession(scen.guidance, options)
    session.receive(VehicleHeartbeat(armed=True), 0.0)
    dist = scen.disturbance()
    x = (*scen.eta0, *scen.nu0)
    mav = new_mav(1, 191)
    flags, samples, status_flags, clipped = [], [], [], []
    lim = np.array(list(LIMITS.values()))
    for k in range(3000):  # 30 s
        t = k * T
        if k % 100 == 0:  # the vehicle's 1 Hz HEARTBEAT
            session.receive(VehicleHeartbeat(armed=True), t)
        session.receive(StateReceived(VesselState(t, *x)), t)
        (out,) = [o.out for o in session.poll(t) if isinstance(o, Ticked)]
        assert out.step is not None
        sp = out.setpoint
        tau = (sp.surge, sp.sway, sp.yaw)
        status = session.status(t)
        wire = decode_guidance_status(encode_guidance_status(mav, status))
        flags.append(bool(status.flags & GuidanceStatusFlags.SATURATED))
        status_flags.append(status_sample(status)["saturated"])
        samples.append(tick_sample(out, t)["saturated"])
        clipped.append(bool(np.any(np.abs(out.step.tau_requested) > lim)))
        assert bool(wire.flags & GuidanceStatusFlags.SATURATED) == flags[-1], "flag lost on wire"
        assert np.all(np.abs(tau) <= lim), f"setpoint beyond the limits at t = {t}: {tau}"
        x = integrate(plant_rhs(scen.truth, dist, tau), t, x, T)
    assert clipped[0] and not clipped[-1], "the scenario must saturate first, then not"
    assert flags == clipped, "status SATURATED differs from 'the law asked beyond a limit'"
    assert status_flags == clipped, "status sample 'saturated' differs"
    assert samples == clipped, "telemetry sample 'saturated' differs"


def _reference_run(tmp_path: Path, reference: dict) -> Timeseries:
    path = scenario_file(
        tmp_path,
        f"{reference['type']}.yaml",
        guidance__reference=reference,
        simulation__duration=200.0,
        simulation__steady_window=[120.0, 200.0],
    )
    return simulate(load_scenario(path))


def _check_tracked(ts: Timeseries, what: str) -> None:
    s = summary(ts, (120.0, 200.0), 50.0)
    settle = s["settling_time_5cm_s"]
    # The initial errors are 1.4-2.3 m; at lambda = 0.058 1/s that is 57-66 s to 5 cm.
    assert settle is not None and settle < 75.0, f"{what}: settling time to 5 cm {settle} s"
    # The paper's disturbance through the same loop: about 6.5 mm RMS, 11 mm max on the ellipse;
    # these references move at similar speeds.
    assert s["steady_max_position_error_m"] < 0.02, f"{what}: steady max position error"
    assert s["steady_rms"]["psi_e_rad"] < 0.006, f"{what}: steady RMS heading error"


def test_circle_from_yaml_is_tracked(tmp_path):
    ts = _reference_run(
        tmp_path, {"type": "circle", "center": [0.0, 0.0], "radius": 3.0, "rate": 0.03}
    )
    t = ts["t"]
    # x_d = 3 cos(0.03 t), y_d = 3 sin(0.03 t), psi_d = 0.03 t + pi/2
    np.testing.assert_allclose(ts["x_d"], 3.0 * np.cos(0.03 * t), atol=1e-9, err_msg="circle x_d")
    np.testing.assert_allclose(ts["y_d"], 3.0 * np.sin(0.03 * t), atol=1e-9, err_msg="circle y_d")
    np.testing.assert_allclose(ts["psi_d"], 0.03 * t + math.pi / 2, atol=1e-9, err_msg="psi_d")
    _check_tracked(ts, "circle")


def test_line_from_yaml_is_tracked(tmp_path):
    ts = _reference_run(
        tmp_path, {"type": "line", "start": [0.0, 0.0], "course": 0.5, "speed": 0.1}
    )
    t = ts["t"]
    np.testing.assert_allclose(ts["x_d"], 0.1 * math.cos(0.5) * t, atol=1e-9, err_msg="line x_d")
    np.testing.assert_allclose(ts["y_d"], 0.1 * math.sin(0.5) * t, atol=1e-9, err_msg="line y_d")
    np.testing.assert_allclose(ts["psi_d"], 0.5, atol=1e-12, err_msg="line psi_d = course")
    _check_tracked(ts, "line")


@pytest.mark.slow  # seconds of closed-loop simulation: not for the fast lane
def test_waypoints_from_yaml_are_tracked(tmp_path):
    points = [[0.0, 0.0], [5.0, 0.0], [5.0, 5.0], [0.0, 5.0]]
    ts = _reference_run(tmp_path, {"type": "waypoints", "points": points, "speed": 0.1})
    # 5 m chords at 0.1 m/s: the path passes each waypoint 50 s after the one before.
    for i, p in enumerate(points):
        k = round(50.0 * i / T)
        got = (ts["x_d"][k], ts["y_d"][k])
        assert got == pytest.approx(p, abs=1e-9), f"waypoint {i} at {50 * i} s: {got}"
        if 50.0 * i > 75.0:  # settled by then (see _check_tracked)
            e = math.hypot(ts["x"][k] - p[0], ts["y"][k] - p[1])
            assert e < 0.02, f"ship {e:.3f} m from waypoint {i} when the path passes it"
    _check_tracked(ts, "waypoints")


def _lumped_model_error(scale: float | None, vessel_alt: bool) -> float:
    """max |Delta| along the paper's reference, Delta = n_nom(nu_d) - n(nu_d) + (M_nom - M)
    nu_d_dot, with nu_d = R(psi_d)^T eta_d_dot: what the observer must absorb besides b."""
    t = np.arange(0.0, 400.0, 0.1)
    ref = ind.paper_reference(t)
    rot_t = ind.tr(ind.rotation(ref.pos[:, 2]))
    nu_d = ind.mv(rot_t, ref.vel)
    nu_d_dot = np.gradient(nu_d, 0.1, axis=0)
    if vessel_alt:
        # cybership2_alt.yaml's changes, typed in (control.md): Y_v, Y_|v|v, Y_r, N_v, N_|v|v,
        # N_r, N_|r|v, N_|v|r. Only the linear and |v| terms matter at these speeds.
        d_alt = ind.damping_matrix(nu_d).copy()
        dv = np.abs(nu_d[:, 1])
        dr = np.abs(nu_d[:, 2])
        d_alt[:, 1, 1] = 0.8612 + 36.2823 * dv + 0.805 * dr
        d_alt[:, 1, 2] = -0.1079 + 0.845 * dv + 3.450 * dr
        d_alt[:, 2, 1] = -0.1052 - 5.0437 * dv - 0.08 * dr
        d_alt[:, 2, 2] = 0.5 - 0.13 * dv + 0.750 * dr
        delta = ind.mv(d_alt - ind.damping_matrix(nu_d), nu_d)
    else:
        assert scale is not None
        delta = (scale - 1.0) * (ind.hydro_force(nu_d) + ind.mv(ind.mass_matrix(), nu_d_dot))
    return float(np.max(np.abs(delta)))


@pytest.mark.slow  # seconds of closed-loop simulation: not for the fast lane
@pytest.mark.parametrize(
    ("nominal", "scale", "alt"),
    [({"scale": 1.3}, 1.3, False), ({"scale": 0.7}, 0.7, False),
     ({"vessel": str(CYBERSHIP2_ALT)}, None, True)],
    ids=["scale-1.3", "scale-0.7", "alt-parameter-set"],
)  # fmt: skip
def test_mismatched_nominal_model_keeps_the_error_bounded(tmp_path, nominal, scale, alt):
    """ISS: the loop sees b + Delta instead of b. The position error's gain from a slow force
    error is 1 / (C2 lambda) = 0.143 m/N, so the steady maximum may grow over the matched
    model's prediction by at most that times max |Delta| (and the settling time stays put)."""
    path = scenario_file(tmp_path, "mismatch.yaml", guidance__nominal_model=nominal)
    ts = simulate(load_scenario(path))
    s = summary(ts, (200.0, 400.0), 50.0)
    matched = ind.predict_paper_figures()
    e = position_error(ts)[(ts["t"] >= 200.0) & (ts["t"] <= 400.0)]
    delta = _lumped_model_error(scale, alt)
    bound = 1.05 * matched.steady_position_error + delta / (120.0 * LAMBDA)
    assert np.max(e) <= bound, (
        f"mismatched model: steady max position error {np.max(e):.4g} m beyond the ISS bound "
        f"{bound:.4g} m (max |Delta| = {delta:.3g} N)"
    )
    settle = s["settling_time_5cm_s"]
    assert settle is not None and abs(settle - matched.settling_time) < 2.0, (
        f"mismatched model: settling time to 5 cm {settle} s, matched {matched.settling_time} s"
    )
