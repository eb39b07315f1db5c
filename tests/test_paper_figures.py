"""The paper's figures (Section IV), two-sided, against an independent prediction.

The project's in-process loop (the full nonlinear ship, 100 Hz, zero-order hold) must reproduce
the figures that ``tests/independent.py`` predicts from the paper's closed-loop error dynamics in
continuous time, with the paper's parameters typed in there. The predictor never simulates the
ship: with an exact nominal model eq. 26 cancels C(nu) nu, D(nu) nu and M chi1_dot, and what is
left is linear in the errors. A wrong gain, a wrong or missing term in the law or observer, or a
nominal model that is not the truth breaks that cancellation and moves at least one figure out of
its band; the failing test's id and message name the figure.

How each band is set (none is copied from a run of the code under test):

* The only legitimate difference is sampling. It is first order in the period T: the zero-order
  hold delays the force by T/2 on average. ``test_sampling_offset_is_first_order_in_the_period``
  checks that halving T halves the offset of the steady RMS, so the band can be stated as a
  multiple of that first-order term.
* Steady RMS (200-400 s, per axis and in position): the hold adds +1.0 % at 100 Hz (it only
  adds phase lag, so the error grows). Band -0.5 % .. +2 %: twice the first-order term above,
  a little below. A missing M chi1_dot moves these by +8 to +12 %, a wrong C2 or K0 by 30 %.
* Observer RMS error after 50 s, per axis: eq. 10 holds exactly in continuous time and the
  sampled observer integrates eq. 8 exactly with its bracket held; the hold error is O(w T) on
  sinusoids of w <= 0.3 rad/s, i.e. <= 0.3 % of a phase. Band +-0.5 %. The closed form
  ``w / sqrt(K0^2 + w^2)`` per sinusoid is checked against the predictor too. A wrong K0 moves
  these by 30-50 %, a nominal model scaled by 1.3 by +2.6 % (surge) and +4.9 % (sway).
* Max |tau| per axis: the sway maximum is the first command, an algebraic function of the
  initial state (checked to rounding in ``test_independent_model.py``); the surge and yaw maxima
  sit on the steady-state peaks of -b, where sampling moves tau by a fraction of the observer's
  sub-percent offset times a filter error of 0.1 N, i.e. < 1e-4 relative. Band +-0.1 %.
* Settling time to 5 cm: after the first seconds the position error decays as exp(-lambda t)
  with lambda = C1 + 1/C2 = 0.0583 1/s (the velocity loop makes chi_e = -R^T eta_e / C2
  quasi-statically); a relative change d in the error's amplitude moves the 5 cm crossing by
  d / lambda, 0.17 s per per cent. Band +-0.25 s (1.5 % of amplitude). C1 = 0.07 settles 17 s
  early, C2 = 90 3 s early, K0 = 1.5 or 4 0.5-0.7 s late or early.
* Position error at 50 s (still in the exponential transient, about 7.4 cm): sampling changes
  the transient by far less than the steady offset above; band +-0.5 %. A missing M chi1_dot
  moves it by -2 %, a wrong K0 by +-1.2 %.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from plant_sim.scenario import Scenario
from plant_sim.simulate import simulate
from service.record.timeseries import Timeseries, summary, tracking_errors
from tests import independent as ind

Band = tuple[float, float]  # relative (lo, hi) around the prediction, or absolute for seconds


@pytest.fixture(scope="module")
def predicted() -> ind.Figures:
    return ind.predict_paper_figures()


def project_figures(ts: Timeseries) -> dict[str, float]:
    """The project's figures, through its own summary (what the README and summary.json say)."""
    s = summary(ts, (200.0, 400.0), 50.0)
    ex, ey, _ = tracking_errors(ts)
    k50 = int(np.argmin(np.abs(ts["t"] - 50.0)))
    settle = s["settling_time_5cm_s"]
    return {
        "settling_time_5cm_s": math.inf if settle is None else settle,
        "steady_rms_x_e_m": s["steady_rms"]["x_e_m"],
        "steady_rms_y_e_m": s["steady_rms"]["y_e_m"],
        "steady_rms_psi_e_rad": s["steady_rms"]["psi_e_rad"],
        "steady_rms_position_m": s["steady_rms"]["position_m"],
        "max_abs_tau_surge_N": s["max_abs_tau"]["surge"],
        "max_abs_tau_sway_N": s["max_abs_tau"]["sway"],
        "max_abs_tau_yaw_Nm": s["max_abs_tau"]["yaw"],
        "observer_rms_error_surge_N": s["observer_rms_error"]["surge"],
        "observer_rms_error_sway_N": s["observer_rms_error"]["sway"],
        "observer_rms_error_yaw_Nm": s["observer_rms_error"]["yaw"],
        "position_error_at_50s_m": float(np.hypot(ex, ey)[k50]),
    }


def predicted_figures(f: ind.Figures) -> dict[str, float]:
    return {
        "settling_time_5cm_s": f.settling_time,
        "steady_rms_x_e_m": f.rms_x,
        "steady_rms_y_e_m": f.rms_y,
        "steady_rms_psi_e_rad": f.rms_psi,
        "steady_rms_position_m": f.rms_position,
        "max_abs_tau_surge_N": f.max_tau[0],
        "max_abs_tau_sway_N": f.max_tau[1],
        "max_abs_tau_yaw_Nm": f.max_tau[2],
        "observer_rms_error_surge_N": f.observer_rms[0],
        "observer_rms_error_sway_N": f.observer_rms[1],
        "observer_rms_error_yaw_Nm": f.observer_rms[2],
        "position_error_at_50s_m": f.error_at_50,
    }


# The bands of the module notes: (kind, lo, hi); "abs" in the figure's unit, "rel" as a fraction.
STEADY: tuple[str, float, float] = ("rel", -0.005, 0.02)
OBSERVER: tuple[str, float, float] = ("rel", -0.005, 0.005)
FORCE: tuple[str, float, float] = ("rel", -0.001, 0.001)
BANDS: dict[str, tuple[str, float, float]] = {
    "settling_time_5cm_s": ("abs", -0.25, 0.25),
    "steady_rms_x_e_m": STEADY,
    "steady_rms_y_e_m": STEADY,
    "steady_rms_psi_e_rad": STEADY,
    "steady_rms_position_m": STEADY,
    "max_abs_tau_surge_N": FORCE,
    "max_abs_tau_sway_N": FORCE,
    "max_abs_tau_yaw_Nm": FORCE,
    "observer_rms_error_surge_N": OBSERVER,
    "observer_rms_error_sway_N": OBSERVER,
    "observer_rms_error_yaw_Nm": OBSERVER,
    "position_error_at_50s_m": ("rel", -0.005, 0.005),
}


def band_of(name: str, expected: float) -> tuple[float, float]:
    kind, lo, hi = BANDS[name]
    if kind == "abs":
        return expected + lo, expected + hi
    return expected * (1.0 + lo), expected * (1.0 + hi)


def check_figure(name: str, value: float, expected: float) -> None:
    a, b = band_of(name, expected)
    assert a <= value <= b, (
        f"{name} moved: {value:.6g} not in [{a:.6g}, {b:.6g}] "
        f"(independent prediction {expected:.6g})"
    )


@pytest.mark.parametrize("name", list(BANDS))
def test_paper_figure(name: str, paper_run: Timeseries, predicted: ind.Figures) -> None:
    value = project_figures(paper_run)[name]
    check_figure(name, value, predicted_figures(predicted)[name])


def test_readme_claims(paper_run: Timeseries) -> None:
    """The README's sentence about the paper's scenario, as numbers."""
    s = summary(paper_run, (200.0, 400.0), 50.0)
    for axis, value in s["max_abs_tau"].items():
        assert value < 7.0, f"max |tau_{axis}| moved: {value:.3f} not below the README's 7 N"
    settle = s["settling_time_5cm_s"]
    assert settle is not None and 58.0 <= settle <= 60.0, (
        f"settling time to 5 cm moved: {settle} s, the README says about 59 s"
    )
    rms = s["steady_rms"]["position_m"]
    assert 0.0060 <= rms <= 0.0070, f"steady RMS position error moved: {rms} m, README ~6.5 mm"


def test_predictor_agrees_with_closed_forms(predicted: ind.Figures) -> None:
    """The predictor itself, against two closed forms of the paper's theory.

    * Observer: b - b_hat -> sum of A w / sqrt(K0^2 + w^2) sin(w t + phase + pi/2 - atan(w/K0));
      after 50 s the transient exp(-2 t) is gone, so the RMS errors agree to 1e-4.
    * Settling: the error decays at lambda = C1 + 1/C2 once chi_e is quasi-static; the predicted
      time to 5 cm lies between the decay of the initial 1.41 m at C1 + 1/C2 alone (57.3 s)
      and at C1 alone (66.8 s) - the initial velocity mismatch and b(0) add a short kick.
    """
    t = np.arange(round(400.0 / 0.01) + 1) * 0.01
    err = ind.observer_filter_error(t, 2.0)[t >= 50.0]
    closed = np.sqrt(np.mean(err * err, axis=0))
    np.testing.assert_allclose(predicted.observer_rms, closed, rtol=1e-4, err_msg="observer RMS")
    e0 = math.hypot(1.0, 1.0)
    lam = 0.05 + 1.0 / 120.0
    fastest, slowest = math.log(e0 / 0.05) / lam, math.log(e0 / 0.05) / 0.05
    assert fastest <= predicted.settling_time <= slowest, (
        f"predicted settling time {predicted.settling_time} s not in [{fastest}, {slowest}]"
    )


@pytest.mark.slow  # seconds of closed-loop simulation: not for the fast lane
def test_sampling_offset_is_first_order_in_the_period(
    paper: Scenario, paper_run: Timeseries, predicted: ind.Figures
) -> None:
    """The steady-RMS offset from the continuous-time prediction halves when T halves (O(T)),
    which is what the bands above rely on; at 100 Hz it is an increase of 0.5-1.5 %."""
    g = dataclasses.replace(paper.guidance, rate=200.0)
    fast = simulate(dataclasses.replace(paper, guidance=g))
    p = predicted.rms_position
    off_100 = project_figures(paper_run)["steady_rms_position_m"] / p - 1.0
    off_200 = project_figures(fast)["steady_rms_position_m"] / p - 1.0
    assert 0.005 <= off_100 <= 0.015, f"steady RMS sampling offset at 100 Hz moved: {off_100:.4f}"
    assert 0.4 <= off_200 / off_100 <= 0.6, (
        f"steady RMS sampling offset is not first order: {off_100:.4f} at 100 Hz, "
        f"{off_200:.4f} at 200 Hz"
    )
