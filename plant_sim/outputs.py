"""Writing a run's outputs: timeseries.csv, summary.json and the paper's figures."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from plant_sim.scenario import Scenario
from service.record.figures import matplotlib_missing, write_figures
from service.record.timeseries import Timeseries, summary, write_summary


def write_outputs(
    ts: Timeseries,
    out_dir: Path,
    scenario: Scenario,
    extra: dict[str, Any] | None = None,
    *,
    write_csv: bool = True,
    figures: bool = True,
) -> tuple[dict[str, Any], list[str]]:
    """Write the outputs of a run into ``out_dir`` (``write_csv=False`` when the timeseries is
    already there, as the SITL vehicle streams it; ``figures=False``: no PNG figures, which
    take about 2 s to draw).

    Returns
    -------
    summary : dict
        What ``summary.json`` holds.
    notes : list of str
        Lines for the user (what was written, or why figures were skipped).
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    if write_csv:
        ts.write_csv(out_dir / "timeseries.csv")
    s = summary(ts, scenario.steady_window, scenario.observer_after)
    s = {
        "scenario": scenario.name,
        "vessel": scenario.truth.name,
        "nominal_model": scenario.guidance.nominal.name,
        "rate_hz": scenario.guidance.rate,
        "rate_limits_hz": {
            "zoh": scenario.guidance.rate_limits.zoh,
            "one_sample_delay": scenario.guidance.rate_limits.one_sample_delay,
        },
        **s,
        **(extra or {}),
    }
    write_summary(s, out_dir / "summary.json")
    notes = [f"wrote {out_dir / 'timeseries.csv'} and {out_dir / 'summary.json'}"]
    if not figures:
        return s, notes
    missing = matplotlib_missing()
    if missing:
        notes.append(missing)
    else:
        paths = write_figures(ts, out_dir, scenario.name)
        notes.append("figures: " + ", ".join(str(p) for p in paths))
    return s, notes


def dumps(s: dict[str, Any]) -> str:
    """The summary as indented JSON."""
    return json.dumps(s, indent=2)
