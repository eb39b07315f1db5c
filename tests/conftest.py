"""Shared fixtures: the repository's vessel and scenario files."""

from __future__ import annotations

from pathlib import Path

import pytest

from plant_sim.scenario import Scenario, load_scenario
from service.model import VesselParameters, load_vessel

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "deploy" / "scenarios" / "paper.yaml"
CYBERSHIP2 = ROOT / "deploy" / "vessels" / "cybership2.yaml"
CYBERSHIP2_ALT = ROOT / "deploy" / "vessels" / "cybership2_alt.yaml"


@pytest.fixture(scope="session")
def vessel() -> VesselParameters:
    return load_vessel(CYBERSHIP2)


@pytest.fixture(scope="session")
def paper() -> Scenario:
    return load_scenario(PAPER)
