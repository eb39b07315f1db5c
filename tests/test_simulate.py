"""The paper's closed loop in one process: accuracy, convergence, heading wrap, outputs."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from plant_sim.__main__ import main as plant_main
from plant_sim.closed_loop import plant_rhs, run_closed_loop
from plant_sim.integrator import integrate
from plant_sim.simulate import simulate
from service.record.timeseries import COLUMNS, Timeseries, summary, tracking_errors
from tests.conftest import PAPER, ROOT
from tests.sitl_helpers import scenario_file


def test_paper_converges_and_tracks_at_millimetres(paper_run):
    s = summary(paper_run, (200.0, 400.0), 50.0)
    assert s["settling_time_5cm_s"] is not None and s["settling_time_5cm_s"] < 65.0
    assert s["steady_rms"]["position_m"] < 0.01
    assert s["steady_max_position_error_m"] < 0.02
    assert s["steady_rms"]["psi_e_rad"] < 0.01
    # The observer converges: small RMS estimate error after 50 s on every axis.
    for axis in ("surge", "sway", "yaw"):
        assert s["observer_rms_error"][axis] < 0.3
    # The first command is large (several newtons in sway), then tau is close to -b.
    assert abs(paper_run["tau_sway"][0]) > 3.0
    late = paper_run["t"] > 100.0
    tau_plus_b = paper_run["tau_surge"][late] + paper_run["b_surge"][late]
    assert np.sqrt(np.mean(tau_plus_b**2)) < 0.5


def test_rows_are_one_per_tick_with_true_and_estimated_disturbance(paper, paper_run):
    assert len(paper_run) == 40001
    np.testing.assert_allclose(np.diff(paper_run["t"]), 0.01, atol=1e-9)
    b = paper.disturbance()
    k = 12345
    assert paper_run["b_surge"][k] == pytest.approx(b(paper_run["t"][k])[0])
    assert paper_run["bhat_surge"][0] == 0.0
    # psi is not wrapped in the record: it follows psi_d past 2 pi.
    assert paper_run["psi"][-1] > 2 * math.pi


@pytest.mark.slow  # seconds of closed-loop simulation: not for the fast lane
def test_integrator_matches_solve_ivp_at_tight_tolerance(paper):
    """RK4 at the control period against DOP853 at rtol 1e-11 over the same held forces."""
    g = paper.guidance
    ctrl = g.controller()
    dist = paper.disturbance()
    taus: list[tuple[float, float, float]] = []
    rk_states: list[tuple[float, ...]] = []

    def rec(tick):
        taus.append(tick.out.tau)
        rk_states.append(tick.x)

    ticks = 3000  # 30 s, through the large initial transient
    run_closed_loop(
        ctrl, g.reference, paper.truth, dist, (*paper.eta0, *paper.nu0), (0, 0, 0), ticks, rec
    )
    x = np.array(rk_states[0])
    worst = 0.0
    for k in range(ticks - 1):
        t = k * g.period
        f = plant_rhs(paper.truth, dist, taus[k])
        sol = solve_ivp(
            lambda tt, xx, f=f: f(tt, tuple(xx)),
            (t, t + g.period),
            x,
            method="DOP853",
            rtol=1e-11,
            atol=1e-13,
        )
        x = sol.y[:, -1]
        worst = max(worst, float(np.max(np.abs(x - np.array(rk_states[k + 1])))))
    assert worst < 1e-9, worst


def test_substeps_change_nothing_that_matters(paper):
    x0 = (*paper.eta0, 0.1, 0.05, 0.02)
    f = plant_rhs(paper.truth, paper.disturbance(), (2.0, -3.0, 1.0))
    one = integrate(f, 0.0, x0, 0.01, 1)
    ten = integrate(f, 0.0, x0, 0.01, 10)
    np.testing.assert_allclose(one, ten, atol=1e-12)


@pytest.mark.slow  # seconds of closed-loop simulation: not for the fast lane
def test_heading_measured_in_zero_two_pi_past_314_s(paper):
    """psi_d = 0.02 t passes 2 pi at 314 s; a heading measured in [0, 2 pi) must not make the
    ship spin (the law wraps the yaw error)."""
    scen = dataclasses.replace(paper, duration=360.0)
    seen: list[float] = []

    def measure(x):
        psi = x[2] % (2 * math.pi)
        seen.append(psi)
        return (x[0], x[1], psi, x[3], x[4], x[5])

    ts = simulate(scen, measure=measure)
    assert min(seen) >= 0.0 and max(seen) < 2 * math.pi
    ex, ey, epsi = tracking_errors(ts)
    after = ts["t"] > 300.0
    assert np.max(np.hypot(ex, ey)[after]) < 0.02
    assert np.max(np.abs(epsi[after])) < 0.02
    assert np.max(np.abs(ts["r"][after])) < 0.05  # no spinning: r stays near 0.02 rad/s


@pytest.mark.slow
def test_simulate_command_writes_outputs(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "plant_sim",
            "simulate",
            "--scenario",
            str(PAPER),
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr
    with (out / "timeseries.csv").open() as fh:
        header = next(csv.reader(fh))
    assert ",".join(header) == (
        "t,x,y,psi,u,v,r,x_d,y_d,psi_d,tau_surge,tau_sway,tau_yaw,"
        "b_surge,b_sway,b_yaw,bhat_surge,bhat_sway,bhat_yaw"
    )
    assert tuple(header) == COLUMNS
    ts = Timeseries.read_csv(out / "timeseries.csv")
    assert len(ts) == 40001
    s = json.loads((out / "summary.json").read_text())
    assert s["settling_time_5cm_s"] < 65.0
    assert s["steady_rms"]["position_m"] < 0.01
    assert set(s["max_abs_tau"]) == {"surge", "sway", "yaw"}
    assert set(s["observer_rms_error"]) == {"surge", "sway", "yaw"}
    for name in ("fig1_track", "fig2_states", "fig3_inputs", "fig4_disturbance"):
        png = out / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "steady RMS" in proc.stdout


@pytest.mark.slow
def test_without_matplotlib_figures_are_skipped_with_a_note(tmp_path):
    blocker = tmp_path / "block"
    (blocker / "matplotlib").mkdir(parents=True)
    (blocker / "matplotlib" / "__init__.py").write_text("raise ImportError('blocked')\n")
    short = tmp_path / "short.yaml"
    short.write_text(
        PAPER.read_text()
        .replace("duration: 400.0", "duration: 5.0")
        .replace("../vessels/", str(ROOT / "deploy" / "vessels") + "/")
        .replace("steady_window: [200.0, 400.0]", "steady_window: [1.0, 5.0]")
    )
    env = {**os.environ, "PYTHONPATH": f"{blocker}{os.pathsep}{ROOT}"}
    proc = subprocess.run(
        [sys.executable, "-m", "plant_sim", "simulate", "--scenario", str(short), "--out",
         str(tmp_path / "o")],
        capture_output=True, text=True, timeout=60, cwd=ROOT, env=env,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    notes = [line for line in proc.stdout.splitlines() if "matplotlib is not installed" in line]
    assert len(notes) == 1
    assert not list((tmp_path / "o").glob("*.png"))
    # The run itself is whole without matplotlib: 5 s at 100 Hz, both ends included.
    ts = Timeseries.read_csv(tmp_path / "o" / "timeseries.csv")
    assert len(ts) == 501, f"timeseries rows without matplotlib: {len(ts)}"
    assert ts["t"][-1] == pytest.approx(5.0)


def test_no_figures_writes_the_run_without_them(tmp_path, capsys):
    short = scenario_file(tmp_path, simulation__duration=2.0, simulation__steady_window=[1.0, 2.0])
    assert plant_main(["simulate", "--scenario", str(short), "--out", str(tmp_path / "o"),
                       "--no-figures"]) == 0  # fmt: skip
    assert not list((tmp_path / "o").glob("*.png"))
    assert "\nfigures: " not in capsys.readouterr().out
    assert len(Timeseries.read_csv(tmp_path / "o" / "timeseries.csv")) == 201
