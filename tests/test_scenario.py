"""Scenario files: the paper's is Section IV; bad ones are rejected in one line."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from plant_sim.scenario import load_scenario
from service.config.fields import ConfigError
from service.config.guidance import load_guidance
from tests.conftest import CYBERSHIP2, PAPER, ROOT


def test_paper_scenario_is_section_iv(paper):
    g = paper.guidance
    assert g.C1 == ((0.05, 0, 0), (0, 0.05, 0), (0, 0, 0.05))
    assert g.C2 == ((120.0, 0, 0), (0, 120.0, 0), (0, 0, 120.0))
    assert g.K0 == ((2.0, 0, 0), (0, 2.0, 0), (0, 0, 2.0))
    assert paper.eta0 == pytest.approx((1.0, 1.0, math.pi / 4))
    assert paper.nu0 == (0.0, 0.0, 0.0) and paper.b_hat0 == (0.0, 0.0, 0.0)
    assert paper.duration == 400.0
    assert all(math.isinf(x) for x in g.limits)
    b = paper.disturbance()
    for t in (0.0, 17.0, 250.5):
        expected = (
            1.3 + 2.0 * math.sin(0.02 * t) + 1.5 * math.sin(0.1 * t),
            -0.9 + 2.0 * math.sin(0.02 * t - math.pi / 6) + 1.5 * math.sin(0.3 * t),
            -math.sin(0.09 * t + math.pi / 3) - 3 * math.sin(0.01 * t) - math.sin(0.01 * t),
        )
        assert b(t) == pytest.approx(expected, abs=1e-12)
    # The default rate keeps at least 2x over the one-sample-delay limit.
    assert g.rate >= 2.0 * g.rate_limits.one_sample_delay
    assert g.rate_warning() is None


def _doc() -> dict:
    doc = yaml.safe_load(PAPER.read_text())
    doc["vessel"] = str(CYBERSHIP2)
    return doc


def _set(doc: dict, dotted: str, value):
    keys = dotted.split(".")
    node = doc
    for k in keys[:-1]:
        node = node[k]
    if value is _DELETE:
        del node[keys[-1]]
    else:
        node[keys[-1]] = value
    return doc


_DELETE = object()

BAD = [
    ("guidance.gains.C2", [120.0, -1.0, 120.0], r"guidance\.gains\.C2: must be positive definite"),
    (
        "guidance.gains.C1",
        [[0.05, 0.01, 0], [0, 0.05, 0], [0, 0, 0.05]],
        r"guidance\.gains\.C1: must be symmetric",
    ),
    (
        "guidance.gains.K0",
        [2.0, 2.0],
        r"guidance\.gains\.K0: expected a diagonal \[a, b, c\] or a 3x3 matrix, got a list of 2",
    ),
    ("guidance.gains.K0", _DELETE, r"guidance\.gains\.K0: missing required field"),
    ("guidance.rate", 15.0, r"guidance\.rate: 15 Hz is unstable .* more than 21\.8 Hz"),
    ("guidance.rate", "fast", r"guidance\.rate: expected a number, got a string"),
    ("guidance.reference.type", "spiral", r"guidance\.reference\.type: expected one of"),
    ("guidance.reference.semi_axes", [4.0, 0.0], r"semi_axes\[1\]: must be positive"),
    ("guidance.colour", "red", r"guidance\.colour: unknown field"),
    ("guidance.actuator_limits", {"surge": 0.0}, r"actuator_limits\.surge: must be positive"),
    ("simulation.duration", _DELETE, r"simulation\.duration: missing required field"),
    ("simulation.duration", -5, r"simulation\.duration: must be positive"),
    ("simulation.initial_state.eta", [1, 1], r"initial_state\.eta: expected 3 numbers"),
    ("simulation.initial_state.eta", [1, 1, float("nan")], r"eta\[2\]: must be finite"),
    ("simulation.disturbance", [{"type": "tsunami"}], r"disturbance\[0\]\.type: expected one"),
    (
        "simulation.disturbance",
        [{"type": "gauss_markov", "time_constant": [1, 1, 0], "sigma": [1, 1, 1]}],
        r"disturbance\[0\]\.time_constant\[2\]: must be positive",
    ),
    ("simulation.steady_window", [300, 200], r"steady_window: end must be after start"),
    ("vessel", "missing.yaml", r"vessel: .*missing\.yaml: file not found"),
    (
        "guidance.nominal_model",
        {"scale": 0.0},
        r"guidance\.nominal_model\.scale: must be positive",
    ),
]


@pytest.mark.parametrize(("field", "value", "match"), BAD, ids=[b[0] for b in BAD])
def test_bad_scenario_is_rejected_naming_the_field(tmp_path, field, value, match):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(_set(_doc(), field, value)))
    with pytest.raises(ConfigError, match=match) as info:
        load_scenario(path)
    assert str(info.value).startswith(str(path))
    assert "\n" not in str(info.value)


def test_not_yaml_and_not_a_mapping(tmp_path):
    p = tmp_path / "x.yaml"
    p.write_text("guidance: [unclosed\n")
    with pytest.raises(ConfigError, match=r"x\.yaml: not valid YAML at line"):
        load_scenario(p)
    p.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="expected a YAML mapping"):
        load_scenario(p)


def test_mismatched_nominal_model(tmp_path):
    doc = _doc()
    doc["guidance"]["nominal_model"] = {
        "vessel": str(ROOT / "deploy/vessels/cybership2_alt.yaml"),
        "scale": 1.1,
    }
    p = tmp_path / "mismatch.yaml"
    p.write_text(yaml.safe_dump(doc))
    s = load_scenario(p)
    assert s.guidance.nominal.N_r == pytest.approx(-0.5 * 1.1)
    assert s.truth.N_r == -1.9


def test_guidance_only_file(tmp_path):
    doc = _doc()
    del doc["simulation"]
    p = tmp_path / "guidance.yaml"
    p.write_text(yaml.safe_dump(doc))
    g = load_guidance(p)
    assert g.rate == 100.0
    with pytest.raises(ConfigError, match="simulation: missing required field"):
        load_scenario(p)


def test_low_margin_rate_warns(tmp_path):
    p = tmp_path / "slow.yaml"
    p.write_text(yaml.safe_dump(_set(_doc(), "guidance.rate", 50.0)))
    warning = load_scenario(p).guidance.rate_warning()
    assert warning is not None and "1.10x" in warning


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "plant_sim", *args],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )


@pytest.mark.slow
def test_cli_rejects_bad_scenario_in_one_line(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(_set(_doc(), "guidance.rate", 10.0)))
    proc = _cli("simulate", "--scenario", str(path), "--out", str(tmp_path / "out"))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "guidance.rate" in lines[0] and "Traceback" not in proc.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (("simulate", "--scenario", "nope.yaml", "--out", "x"), "nope.yaml: file not found"),
        (("simulate", "--out", "x"), "the following arguments are required: --scenario"),
        (("simulat",), "invalid choice"),
    ],
)
@pytest.mark.slow
def test_cli_usage_errors(args, match):
    proc = _cli(*args)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1
    assert match in proc.stderr


def test_paths_are_relative_to_the_scenario_file(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    s = load_scenario(Path(PAPER))
    assert s.truth.m == 23.8
