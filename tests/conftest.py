"""Shared fixtures: the repository's vessel and scenario files."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

from plant_sim.scenario import Scenario, load_scenario
from plant_sim.simulate import simulate
from service.config.vessel import load_vessel
from service.core.model import VesselParameters
from service.record.timeseries import Timeseries

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "deploy" / "scenarios" / "paper.yaml"
CYBERSHIP2 = ROOT / "deploy" / "vessels" / "cybership2.yaml"
CYBERSHIP2_ALT = ROOT / "deploy" / "vessels" / "cybership2_alt.yaml"

# Property tests take a fifth of their examples under mutation testing (mutmut sets
# MUTANT_UNDER_TEST and reruns them for every mutant); the test suite runs them in full. No
# deadline: on two busy cores an example's time says nothing.
_EXAMPLES_FACTOR = 0.2 if os.environ.get("MUTANT_UNDER_TEST") else 1.0


def examples(n: int) -> int:
    """``n`` hypothesis examples, or a fifth of them (at least 20) under mutation testing."""
    return max(20, round(n * _EXAMPLES_FACTOR))


settings.register_profile("project", deadline=None, max_examples=examples(100))
settings.load_profile("project")


@pytest.fixture(scope="session")
def vessel() -> VesselParameters:
    return load_vessel(CYBERSHIP2)


@pytest.fixture(scope="session")
def paper() -> Scenario:
    return load_scenario(PAPER)


@pytest.fixture(scope="session")
def paper_run(paper: Scenario) -> Timeseries:
    """The paper's 400 s scenario run in-process, once for the session (tests only read it)."""
    return simulate(paper)
