"""``python -m plant_sim``: simulate a scenario in process (and, later, serve it over MAVLink)."""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from pathlib import Path

from plant_sim.outputs import write_outputs
from plant_sim.progress import ProgressBar
from plant_sim.scenario import load_scenario
from plant_sim.simulate import simulate, tick_count
from service.cli import ArgumentParser, run
from service.timeseries import format_summary


def _parser() -> ArgumentParser:
    p = ArgumentParser(prog="python -m plant_sim", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True, parser_class=ArgumentParser)
    s = sub.add_parser("simulate", help="run a scenario in one process")
    s.add_argument("--scenario", required=True, type=Path, help="scenario YAML file")
    s.add_argument("--out", required=True, type=Path, help="output directory")
    return p


def main_simulate(scenario_path: Path, out_dir: Path) -> int:
    """Run a scenario in process and write its outputs."""
    scenario = load_scenario(scenario_path)
    warning = scenario.guidance.rate_warning()
    if warning:
        print(f"warning: {warning}", file=sys.stderr)
    ticks = tick_count(scenario.duration, scenario.guidance.period)
    bar = ProgressBar(ticks, f"simulate {scenario.name}")
    start = time.perf_counter()
    try:
        ts = simulate(scenario, progress=bar.update)
    finally:
        bar.close()
    wall = time.perf_counter() - start
    s, notes = write_outputs(ts, out_dir, scenario, {"mode": "in-process", "wall_time_s": wall})
    print(
        f"{scenario.name}: {scenario.duration:g} s at {scenario.guidance.rate:g} Hz in {wall:.2f} s"
    )
    print(format_summary(s))
    for line in notes:
        print(line)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point."""
    args = _parser().parse_args(argv)
    if args.command == "simulate":
        return main_simulate(args.scenario, args.out)
    return 2


if __name__ == "__main__":
    sys.exit(run(main))
