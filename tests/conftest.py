"""Shared fixtures: the repository's vessel and scenario files; the machine's share under
pytest-xdist."""

from __future__ import annotations

import fcntl
import os
from collections.abc import Iterator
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
FOUR_AZIMUTH = ROOT / "deploy" / "scenarios" / "paper-four-azimuth.yaml"
ZENOH_CONFIGS = ROOT / "deploy" / "zenoh"  # the shipped zenoh configurations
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


@pytest.fixture(autouse=True)
def _machine_share(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[None]:
    """Under pytest-xdist (``-n 2``), a test marked ``exclusive`` runs while no other test
    does: it measures the machine's timing (missed deadlines, lateness), which a CPU-bound test
    on the other worker would take its share of. Every other test holds a shared lock, the
    exclusive ones the exclusive lock, both behind a gate that the exclusive ones hold while
    they wait, so that they are not starved (flock locks between the worker processes)."""
    if "PYTEST_XDIST_WORKER" not in os.environ:
        yield
        return
    shared = tmp_path_factory.getbasetemp().parent  # the run's folder, above each worker's
    exclusive = request.node.get_closest_marker("exclusive") is not None
    with (shared / "machine.gate").open("a") as gate, (shared / "machine.lock").open("a") as lock:
        fcntl.flock(gate, fcntl.LOCK_EX)
        fcntl.flock(lock, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
        fcntl.flock(gate, fcntl.LOCK_UN)
        yield  # the lock goes with the file
