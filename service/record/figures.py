"""The paper's Figures 1-4 from a run record (needs the optional ``plot`` extra).

1. track against reference in the x-y plane;
2. x, y, psi against desired;
3. control inputs;
4. disturbances and their estimates.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

from service.record.timeseries import Timeseries

FIGURE_FILES = (
    "fig1_track.png",
    "fig2_states.png",
    "fig3_inputs.png",
    "fig4_disturbance.png",
)

_AXES = (("surge", "N"), ("sway", "N"), ("yaw", "N m"))


def matplotlib_missing() -> str | None:
    """A one-line note when matplotlib is not installed, else None."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return "figures skipped: matplotlib is not installed (pip install 'marine-guidance[plot]')"
    return None


class _Line(NamedTuple):
    """One curve of a panel: a column of the record against time."""

    column: str
    style: str  # matplotlib's format string
    label: str | None = None  # in the panel's legend (None: no legend)


class _Panel(NamedTuple):
    """One of the three stacked panels of a figure over time."""

    ylabel: str
    lines: tuple[_Line, ...]


_STATES = tuple(
    _Panel(
        ylabel=f"{col} [{unit}]",
        lines=(
            _Line(column=des, style="r--", label="desired"),
            _Line(column=col, style="b-", label="actual"),
        ),
    )
    for col, des, unit in (("x", "x_d", "m"), ("y", "y_d", "m"), ("psi", "psi_d", "rad"))
)
"""Fig. 2: x, y, psi against desired."""

_INPUTS = tuple(
    _Panel(ylabel=f"tau {axis} [{unit}]", lines=(_Line(column=f"tau_{axis}", style="b-"),))
    for axis, unit in _AXES
)
"""Fig. 3: the control inputs."""

_DISTURBANCES = tuple(
    _Panel(
        ylabel=f"{axis} [{unit}]",
        lines=(
            _Line(column=f"b_{axis}", style="r--", label="b"),
            _Line(column=f"bhat_{axis}", style="b-", label="b_hat"),
        ),
    )
    for axis, unit in _AXES
)
"""Fig. 4: the disturbances and their estimates."""


def write_figures(ts: Timeseries, out_dir: Path, title: str = "") -> list[Path]:
    """Draw the four figures into ``out_dir`` and return their paths.

    Raises
    ------
    ImportError
        When matplotlib is not installed (check :func:`matplotlib_missing` first).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = [out_dir / name for name in FIGURE_FILES]
    suffix = f" ({title})" if title else ""
    _track_figure(plt, ts, "Fig. 1: trajectory in the x-y plane" + suffix, paths[0])
    _stacked_figure(
        plt, ts, _STATES, "Fig. 2: desired and actual position and heading" + suffix, paths[1]
    )
    _stacked_figure(plt, ts, _INPUTS, "Fig. 3: control inputs" + suffix, paths[2])
    _stacked_figure(
        plt, ts, _DISTURBANCES, "Fig. 4: disturbances and their estimates" + suffix, paths[3]
    )
    return paths


def _track_figure(plt: Any, ts: Timeseries, title: str, path: Path) -> None:
    """Fig. 1: the track against the reference in the x-y plane (y east, x north)."""
    fig, ax = plt.subplots(figsize=(6, 5))
    ax.plot(ts["y_d"], ts["x_d"], "r--", label="reference")
    ax.plot(ts["y"], ts["x"], "b-", label="actual")
    ax.set_xlabel("y [m] (east)")
    ax.set_ylabel("x [m] (north)")
    ax.set_title(title)
    ax.axis("equal")
    ax.legend()
    ax.grid(True)
    _save(plt, fig, path)


def _stacked_figure(
    plt: Any, ts: Timeseries, panels: tuple[_Panel, ...], title: str, path: Path
) -> None:
    """Three panels over time, one above the other, sharing the time axis."""
    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    t = ts["t"]
    for a, panel in zip(axes, panels, strict=True):
        for line in panel.lines:
            labelled = {"label": line.label} if line.label is not None else {}
            a.plot(t, ts[line.column], line.style, **labelled)
        a.set_ylabel(panel.ylabel)
        a.grid(True)
        if any(line.label is not None for line in panel.lines):
            a.legend(loc="best")
    axes[0].set_title(title)
    axes[-1].set_xlabel("t [s]")
    _save(plt, fig, path)


def _save(plt: Any, fig: Any, path: Path) -> None:
    """Lay out ``fig``, write it to ``path`` and free it."""
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
