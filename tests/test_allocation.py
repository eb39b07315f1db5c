"""Constrained allocation (`service.core.allocation`) and the actuator models it allocates to
(`service.core.actuators`): against a brute-force reference, within bounds, rates and sectors,
and honest about what it cannot give."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize

from plant_sim.batch import batch_run
from plant_sim.closed_loop import run_scenario, tick_count
from plant_sim.scenario import load_scenario
from plant_sim.simulate import TimeseriesRecorder, simulate
from service.config.actuators import load_actuator_set
from service.config.fields import ConfigError
from service.config.guidance import load_guidance
from service.core.actuation import AllocatedActuation, PassthroughActuation
from service.core.actuators import (
    Actuator,
    ActuatorCommand,
    ActuatorKind,
    ActuatorSet,
    speed_for_thrust,
    thrust_for_speed,
)
from service.core.allocation import AllocationSettings, Allocator
from service.core.errors import ParameterError
from service.record.timeseries import Timeseries, summary
from service.vehicles.ardupilot import ArduPilotRoverCodec
from service.vehicles.sitl import SitlVehicleCodec
from tests.conftest import FOUR_AZIMUTH, ROOT
from tests.sitl_helpers import scenario_file

K = ActuatorKind
DEG = math.pi / 180.0
T = 0.01  # [s] the control period

FIXED = ActuatorSet("three fixed", (
    Actuator("port", K.PROPELLER, -0.5, -0.1, 2.0, 1.0),
    Actuator("stbd", K.PROPELLER, -0.5, 0.1, 2.0, 1.0),
    Actuator("bow", K.TUNNEL, 0.5, 0.0, 1.0, 1.0, angle=90 * DEG),
))  # fmt: skip
RUDDERS = ActuatorSet("mains with rudders and a bow tunnel", (
    Actuator("port", K.PROPELLER_RUDDER, -0.5, -0.1, 2.0, 1.0, thrust_rate=20.0,
             angle_limit=35 * DEG, angle_rate=300 * DEG, lift_slope=1.0),
    Actuator("stbd", K.PROPELLER_RUDDER, -0.5, 0.1, 2.0, 1.0, thrust_rate=20.0,
             angle_limit=35 * DEG, angle_rate=300 * DEG, lift_slope=1.0),
    Actuator("bow", K.TUNNEL, 0.5, 0.0, 1.0, 1.0, thrust_rate=20.0, angle=90 * DEG,
             speed_half=0.3),
))  # fmt: skip
# Four azimuths; each must not push so that its wash runs along the hull into another: the
# forward pair not ahead (its wash aft), the aft pair not astern (its wash forward).
AZIMUTHS = ActuatorSet("four azimuths", tuple(
    Actuator(f"az{i}", K.AZIMUTH, x, y, 3.0, 0.0, thrust_rate=30.0, angle=rest * DEG,
             angle_rate=60 * DEG, forbidden=(((f - 20) * DEG, (f + 20) * DEG),))
    for i, (x, y, rest, f) in enumerate(
        ((0.5, 0.12, 90.0, 0.0), (0.5, -0.12, -90.0, 0.0), (-0.5, 0.12, 0.0, 180.0),
         (-0.5, -0.12, 0.0, 180.0))
    )
))  # fmt: skip


def _settle(alloc: Allocator, tau, ticks: int = 300):
    """The allocation after ``ticks`` ticks of the same request (the rates let it arrive)."""
    out = alloc.allocate(tau)
    for _ in range(ticks - 1):
        out = alloc.allocate(tau)
    return out


def test_three_fixed_thrusters_match_a_brute_force_minimiser():
    """Same cost, same bounds (no rates): the QP and scipy's L-BFGS-B agree on the optimum."""
    s = AllocationSettings()
    for tau in ((1.0, 0.3, 0.1), (3.5, 0.0, 0.0), (-0.5, -0.8, 0.2), (1.0, 2.0, 1.0)):
        got = Allocator(FIXED, T, s).allocate(tau)
        B = np.array([[1.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.1, -0.1, 0.5]])

        def cost(v: np.ndarray, tau=tau, B=B) -> float:
            e = np.asarray(tau) - B @ v
            return float(e @ e + s.effort_weight * v @ v)

        ref = minimize(cost, np.zeros(3), bounds=[(-1.0, 2.0), (-1.0, 2.0), (-1.0, 1.0)],
                       method="L-BFGS-B", options={"ftol": 1e-15, "gtol": 1e-12})  # fmt: skip
        thrusts = np.array([c.thrust for c in got.commands])
        np.testing.assert_allclose(thrusts, ref.x, atol=1e-4, err_msg=str(tau))
        np.testing.assert_allclose(got.achieved, B @ thrusts, atol=1e-12)


def test_an_out_of_reach_request_is_given_up_on_its_axis_and_said():
    """3.5 N of surge from two 2 N mains: 4 N is all; 6 N asked gives up 2 N of surge, not
    sway or yaw."""
    got = Allocator(FIXED, T).allocate((6.0, 0.0, 0.0))
    assert got.achieved[0] == pytest.approx(4.0, abs=0.01)
    assert got.shortfall[0] == pytest.approx(2.0, abs=0.01)
    assert got.shortfall[1] == got.shortfall[2] == 0.0
    assert Allocator(FIXED, T).allocate((1.0, 0.2, 0.05)).shortfall == (0.0, 0.0, 0.0)


def test_a_tunnel_thruster_loses_its_thrust_with_speed():
    act = RUDDERS.actuators[2]
    assert act.effectiveness(0.0) == 1.0 and act.effectiveness(0.3) == pytest.approx(0.5)
    slow = _settle(Allocator(RUDDERS, T), (0.0, 0.9, 0.45))
    fast = Allocator(RUDDERS, T)
    out = fast.allocate((0.0, 0.9, 0.45), surge_speed=0.6)
    for _ in range(300):
        out = fast.allocate((0.0, 0.9, 0.45), surge_speed=0.6)
    assert slow.shortfall == (0.0, 0.0, 0.0)
    # At 0.6 m/s the tunnel gives 1/5 of its thrust: the rudders (no lift without thrust
    # ahead) must make the sway; what the set makes is what its commands make at that speed.
    assert out.achieved == pytest.approx(RUDDERS.force(out.commands, 0.6), abs=1e-12)


def test_rudders_give_lift_only_with_thrust_ahead():
    port = RUDDERS.actuators[0]
    assert port.force(1.0, 10 * DEG) == pytest.approx((1.0, 10 * DEG))
    assert port.force(-1.0, 30 * DEG) == (-1.0, 0.0)  # astern: no slipstream over it


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-8, 8), st.floats(-8, 8), st.floats(-4, 4)), min_size=5,
                max_size=40))  # fmt: skip
def test_every_command_is_within_its_bounds_and_rates(requests):
    for actuators in (RUDDERS, AZIMUTHS):
        alloc = Allocator(actuators, T)
        last = actuators.at_rest()
        for tau in requests:
            out = alloc.allocate(tau)
            for act, c, p in zip(actuators.actuators, out.commands, last, strict=True):
                assert -act.max_astern - 1e-9 <= c.thrust <= act.max_forward + 1e-9
                assert abs(c.thrust - p.thrust) <= act.thrust_rate * T + 1e-9
                if act.kind is not K.PROPELLER and act.kind is not K.TUNNEL:
                    turn = math.remainder(c.angle - p.angle, 2 * math.pi)
                    assert abs(turn) <= act.angle_rate * T + 1e-9
                if act.kind is K.PROPELLER_RUDDER:
                    assert abs(c.angle) <= act.angle_limit + 1e-12
                if act.kind is K.AZIMUTH:
                    assert not act.in_forbidden(c.angle), (act.name, c.angle)
            # The achieved force is what the commands make, and within the set's reach.
            assert out.achieved == pytest.approx(actuators.force(out.commands), abs=1e-9)
            last = out.commands


def test_four_azimuths_turn_to_a_sideways_request_around_their_forbidden_sectors():
    alloc = Allocator(AZIMUTHS, T)
    out = _settle(alloc, (0.0, 4.0, 0.0), ticks=400)
    assert out.shortfall == (0.0, 0.0, 0.0) and out.achieved[1] == pytest.approx(4.0, abs=0.01)
    for act, c in zip(AZIMUTHS.actuators, out.commands, strict=True):
        assert not act.in_forbidden(c.angle)


def test_the_propeller_law_maps_thrust_to_speed_and_back():
    act = FIXED.actuators[0]
    for thrust in (-1.0, -0.25, 0.0, 0.5, 2.0):
        assert thrust_for_speed(act, speed_for_thrust(act, thrust)) == pytest.approx(thrust)
    assert speed_for_thrust(act, 2.0) == 1.0 and speed_for_thrust(act, -1.0) == -1.0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"max_forward": 0.0}, "bow.max_forward: must be a thrust > 0 N, got 0.0"),
        ({"max_astern": -1.0}, "bow.max_astern: must be a thrust >= 0 N, got -1.0"),
        ({"thrust_rate": 0.0}, "bow.thrust_rate: must be > 0, got 0.0"),
    ],
)
def test_a_bad_actuator_names_its_field(kwargs, message):
    args = {"max_forward": 1.0, "max_astern": 1.0, **kwargs}
    with pytest.raises(ParameterError, match=message.replace(".", r"\.")):
        Actuator("bow", K.TUNNEL, 0.5, 0.0, angle=90 * DEG, **args)
    with pytest.raises(ParameterError, match="the set is empty"):
        ActuatorSet("none", ())


def test_commands_are_named_and_the_set_sums_their_forces():
    c = ActuatorCommand(1.5, 0.2)
    assert (c.thrust, c.angle) == (1.5, 0.2)
    X, Y, N = FIXED.force([ActuatorCommand(1.0), ActuatorCommand(1.0), ActuatorCommand(0.5)])
    assert pytest.approx((2.0, 0.5)) == (X, Y) and pytest.approx(0.25) == N


ACTUATOR_FILES = ROOT / "deploy" / "actuators"


def test_the_shipped_sets_load_and_are_what_their_files_say():
    built = load_actuator_set(ACTUATOR_FILES / "cybership2-as-built.yaml")
    assert [a.kind for a in built.actuators] == [K.PROPELLER_RUDDER, K.PROPELLER_RUDDER, K.TUNNEL]
    assert built.actuators[0].angle_limit == pytest.approx(35 * DEG)
    dp = load_actuator_set(ACTUATOR_FILES / "four-azimuth-dp.yaml")
    assert [a.kind for a in dp.actuators] == [K.AZIMUTH] * 4
    assert dp.actuators[2].in_forbidden(math.pi) and not dp.actuators[2].in_forbidden(0.0)


def _variant(tmp_path, change) -> Path:
    doc = yaml.safe_load((ACTUATOR_FILES / "cybership2-as-built.yaml").read_text())
    change(doc)
    path = tmp_path / "actuators.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d["actuators"][2].update(x=0.7),
         "actuators[2]: at (0.7, 0) m: outside the hull (1.255 m x 0.29 m, centred on the origin)"),
        (lambda d: d["actuators"][1].update(max_forward=0),
         "actuators[1].max_forward: must be positive, got 0"),
        (lambda d: d.update(actuators=[]), "actuators: expected a non-empty list of actuators"),
        (lambda d: d["actuators"][0].update(type="jet"), "actuators[0].type: "),
        (lambda d: d["actuators"][0].pop("lift_slope"),
         "actuators[0].lift_slope: missing required field"),
        (lambda d: d["actuators"][2].update(name="port_main"),
         "actuators: two actuators are named 'port_main'"),
    ],
)  # fmt: skip
def test_a_bad_actuator_file_is_one_line_naming_the_field(tmp_path, change, message):
    path = _variant(tmp_path, change)
    with pytest.raises(ConfigError) as info:
        load_actuator_set(path)
    text = str(info.value)
    assert message in text and "\n" not in text and str(path) in text, text


def test_the_observer_integrates_the_force_the_actuators_make_not_the_one_asked():
    """Eq. 8 is fed what ``apply`` says the vehicle makes: with a vehicle that makes half the
    force, the observer's next state is the one for half the force."""
    sc = load_scenario(FOUR_AZIMUTH)
    ctrl = sc.guidance.controller()
    beta, eta, nu = (0.1, -0.2, 0.05), (0.3, -0.1, 0.2), (0.05, 0.02, 0.01)
    ref = sc.guidance.reference(0.0)
    out = ctrl.step(beta, eta, nu, ref, lambda tau: (tau[0] / 2, tau[1] / 2, tau[2] / 2))
    law = ctrl.step(beta, eta, nu, ref)
    half = tuple(v / 2 for v in law.tau)
    assert out.tau == pytest.approx(half)
    assert out.beta == pytest.approx(ctrl.observer.propagate(beta, nu, half), abs=1e-15)
    assert out.beta != pytest.approx(law.beta, abs=1e-6)  # the requested force's would differ


def test_the_paper_s_forces_never_turn_an_azimuth_into_a_forbidden_sector():
    """30 s of the paper's force, tick by tick, through the four-azimuth layout (the boundary
    of a sector once rounded into it)."""
    sc = load_scenario(FOUR_AZIMUTH)
    ideal = dataclasses.replace(sc, guidance=dataclasses.replace(sc.guidance, actuators=None))
    ts = simulate(dataclasses.replace(ideal, duration=30.0))
    assert sc.guidance.actuators is not None
    alloc = Allocator(sc.guidance.actuators, T)
    for tau in zip(ts["tau_surge"], ts["tau_sway"], ts["tau_yaw"], strict=True):
        out = alloc.allocate(tau)
        for act, c in zip(sc.guidance.actuators.actuators, out.commands, strict=True):
            assert not act.in_forbidden(c.angle), (act.name, c.angle)


@pytest.mark.slow  # two 150 s runs in process
def test_the_four_azimuth_scenario_tracks_as_its_ideal_actuator_twin():
    """paper-four-azimuth.yaml: within 1.5x of the same scenario with ideal actuators (steady
    RMS, observer error), no allocation failure in the steady window."""
    sc = dataclasses.replace(load_scenario(FOUR_AZIMUTH), duration=150.0,
                             steady_window=(100.0, 150.0), observer_after=50.0)  # fmt: skip
    ideal = dataclasses.replace(sc, guidance=dataclasses.replace(sc.guidance, actuators=None))
    short: list[float] = []

    def recorder(tick):
        if tick.allocated is not None and any(tick.allocated.shortfall):
            short.append(tick.t)

    rec = TimeseriesRecorder(tick_count(sc.duration, sc.guidance.period))
    run_scenario(sc, lambda tick: (rec(tick), recorder(tick)))
    got = summary(rec.timeseries(), sc.steady_window, sc.observer_after)
    ref = summary(simulate(ideal), sc.steady_window, sc.observer_after)
    assert got["steady_rms"]["position_m"] <= 1.5 * ref["steady_rms"]["position_m"], got
    for axis, err in got["observer_rms_error"].items():
        assert err <= 1.5 * ref["observer_rms_error"][axis], axis
    assert short and max(short) < sc.steady_window[0]  # short in the transient only


def test_profiles_and_runs_that_cannot_allocate_say_so():
    sc = load_scenario(FOUR_AZIMUTH)
    with pytest.raises(ConfigError, match=r"guidance\.actuators: batch runs do not allocate yet"):
        batch_run(sc, [1])
    config = load_guidance(FOUR_AZIMUTH)
    assert isinstance(SitlVehicleCodec.actuation(config), AllocatedActuation)
    # Through ArduPilot: RC passthrough, eight channels for four azimuths; not for more
    assert isinstance(ArduPilotRoverCodec.actuation(config), PassthroughActuation)
    five = ActuatorSet("five", (*AZIMUTHS.actuators, dataclasses.replace(AZIMUTHS.actuators[0],
                                                                         name="az4")))  # fmt: skip
    with pytest.raises(ValueError, match=r"'five' needs 10 RC channels"):
        ArduPilotRoverCodec.actuation(dataclasses.replace(config, actuators=five))


@pytest.mark.slow  # a lockstep SITL: two processes
def test_through_the_lockstep_sitl_the_service_allocates_as_the_in_process_run(tmp_path):
    """The service allocates and sends the force the commands make; our vehicle applies it:
    the run is the in-process one (to the wire's float32)."""
    scen = scenario_file(tmp_path, "az.yaml", FOUR_AZIMUTH, simulation__duration=20.0,
                         simulation__steady_window=[10.0, 20.0])  # fmt: skip
    proc = subprocess.run(
        [sys.executable, "-m", "plant_sim", "sitl", "--scenario", str(scen), "--out",
         str(tmp_path / "sitl"), "--no-telemetry", "--no-figures"],
        capture_output=True, text=True, timeout=120, cwd=ROOT,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    sitl = Timeseries.read_csv(tmp_path / "sitl" / "timeseries.csv")
    twin = simulate(load_scenario(scen))
    assert len(sitl) == len(twin) == 2001
    assert np.max(np.abs(sitl["x"] - twin["x"])) < 1e-6
    for col in ("tau_surge", "tau_sway", "tau_yaw"):  # the achieved force, not the law's
        np.testing.assert_allclose(sitl[col], twin[col], atol=1e-5)
    assert np.max(np.abs(twin["tau_sway"])) <= 4 * 3.0  # within the four thrusters' reach


def test_a_lost_actuator_gets_nothing_from_the_next_tick_and_what_cannot_be_given_is_said():
    dp = load_actuator_set(ACTUATOR_FILES / "four-azimuth-dp.yaml")
    alloc = Allocator(dp, T)
    before = _settle(alloc, (1.0, 0.5, 0.2))
    assert before.commands[3].thrust > 0.1  # aft_port works
    alloc.lose("aft_port")
    assert alloc.not_alone() == []  # three azimuths still give every axis
    after = alloc.allocate((1.0, 0.5, 0.2))
    assert after.commands[3].thrust == 0.0  # at once, the next tick
    after = _settle(alloc, (1.0, 0.5, 0.2))
    assert after.shortfall == (0.0, 0.0, 0.0) and after.commands[3].thrust == 0.0
    alloc.restore("aft_port")
    assert _settle(alloc, (1.0, 0.5, 0.2)).commands[3].thrust > 0.1
    built = Allocator(load_actuator_set(ACTUATOR_FILES / "cybership2-as-built.yaml"), T)
    # Whole: surge -2..4 N (the mains astern and ahead), sway and yaw from the tunnel and the
    # rudders' lift (which needs thrust ahead, which a main astern cancels)
    caps = built.capacity()
    assert caps[0] == pytest.approx((-2.0, 4.0)) and caps[1] == pytest.approx(
        (-1.44, 1.44), abs=0.01
    )
    assert caps[2] == pytest.approx((-0.65, 0.65), abs=0.01)
    # Without the bow tunnel the rudders give sway and yaw together only: little of each alone
    assert built.capacity({"bow_tunnel"})[1] == pytest.approx((-0.29, 0.29), abs=0.01)
    # Without a main, the other's lift needs its thrust ahead, which nothing cancels now: sway
    # and yaw only with surge, not alone; together they are still given
    built.lose("port_main")
    assert built.not_alone() == ["sway", "yaw"]
    assert _settle(built, (1.0, 0.5, 0.2)).achieved == pytest.approx((1.0, 0.5, 0.2), abs=0.01)
    # The bow tunnel alone pushes along one line: no axis can be given alone.
    assert built.not_alone({"port_main", "stbd_main"}) == ["surge", "sway", "yaw"]
    with pytest.raises(KeyError, match="no_such"):
        built.lose("no_such")
