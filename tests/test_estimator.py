"""The state estimator (service.core.estimator) on a fake clock: convergence, consistency,
late and out-of-order measurements, gaps and the outlier gate."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from plant_sim.integrator import rk4_step
from service.config.vessel import load_vessel
from service.core.estimator import (
    EstimatorSettings,
    Observation,
    StateEstimator,
    hydrodynamic_rows,
)
from service.core.model import coriolis_damping_force, vessel_derivative
from tests.conftest import ROOT

MODEL = load_vessel(ROOT / "deploy" / "vessels" / "cybership2.yaml")
T = 0.01  # [s] the control period
FORCE = (0.5, 0.2, 0.05)  # [N, N, N m] held: the boat turns slowly ahead
NO_B = (0.0, 0.0, 0.0)  # [N, N, N m] the observer's estimate, a known input
POSE = (0, 1, 2)  # x, y, psi
POSE_SIGMA = (0.001, 0.001, math.radians(0.1))  # [m, m, rad] mocap's
X0 = (1.0, 1.0, 0.3, 0.1, 0.0, 0.0)  # the true start


def truth_run(ticks: int, rng: np.random.Generator | None = None, accel: float = 0.0):
    """The true state at each tick under FORCE, with white acceleration noise of density
    ``accel`` (the filter's own process model) if ``rng`` is given."""
    x, out = X0, [X0]
    for _ in range(ticks):
        x = rk4_step(lambda t, s: vessel_derivative(MODEL, s, FORCE), 0.0, x, T)
        if rng is not None:
            kick = rng.normal(0.0, accel * math.sqrt(T), 3)
            x = (*x[:3], x[3] + kick[0], x[4] + kick[1], x[5] + kick[2])
        out.append(x)
    return out


def pose(x, t: float, rng: np.random.Generator, sigma=POSE_SIGMA) -> Observation:
    values = tuple(x[i] + rng.normal(0.0, s) for i, s in zip(POSE, sigma, strict=True))
    return Observation(t, POSE, values, sigma)


def estimator(x0=X0, **settings) -> StateEstimator:
    return StateEstimator(MODEL, T, x0, settings=EstimatorSettings(**settings))


def test_velocities_converge_from_a_wrong_start_with_position_alone():
    rng = np.random.default_rng(1)
    truth = truth_run(1000)
    est = estimator(x0=(*X0[:3], 0.0, 0.05, 0.02), accel_noise=(0.01, 0.01, 0.01))
    for k, x in enumerate(truth):
        est.fuse([pose(x, k * T, rng)])
        est.advance(FORCE, NO_B)
    err = np.array(est.state) - np.array(truth_run(1001)[-1])
    assert np.all(np.abs(err[3:]) < [0.003, 0.003, 0.003]), err  # [m/s, m/s, rad/s]
    assert np.all(np.abs(err[:3]) < [0.002, 0.002, 0.003]), err


def test_its_covariance_is_consistent_over_seeds():
    """NEES of the estimate at the end, over 30 seeds of truth that follows the filter's own
    process model: within the chi-square 95 % band of 6 x 30 degrees of freedom."""
    accel, runs, ticks = 0.02, 30, 200
    nees = []
    for seed in range(runs):
        rng = np.random.default_rng(seed)
        truth = truth_run(ticks, rng, accel)
        est = estimator(accel_noise=(accel, accel, accel), initial_sigma=(0.01,) * 6)
        for k, x in enumerate(truth[:-1]):
            est.fuse([pose(x, k * T, rng)])
            est.advance(FORCE, NO_B)
        e = np.array(est.state) - np.array(truth[-1])
        nees.append(float(e @ np.linalg.solve(est.P, e)))
    low, high = chi2.ppf([0.025, 0.975], 6 * runs) / runs
    assert low <= np.mean(nees) <= high, (np.mean(nees), low, high)


def _run(delays: dict[int, int], ticks: int = 200, order=sorted) -> StateEstimator:
    """Pose measurements taken mid-interval, each fused ``delays.get(k, 1)`` ticks after it
    was taken, in ``order`` within a tick."""
    rng = np.random.default_rng(7)
    truth = truth_run(ticks)
    obs = [pose(x, k * T + 0.004, rng) for k, x in enumerate(truth)]
    due: dict[int, list[Observation]] = {}
    for k, o in enumerate(obs):
        due.setdefault(k + delays.get(k, 1), []).append(o)
    est = estimator(accel_noise=(0.01, 0.01, 0.01))
    for k in range(ticks + 10):
        est.fuse(order(due.get(k, []), key=lambda o: -o.taken_at))
        est.advance(FORCE, NO_B)
    return est


def test_late_and_out_of_order_measurements_go_in_at_their_time():
    on_time = _run({})
    late = _run({k: 5 for k in range(0, 200, 3)})  # a third arrive 50 ms late
    reordered = _run({k: 3 for k in range(1, 200, 2)}, order=sorted)  # overtaken by later ones
    np.testing.assert_allclose(late.state, on_time.state, rtol=0, atol=1e-12)
    np.testing.assert_allclose(reordered.state, on_time.state, rtol=0, atol=1e-12)
    np.testing.assert_allclose(late.P, on_time.P, rtol=0, atol=1e-15)
    assert late.accepted == on_time.accepted == reordered.accepted == 201


def test_a_measurement_older_than_the_history_is_counted_not_used():
    est = estimator(history=8)
    for _ in range(20):
        est.advance(FORCE, NO_B)
    before = est.state
    est.fuse([Observation(0.05, POSE, (5.0, 5.0, 0.0), POSE_SIGMA)])
    assert est.too_old == 1 and est.state == before


def test_it_coasts_through_a_gap_and_trusts_the_first_measurement_after_it():
    rng = np.random.default_rng(3)
    truth = truth_run(600)
    est = estimator(accel_noise=(0.01, 0.01, 0.01))
    for k, x in enumerate(truth[:-1]):
        gap = 200 <= k < 400  # 2 s without a measurement
        est.fuse([] if gap else [pose(x, k * T, rng)])
        if k == 399:
            sigma_in_gap = math.sqrt(est.P[0, 0])
        est.advance(FORCE, NO_B)
    assert sigma_in_gap > 5 * POSE_SIGMA[0]  # the covariance grew through the gap
    assert est.rejected == 0  # the first measurements after it were not taken for outliers
    assert abs(est.state[0] - truth[-1][0]) < 0.003


def test_a_one_metre_jump_is_rejected_counted_and_changes_nothing():
    rng = np.random.default_rng(4)
    truth = truth_run(300)
    est = estimator(accel_noise=(0.01, 0.01, 0.01))
    for k, x in enumerate(truth[:-1]):
        est.fuse([pose(x, k * T, rng)])
        est.advance(FORCE, NO_B)
    before = est.state
    x, t = truth[-1], est.t
    est.fuse([Observation(t, POSE, (x[0] + 1.0, x[1], x[2]), POSE_SIGMA)])
    assert est.rejected == 1
    assert est.state == before


def test_outliers_in_a_row_mean_the_estimate_is_off_and_it_starts_trusting_again():
    """A boat moved by hand (a 1 m jump that stays): the gate gives way after
    `rejections_before_reset` measurements in a row, and the estimate follows."""
    rng = np.random.default_rng(5)
    truth = truth_run(100)
    est = estimator(accel_noise=(0.01, 0.01, 0.01), rejections_before_reset=5)
    for k, x in enumerate(truth[:-1]):
        moved = (x[0] + 1.0, *x[1:]) if k >= 50 else x
        est.fuse([pose(moved, k * T, rng)])
        est.advance(FORCE, NO_B)
    assert est.rejected == 4 and est.restarts == 1
    assert est.state[0] == pytest.approx(truth[-1][0] + 1.0, abs=0.01)


def test_one_stream_accepted_does_not_hide_another_stream_rejected_in_a_row():
    """The streak of outliers that restarts the estimate is per kind of measurement: a gyro
    that passes must not keep resetting a position stream's streak."""
    rng = np.random.default_rng(6)
    truth = truth_run(100)
    est = estimator(accel_noise=(0.01, 0.01, 0.01), rejections_before_reset=5)
    for k, x in enumerate(truth[:-1]):
        moved = (x[0] + 1.0, *x[1:]) if k >= 50 else x
        gyro = Observation(k * T, (5,), (x[5] + rng.normal(0.0, 0.005),), (0.005,))
        est.fuse([pose(moved, k * T, rng), gyro])
        est.advance(FORCE, NO_B)
    assert est.restarts == 1 and est.rejected == 4
    assert est.state[0] == pytest.approx(truth[-1][0] + 1.0, abs=0.01)


def test_its_own_disturbance_estimate_finds_a_force_it_was_not_told_of():
    """With ``disturbance_noise`` the filter carries b itself: a constant force unknown to it
    (the observer's b_hat given as zero) is found from the poses alone, and the velocities
    stay right; taken as a known input, the same wrong b_hat leaves them off."""
    b_true = (1.0, -0.6, 0.15)  # [N, N, N m]
    pushed = (FORCE[0] + b_true[0], FORCE[1] + b_true[1], FORCE[2] + b_true[2])
    x, truth = X0, [X0]
    for _ in range(3000):
        x = rk4_step(lambda t, s: vessel_derivative(MODEL, s, pushed), 0.0, x, T)
        truth.append(x)
    errors = {}
    for own in (True, False):
        rng = np.random.default_rng(4)
        est = estimator(accel_noise=(0.01, 0.01, 0.01),
                        disturbance_noise=(0.05, 0.05, 0.05) if own else None)  # fmt: skip
        late = []  # velocity errors over the last 10 s
        for k, xk in enumerate(truth[:-1]):
            est.fuse([pose(xk, k * T, rng)])
            est.advance(FORCE, NO_B)
            if k >= 2000:
                late.append(np.array(est.state[3:]) - np.array(truth[k + 1][3:]))
        errors[own] = np.sqrt(np.mean(np.square(late), axis=0))
        if own:
            assert est.disturbance is not None
            assert np.allclose(est.disturbance, b_true, atol=0.1), est.disturbance
    assert np.all(errors[True] < 0.003), errors  # RMS [m/s, m/s, rad/s]
    assert np.max(errors[False] / errors[True]) > 3.0, errors


@pytest.mark.parametrize("nu", [(0.1, 0.05, 0.02), (-0.2, 0.03, -0.1), (0.3, -0.1, 0.05)])
def test_the_hand_derived_hydrodynamic_jacobian_is_the_model_s(nu):
    """hydrodynamic_rows against central differences of coriolis_damping_force (eqs. 5, 6)."""
    h = 1e-6
    columns = []
    for e in np.eye(3):
        plus = np.array(coriolis_damping_force(MODEL, *(np.array(nu) + h * e)))
        minus = np.array(coriolis_damping_force(MODEL, *(np.array(nu) - h * e)))
        columns.append((plus - minus) / (2 * h))
    np.testing.assert_allclose(hydrodynamic_rows(MODEL, *nu), np.column_stack(columns),
                               rtol=0, atol=1e-7)  # fmt: skip


def test_a_late_tick_coasts_as_the_ticks_it_missed_would_have():
    """A tick three periods after the one before (two deadlines missed, the force held), with
    the readings of the gap put in late: the estimate of ticking through, to the integration
    error of the longer steps."""
    rng = np.random.default_rng(2)
    truth = truth_run(60)
    readings = [pose(x, k * T, rng) for k, x in enumerate(truth)]
    through, coasting = estimator(), estimator()
    for k in range(40):
        through.fuse([readings[k]])
        through.advance(FORCE, NO_B)
    for k in range(37):
        coasting.fuse([readings[k]])
        coasting.advance(FORCE, NO_B)
    coasting.coast_to(39 * T)  # ticks 37 and 38 missed: their readings come late
    coasting.fuse(readings[37:40])
    coasting.advance(FORCE, NO_B)
    for est in (through, coasting):
        est.fuse([readings[40]])
    np.testing.assert_allclose(coasting.state, through.state, rtol=0, atol=1e-6)
    assert coasting.t == pytest.approx(through.t)


def test_output_tau_passes_a_correction_on_over_its_time_constant():
    """A 10 Hz fix moves the filter's estimate at once; with ``output_tau`` the law's estimate
    follows by exp(-t / tau), the filter's own estimate unchanged; without it the two are one."""
    tau, offset = 0.1, 0.02  # [s], [m] the boat is 2 cm from where the filter thinks
    plain, smooth = estimator(), estimator(output_tau=tau)
    x = X0
    fix = Observation(0.0, POSE, (x[0] + offset, x[1], x[2]), POSE_SIGMA)
    for est in (plain, smooth):
        est.fuse([fix])
    jump = smooth.state[0] - X0[0]
    assert jump > 0.5 * offset  # the filter took most of it
    assert plain.output == plain.state
    assert smooth.state == plain.state and smooth.output[0] == X0[0]  # none passed on yet
    for k in range(1, 21):  # 0.2 s of ticks without fixes: both filters predict alike
        for est in (plain, smooth):
            est.advance(FORCE, NO_B)
            est.fuse([])
        held = np.subtract(smooth.state, smooth.output)
        assert held[0] == pytest.approx(jump * math.exp(-k * T / tau), rel=1e-9)
        assert smooth.state == plain.state and plain.output == plain.state


def test_output_tau_passes_a_restart_on_at_once():
    """Outliers in a row restart the estimate: it was off, and the law gets the new one now."""
    rng = np.random.default_rng(5)
    truth = truth_run(100)
    est = estimator(accel_noise=(0.01, 0.01, 0.01), rejections_before_reset=5, output_tau=0.5)
    for k, x in enumerate(truth[:-1]):
        moved = (x[0] + 1.0, *x[1:]) if k >= 50 else x
        est.fuse([pose(moved, k * T, rng)])
        if est.restarts:
            break
        est.advance(FORCE, NO_B)
    assert est.restarts == 1
    assert est.output == est.state
