"""Tracking under packet loss and delay, in real time over MAVLink through the fault relay.

For each cell of a grid of loss (0, 5, 20, 50 %) and one-way delay (0, 10, 50 ms), applied
independently in both directions by ``python -m plant_sim relay``, it runs the two-process SITL
on the wall clock (``plant_sim.sitl.run_sitl(..., relay=...)``) on a shortened paper scenario
started on the reference with the observer at b(0), and prints one row:

* RMS and worst position error in the steady window (from 10 s of vehicle time to the end);
* the same RMS for the record's ideal twin (``plant_sim.twin``: the in-process loop from the
  record's first guided state, so the start's run-to-run variation cancels), and the RMS and
  worst distance between record and twin: what the link did to the trajectory;
* the service's failsafe events and overruns, the vehicle's setpoint timeouts, the measured
  round trip (ODOMETRY sent to the setpoint computed from it received, median) and the relay's
  drop counts.

Before the table it prints the linearised sampled loop's spectral radius when the state used
at a tick is d periods old (the one-sample-delay analysis of ``service.core.sample_rate``, extended
to d periods): a one-way delay D adds about 2 D to the state's age when its setpoint starts to
act, so the table can be read against it.

Usage: ``python bench/study_faults.py [--quick] [--axes] [--seconds S] [--json FILE]``.
``--quick``: 12 s cells (steady window from 5 s); ``--axes``: loss at delay 0 and delay at
loss 0 instead of the grid. The cells run one after the other (a cell is three processes on the
wall clock; the machine has 2 cores). ``--no-prediction`` runs the service with
``guidance.prediction.enabled: false`` (the service predicts only when its runtime passes the
link's times, issue 11).

In-process grid (``--inprocess``, issue 11): the same cells, and more, on the deterministic
in-process model of the link (``plant_sim.delayed``: state sampled at 200 Hz and delivered
``d`` later, setpoints acting ``d`` after the tick, seeded loss and jitter, the vehicle's
zero-order hold and setpoint timeout), each with prediction off and on: one-way delays 0, 10,
50, 100, 200 ms by loss 0, 5, 20, 50 %, then +-10 ms jitter at 10, 50 and 100 ms, then the
nominal model scaled by 0.8 and 1.2 at 50 ms. Each row prints the RMS and worst position error,
the deviation (RMS, worst) from the undelayed twin (the same loop with no delay and no loss from
the same start), the spectral radius the linearised analysis predicts for the cell's state age
at action (``h = 2 d``; ``service.core.sample_rate.delayed_spectral_radius``, truth and
nominal as in the cell), the worst prediction error, failsafes and vehicle timeouts. It is fast
(about three minutes) and deterministic; the targets of issue 11 are judged on it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from plant_sim.delayed import DelayedRun, Link, run_delayed
from plant_sim.processes import SitlError
from plant_sim.relay import Impairments, RelayConfig
from plant_sim.scenario import Scenario, load_scenario
from plant_sim.sitl import run_sitl
from plant_sim.twin import ideal_twin
from service.core.model import rotation
from service.core.sample_rate import delayed_spectral_radius, spectral_radius
from service.record.timeseries import Timeseries, TimeseriesError, tracking_errors

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "deploy" / "scenarios" / "paper.yaml"
VESSEL = ROOT / "deploy" / "vessels" / "cybership2.yaml"
LOSSES = (0.0, 0.05, 0.20, 0.50)  # [-]
DELAYS = (0.0, 0.010, 0.050)  # [s] one way
CELL_SECONDS = 35.0  # [s] of vehicle time per cell
QUICK_SECONDS = 12.0  # [s]
STEADY_FROM = 10.0  # [s] vehicle time where the steady window starts
QUICK_STEADY_FROM = 5.0  # [s]
DIVERGED = 0.10  # [m] a worst steady error above this marks the cell as diverged
MAX_AGE_PERIODS = 5  # [-] state ages of the linearised analysis: 0..this many periods
INPROCESS_DELAYS = (0.0, 0.010, 0.050, 0.100, 0.200)  # [s] one way
JITTER = 0.010  # [s] +- on each message, in the jitter cells
JITTER_DELAYS = (0.010, 0.050, 0.100)  # [s] one way
MISMATCH = (0.8, 1.2)  # [-] nominal model = truth scaled by this
MISMATCH_DELAY = 0.050  # [s] one way


# One cell ----------------------------------------------------------------------------------


def cell_scenario(
    tmp: Path, seconds: float, steady_from: float, prediction: bool = True, scale: float = 1.0
) -> Path:
    """The paper's scenario, ``seconds`` long, started on the reference at its velocity with
    the observer at b(0); ``prediction`` on or off, the nominal model the truth times ``scale``."""
    doc = yaml.safe_load(PAPER.read_text())
    doc["guidance"]["prediction"] = {"enabled": prediction}
    if scale != 1.0:
        doc["guidance"]["nominal_model"] = {"scale": scale}
    doc["vessel"] = str(VESSEL)
    doc["simulation"]["duration"] = seconds
    doc["simulation"]["steady_window"] = [steady_from, seconds]
    path = tmp / f"cell-{'p' if prediction else 'n'}-{scale:g}.yaml"
    path.write_text(yaml.safe_dump(doc))
    paper = load_scenario(path)
    ref = paper.guidance.reference(0.0)
    body = rotation(ref.pos[2]).T @ np.asarray(ref.vel)  # [m/s, m/s, rad/s]
    doc["simulation"]["initial_state"] = {
        "eta": [float(v) for v in ref.pos],
        "nu": [float(v) for v in body],
    }
    doc["guidance"]["initial_b_hat"] = [float(v) for v in paper.disturbance()(0.0)]
    path.write_text(yaml.safe_dump(doc))
    return path


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x * x))) if x.size else math.nan


def run_cell(
    scenario: Scenario, out: Path, loss: float, delay: float, seed: int, steady_from: float
) -> dict[str, Any]:
    """Run one cell and return its figures (lengths [m], times [s])."""
    relay = RelayConfig.symmetric(Impairments(loss=loss, delay=delay), seed=seed)
    svc_stats, veh_stats = out / "service_stats.json", out / "vehicle_stats.json"
    row: dict[str, Any] = {"loss": loss, "delay_s": delay, "error": None}
    try:
        run_sitl(
            scenario,
            out,
            realtime=True,
            relay=relay,
            extra_service=["--no-telemetry", "--stats", str(svc_stats)],
            extra_vehicle=["--no-telemetry", "--stats", str(veh_stats)],
        )
    except SitlError as exc:
        row["error"] = str(exc)
    try:
        ts = Timeseries.read_csv(out / "timeseries.csv")
        svc = json.loads(svc_stats.read_text())
        veh = json.loads(veh_stats.read_text())
        counts = json.loads((out / "relay_stats.json").read_text())["counts"]
    except (OSError, ValueError, TimeseriesError) as exc:
        row["error"] = row["error"] or f"outputs missing: {exc}"
        return row
    ex, ey, _ = tracking_errors(ts)
    pos = np.hypot(ex, ey)
    w = ts["t"] >= steady_from
    finite = np.all(np.isfinite(pos[w]))
    row.update(
        rms=_rms(pos[w]) if finite else math.inf,
        max=float(np.max(pos[w])) if finite and w.any() else math.inf,
        failsafes=svc["failsafe_events"],
        overruns=svc["overruns"],
        timeouts=veh["timeouts"],
        round_trip_p50=(veh["round_trip"]["p50_ms"] or math.nan) / 1e3,
        round_trip_p99=(veh["round_trip"]["p99_ms"] or math.nan) / 1e3,
        state_age_p99=(svc["state_age"]["p99_ms"] or math.nan) / 1e3,
        dropped_to_vehicle=counts["to_vehicle"]["dropped"],
        received_to_vehicle=counts["to_vehicle"]["received"],
        dropped_to_service=counts["to_service"]["dropped"],
        received_to_service=counts["to_service"]["received"],
    )
    try:
        twin = ideal_twin(ts, scenario)
        tw = twin.window(steady_from)
        row.update(
            start=twin.start,
            twin_rms=_rms(twin.twin_error[tw]),
            deviation_rms=_rms(twin.deviation[tw]) if finite else math.inf,
            deviation_max=float(np.max(twin.deviation[tw])) if finite else math.inf,
        )
    except ValueError as exc:
        row["error"] = row["error"] or f"twin: {exc}"
    row["diverged"] = not (row["max"] < DIVERGED)
    return row


# In-process grid (issue 11) -----------------------------------------------------------------


def _position_error(run: DelayedRun) -> tuple[np.ndarray, np.ndarray]:
    ts = run.timeseries
    ex, ey, _ = tracking_errors(ts)
    return ts["t"], np.hypot(ex, ey)


def inprocess_cell(
    scenario: Scenario,
    twin: DelayedRun,
    *,
    delay: float,
    loss: float,
    jitter: float,
    prediction: bool,
    seed: int,
    steady_from: float,
) -> dict[str, Any]:
    """One in-process cell (lengths [m], times [s]): ``delay`` one way, both ways."""
    g = scenario.guidance
    link = Link.symmetric(delay, loss=loss, jitter=jitter, seed=seed)
    wall = time.perf_counter()
    run = run_delayed(scenario, link, prediction=prediction)
    wall = time.perf_counter() - wall
    t, pos = _position_error(run)
    w = t >= steady_from
    finite = bool(np.all(np.isfinite(pos[w])))
    # Deviation from the undelayed twin at the ticks both ran (the same clock, in ns).
    ta, tb = np.round(t * 1e9).astype(np.int64), np.round(twin.timeseries["t"] * 1e9)
    _, ia, ib = np.intersect1d(ta, tb.astype(np.int64), return_indices=True)
    dev = np.hypot(
        run.timeseries["x"][ia] - twin.timeseries["x"][ib],
        run.timeseries["y"][ia] - twin.timeseries["y"][ib],
    )
    dw = t[ia] >= steady_from
    radius = delayed_spectral_radius(
        g.sampled_loop(scenario.truth), 2.0 * delay, prediction=prediction,
        max_horizon=g.prediction.max_horizon,
    )  # fmt: skip
    pe = run.prediction_error[w]
    return {
        "prediction": prediction,
        "delay_s": delay,
        "loss": loss,
        "jitter_s": jitter,
        "scale": 1.0,
        "rms": _rms(pos[w]) if finite else math.inf,
        "max": float(np.max(pos[w])) if finite else math.inf,
        "deviation_rms": _rms(dev[dw]) if finite else math.inf,
        "deviation_max": float(np.max(dev[dw])) if finite else math.inf,
        "radius": radius,
        "prediction_error_max": float(np.nanmax(pe)) if np.any(np.isfinite(pe)) else math.nan,
        "failsafes": run.failsafes,
        "timeouts": run.timeouts,
        "horizon_clips": run.horizon_clips,
        "lost_states": run.lost_states,
        "lost_setpoints": run.lost_setpoints,
        "wall_s": wall,
        "diverged": not (finite and float(np.max(pos[w])) < DIVERGED),
    }


INPROCESS_HEADER = (
    " pred  scale delay jitter loss |  RMS      max   | dev RMS  dev max | radius  | pred err |"
    " fail- time-\n"
    "              ms    ms     %   |  mm       mm    |   mm       mm    | (h=2d)  |  max mm  |"
    " safes outs"
)


def format_inprocess_row(r: dict[str, Any]) -> str:
    """One row of the in-process table."""
    text = (
        f" {'on ' if r['prediction'] else 'off'}  {r['scale']:5.2f} {r['delay_s'] * 1e3:5.0f}"
        f" {r['jitter_s'] * 1e3:5.0f} {r['loss'] * 100:5.0f} |"
        f"{_mm(r['rms'], 7)} {_mm(r['max'], 8)} |"
        f"{_mm(r['deviation_rms'], 7, 3)} {_mm(r['deviation_max'], 8, 3)} |"
        f" {r['radius']:7.4f} | {_mm(r['prediction_error_max'], 8, 3)} |"
        f" {r['failsafes']:5d} {r['timeouts']:5d}"
    )
    if r["diverged"]:
        text += "  DIVERGED"
    return text


def main_inprocess(seconds: float, steady_from: float, seed: int) -> list[dict[str, Any]]:
    """Run the in-process grid and print its table; return the rows."""
    print(f"IN-PROCESS grid (plant_sim.delayed, deterministic): cells of {seconds:g} s, steady "
          f"window {steady_from:g}-{seconds:g} s; the same delay, loss and jitter both ways, "
          "loss and jitter drawn per message (seeded)")  # fmt: skip
    cells: list[tuple[float, float, float, float]] = [
        (d, loss, 0.0, 1.0) for d in INPROCESS_DELAYS for loss in LOSSES
    ]
    cells += [(d, 0.0, JITTER, 1.0) for d in JITTER_DELAYS]
    cells += [(MISMATCH_DELAY, 0.0, 0.0, s) for s in MISMATCH]
    rows: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        print(INPROCESS_HEADER, flush=True)
        for prediction in (False, True):
            twins: dict[float, DelayedRun] = {}
            for i, (delay, loss, jitter, scale) in enumerate(cells):
                path = cell_scenario(tmp, seconds, steady_from, prediction, scale)
                scenario = load_scenario(path)
                if scale not in twins:
                    twins[scale] = run_delayed(scenario, Link(), prediction=prediction)
                row = inprocess_cell(
                    scenario, twins[scale], delay=delay, loss=loss, jitter=jitter,
                    prediction=prediction, seed=seed + i, steady_from=steady_from,
                )  # fmt: skip
                row["scale"] = scale
                rows.append(row)
                print(format_inprocess_row(row), flush=True)
    print(f"\n{len(rows)} cells in {time.perf_counter() - t0:.0f} s")
    print("RMS/max: position error against the reference; dev: distance from the undelayed twin")
    print("(no delay, no loss, the same start and model); radius: linearised loop at h = 2 d")
    print("(>= 1 unstable); pred err: predicted against true position at act_at; DIVERGED: worst")
    print(f"steady error above {DIVERGED * 100:g} cm.")
    return rows


# Output ------------------------------------------------------------------------------------


def _mm(x: float | None, width: int = 7, digits: int = 2) -> str:
    """A length [m] in mm, or in m from 1 m on (a diverged cell), in ``width`` characters."""
    if x is None or not math.isfinite(x):
        return f"{'inf' if x == math.inf else 'n/a':>{width}}"
    if x >= 1.0:
        return f"{f'{x:.1f} m':>{width}}"
    return f"{x * 1e3:{width}.{digits}f}"


HEADER = (
    " loss  delay |  RMS     max  | twin RMS | dev RMS  dev max | fail-  vehicle over- |"
    " round trip   | relay drops\n"
    "   %    ms   |  mm      mm   |    mm    |   mm       mm   | safes  timeouts runs |"
    " p50/p99 ms   | to veh / to svc"
)


def format_row(r: dict[str, Any]) -> str:
    """One table row."""
    head = f"{r['loss'] * 100:5.0f} {r['delay_s'] * 1e3:6.0f} |"
    if "rms" not in r:
        return f"{head} error: {r['error']}"
    text = (
        f"{head}{_mm(r['rms'])} {_mm(r['max'])} | {_mm(r.get('twin_rms'), 8)} |"
        f"{_mm(r.get('deviation_rms'), 7, 3)} {_mm(r.get('deviation_max'), 8, 3)} |"
        f" {r['failsafes']:5d} {r['timeouts']:8d} {r['overruns']:5d} |"
        f" {r['round_trip_p50'] * 1e3:5.1f}/{r['round_trip_p99'] * 1e3:5.1f}  |"
        f" {r['dropped_to_vehicle'] / max(1, r['received_to_vehicle']) * 100:4.1f}% /"
        f" {r['dropped_to_service'] / max(1, r['received_to_service']) * 100:4.1f}%"
    )
    if r["diverged"]:
        text += "  DIVERGED"
    if r["error"]:
        text += f"  ({r['error']})"
    return text


def main() -> None:
    """Run the study and print its table."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help=f"{QUICK_SECONDS:g} s cells")
    ap.add_argument("--axes", action="store_true", help="each axis at 0 of the other, no grid")
    ap.add_argument("--seconds", type=float, help="vehicle seconds per cell (overrides --quick)")
    ap.add_argument("--seed", type=int, default=1, help="relay seed of the first cell")
    ap.add_argument("--json", type=Path, help="also write the rows here")
    ap.add_argument("--inprocess", action="store_true", help="the in-process grid (issue 11)")
    ap.add_argument("--no-prediction", action="store_true", help="real time: prediction off")
    a = ap.parse_args()
    seconds = a.seconds or (QUICK_SECONDS if a.quick else CELL_SECONDS)
    steady_from = min(QUICK_STEADY_FROM if seconds <= QUICK_SECONDS else STEADY_FROM, seconds / 2)
    if a.inprocess:
        rows = main_inprocess(seconds, steady_from, a.seed)
        if a.json is not None:
            a.json.write_text(json.dumps(rows, indent=2) + "\n")
        return
    if a.axes:
        cells = [(loss, 0.0) for loss in LOSSES] + [(0.0, d) for d in DELAYS if d > 0]
    else:
        cells = [(loss, d) for d in DELAYS for loss in LOSSES]

    paper = load_scenario(PAPER)
    g = paper.guidance
    radii = [
        spectral_radius(g.nominal, g.C1, g.C2, g.K0, g.rate, age)
        for age in range(MAX_AGE_PERIODS + 1)
    ]
    unstable = [age for age, r in enumerate(radii) if r >= 1.0]
    print(
        f"REAL-TIME study (SITL processes through the relay), prediction "
        f"{'off' if a.no_prediction else 'on'}"
    )
    print(f"cpus {os.cpu_count()}; {len(cells)} cells of {seconds:g} s in real time, in sequence;"
          f" steady window {steady_from:g}-{seconds:g} s")  # fmt: skip
    print(f"linearised loop at {g.rate:g} Hz, state d periods old at use: spectral radius "
          + ", ".join(f"d={age} {r:.4f}" for age, r in enumerate(radii)))  # fmt: skip
    if unstable:
        print(f"  unstable from d={unstable[0]} (a state {unstable[0] * g.period * 1e3:.0f} ms "
              f"old); a one-way delay D adds about 2 D to the age")  # fmt: skip
    print("impairments: the same loss and delay both ways, drawn independently per direction")
    print()
    rows = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        scenario = load_scenario(cell_scenario(tmp, seconds, steady_from, not a.no_prediction))
        print(HEADER, flush=True)
        for i, (loss, delay) in enumerate(cells):
            out = tmp / f"cell{i}"
            out.mkdir()
            path = out / "cell.yaml"
            path.write_text(scenario.path.read_text())
            row = run_cell(replace(scenario, path=path), out, loss, delay, a.seed + i, steady_from)
            rows.append(row)
            print(format_row(row), flush=True)
    print(f"\n{len(cells)} cells in {time.perf_counter() - t0:.0f} s")
    print("RMS/max: position error against the reference; twin RMS: the same without a link from")
    print("the same start; dev: distance between the record and its twin (the link's effect);")
    print(f"DIVERGED: worst steady error above {DIVERGED * 100:g} cm.")
    if a.json is not None:
        a.json.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
