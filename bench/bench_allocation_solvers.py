"""The allocation's QP through three solvers, on the same problems: DAQP (the one used),
OSQP and scipy's SLSQP, as ratios against DAQP measured in the same invocation.

The problems are a run's: the paper's force of each tick of 60 s (in process, ideal
actuators) allocated to each shipped actuator set, the allocator moving on with DAQP's
solution, so that every solver sees the same tick's problem. Per solver: median and worst
solve time, and the largest difference of its solution from DAQP's (N). OSQP is set up
afresh each tick (the problem's matrices change with the actuators' angles); it is skipped,
saying so, where it is not installed (``pip install osqp``).

    python bench/bench_allocation_solvers.py [--seconds 60]
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from plant_sim.scenario import load_scenario  # noqa: E402
from plant_sim.simulate import simulate  # noqa: E402
from service.config.actuators import load_actuator_set  # noqa: E402
from service.core.allocation import Allocator, QuadraticProgram  # noqa: E402

SETS = ("cybership2-as-built", "four-azimuth-dp")


def _daqp(qp: QuadraticProgram) -> np.ndarray:
    import daqp

    v, _, _, _ = daqp.solve(qp.H, qp.f, qp.A, qp.bupper, qp.blower)
    return np.asarray(v)


def _osqp(qp: QuadraticProgram) -> np.ndarray:
    import osqp
    import scipy.sparse as sp

    n = len(qp.f)
    A = sp.csc_matrix(np.vstack([np.eye(n), qp.A]))
    lower = np.concatenate([qp.lower, np.full(len(qp.A), -np.inf)])
    upper = np.concatenate([qp.upper, qp.bupper[n:]])
    solver = osqp.OSQP()
    solver.setup(sp.csc_matrix(qp.H), qp.f, A, lower, upper, verbose=False, eps_abs=1e-7,
                 eps_rel=1e-7, polishing=True)  # fmt: skip
    return np.asarray(solver.solve().x)


def _slsqp(qp: QuadraticProgram) -> np.ndarray:
    from scipy.optimize import minimize

    H, f = qp.H, qp.f
    n = len(f)
    rows, b = qp.A, qp.bupper[n:]
    cons = [{"type": "ineq", "fun": lambda v: b - rows @ v, "jac": lambda v: -rows}]
    res = minimize(lambda v: 0.5 * v @ H @ v + f @ v, np.zeros(n), jac=lambda v: H @ v + f,
                   bounds=list(zip(qp.lower, qp.upper, strict=True)), constraints=cons,
                   method="SLSQP", options={"ftol": 1e-12, "maxiter": 200})  # fmt: skip
    return np.asarray(res.x)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    args = parser.parse_args(argv)
    paper = load_scenario(ROOT / "deploy" / "scenarios" / "paper.yaml")
    ts = simulate(dataclasses.replace(paper, duration=args.seconds))
    taus = list(zip(ts["tau_surge"], ts["tau_sway"], ts["tau_yaw"], strict=True))
    solvers: dict[str, Any] = {"daqp": _daqp, "osqp": _osqp, "scipy SLSQP": _slsqp}
    try:
        import osqp  # noqa: F401
    except ImportError:
        print("osqp: not installed (pip install osqp): left out")
        del solvers["osqp"]
    print(f"{len(taus)} ticks of the paper's force per set; times per solve [us]\n")
    print("| actuators | solver | median | worst | x DAQP (median) | max |v - v_daqp| [N] |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name in SETS:
        alloc = Allocator(load_actuator_set(ROOT / "deploy" / "actuators" / f"{name}.yaml"),
                          paper.guidance.period)  # fmt: skip
        times: dict[str, list[float]] = {s: [] for s in solvers}
        diff = dict.fromkeys(solvers, 0.0)
        for tau in taus:
            qp = alloc.problem(tau)
            ref = None
            for label, solve in solvers.items():
                start = time.perf_counter_ns()
                v = solve(qp)
                times[label].append((time.perf_counter_ns() - start) / 1000.0)
                ref = v if label == "daqp" else ref
                diff[label] = max(diff[label], float(np.max(np.abs(v - ref))))
            assert ref is not None
            alloc.finish(tau, 0.0, qp, ref, {})
        base = statistics.median(times["daqp"])
        for label in solvers:
            med = statistics.median(times[label])
            print(f"| {name} | {label} | {med:.1f} | {max(times[label]):.0f} | "
                  f"{med / base:.1f} | {diff[label]:.2e} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
