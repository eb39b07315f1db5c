"""The linearised loop on a delayed link, with and without prediction, against the simulation
(issue 11)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from plant_sim.delayed import Link, run_delayed
from plant_sim.scenario import Scenario, load_scenario
from service.core.sample_rate import (
    SampledLoop,
    delay_limits,
    delayed_spectral_radius,
    spectral_radius,
)
from service.record.timeseries import tracking_errors
from tests.conftest import PAPER

RATE = 100.0  # [Hz]
PERIOD = 1.0 / RATE  # [s]


def _radius(paper: Scenario, age: float, prediction: bool, scale: float = 1.0) -> float:
    g = paper.guidance
    nominal = paper.truth if scale == 1.0 else paper.truth.scaled(scale)
    loop = SampledLoop(paper.truth, nominal, g.C1, g.C2, g.K0, RATE)
    return delayed_spectral_radius(loop, age, prediction=prediction)


def test_without_prediction_it_is_the_one_sample_delay_analysis(paper):
    """Whole periods without prediction: the same loop as spectral_radius(delay=d)."""
    g = paper.guidance
    for d in range(5):
        expected = spectral_radius(g.nominal, g.C1, g.C2, g.K0, RATE, d)
        assert _radius(paper, d * PERIOD, False) == pytest.approx(expected, abs=1e-9)


def test_the_limits_of_the_paper_gains(paper):
    """Without prediction the loop at 100 Hz goes unstable between 2 and 3 periods of state age
    (issue 11: radius 1.0069 at 3); fractional ages bracket the limit continuously. With
    prediction it stays stable over the whole 0.5 s horizon, with the nominal model right or
    20 % off either way, with the undelayed loop's radius: its slowest pole, the position loop
    at C1 + 1/C2 (the -R^T eta_e term of eq. 26 over the velocity loop's C2),
    exp(-(0.05 + 1/120) T) = 0.99942. Past the clip the uncompensated rest acts like the
    undelayed loop's delay."""
    assert _radius(paper, 0.02, False) < 1.0 < _radius(paper, 0.03, False)
    assert _radius(paper, 0.03, False) == pytest.approx(1.0069, abs=1e-4)
    assert _radius(paper, 0.024, False) < _radius(paper, 0.026, False)
    for scale in (1.0, 0.8, 1.2):
        for age in (0.05, 0.1):
            r = _radius(paper, age, True, scale)
            assert r == pytest.approx(math.exp(-(0.05 + 1.0 / 120.0) * PERIOD), abs=2e-6)


@pytest.mark.slow
def test_long_horizons(paper):
    """The same up to the 0.5 s clip (matrices of 160 rows: slow on a loaded machine)."""
    for scale in (1.0, 0.8, 1.2):
        for age in (0.2, 0.5):
            r = _radius(paper, age, True, scale)
            assert r == pytest.approx(math.exp(-(0.05 + 1.0 / 120.0) * PERIOD), abs=2e-6)
    assert _radius(paper, 0.52, True) < 1.0 < _radius(paper, 0.55, True)
    assert _radius(paper, 0.52, True, 0.8) > 1.0  # a short model's clipped rest is worse


@pytest.mark.slow
def test_delay_limits(paper):
    g = paper.guidance
    lim = delay_limits(SampledLoop(paper.truth, g.nominal, g.C1, g.C2, g.K0, RATE), 0.5)
    assert 0.02 < lim.without_prediction < 0.03
    assert 0.52 < lim.with_prediction < 0.55
    assert "with prediction" in paper.delay_report()


def _cell(tmp_path: Path, scale: float = 1.0) -> Scenario:
    sys.path.insert(0, str(PAPER.parents[2] / "bench"))
    from study_faults import cell_scenario

    return load_scenario(cell_scenario(tmp_path, 35.0, 10.0, True, scale))


def _worst_late(s: Scenario, link: Link, prediction: bool) -> tuple[float, float]:
    """Worst position error over 2-6 s and over 25-35 s [m]."""
    ts = run_delayed(s, link, prediction=prediction).timeseries
    ex, ey, _ = tracking_errors(ts)
    pos, t = np.hypot(ex, ey), ts["t"]
    return float(pos[(t >= 2) & (t < 6)].max()), float(pos[t >= 25].max())


@pytest.mark.slow
def test_the_simulation_shows_the_analysis_boundary(tmp_path):
    """Where the analysis says stable the delayed in-process run does not grow (worst error
    over 25-35 s within 1.2x of that over 2-6 s, the start's transient included); where it says
    unstable it grows, at least 3x, until the nonlinear damping bounds it (radius 1.007 at
    15 ms: a cycle of about 5 cm; 1.05 at 275 ms with prediction: tens of metres)."""
    cases = [  # (one-way delay [s], prediction, nominal scale, stable by the analysis)
        (0.010, False, 1.0, True), (0.015, False, 1.0, False),
        (0.260, True, 1.0, True), (0.275, True, 1.0, False),
        (0.250, True, 0.8, True), (0.260, True, 0.8, False), (0.260, True, 1.2, True),
    ]  # fmt: skip
    for delay, prediction, scale, stable in cases:
        s = _cell(tmp_path, scale)
        assert (_radius(s, 2 * delay, prediction, scale) < 1.0) == stable
        early, late = _worst_late(s, Link.symmetric(delay), prediction)
        if stable:
            assert late <= 1.2 * early, (delay, prediction, scale, early, late)
        else:
            assert late > 3.0 * early, (delay, prediction, scale, early, late)
