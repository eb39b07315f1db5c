"""The paper's Figures 1-4 from a run record (needs the optional ``plot`` extra).

1. track against reference in the x-y plane;
2. x, y, psi against desired;
3. control inputs;
4. disturbances and their estimates.
"""

from __future__ import annotations

from pathlib import Path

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

    t = ts["t"]
    paths = [out_dir / name for name in FIGURE_FILES]
    suffix = f" ({title})" if title else ""

    fig, ax = plt.subplots(figsize=(6, 5))
    ax.plot(ts["y_d"], ts["x_d"], "r--", label="reference")
    ax.plot(ts["y"], ts["x"], "b-", label="actual")
    ax.set_xlabel("y [m] (east)")
    ax.set_ylabel("x [m] (north)")
    ax.set_title("Fig. 1: trajectory in the x-y plane" + suffix)
    ax.axis("equal")
    ax.legend()
    ax.grid(True)
    fig.tight_layout()
    fig.savefig(paths[0], dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    for a, (col, des, unit) in zip(
        axes, (("x", "x_d", "m"), ("y", "y_d", "m"), ("psi", "psi_d", "rad")), strict=True
    ):
        a.plot(t, ts[des], "r--", label="desired")
        a.plot(t, ts[col], "b-", label="actual")
        a.set_ylabel(f"{col} [{unit}]")
        a.grid(True)
        a.legend(loc="best")
    axes[0].set_title("Fig. 2: desired and actual position and heading" + suffix)
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(paths[1], dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    for a, (axis, unit) in zip(axes, _AXES, strict=True):
        a.plot(t, ts[f"tau_{axis}"], "b-")
        a.set_ylabel(f"tau {axis} [{unit}]")
        a.grid(True)
    axes[0].set_title("Fig. 3: control inputs" + suffix)
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(paths[2], dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    for a, (axis, unit) in zip(axes, _AXES, strict=True):
        a.plot(t, ts[f"b_{axis}"], "r--", label="b")
        a.plot(t, ts[f"bhat_{axis}"], "b-", label="b_hat")
        a.set_ylabel(f"{axis} [{unit}]")
        a.grid(True)
        a.legend(loc="best")
    axes[0].set_title("Fig. 4: disturbances and their estimates" + suffix)
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(paths[3], dpi=120)
    plt.close(fig)
    return paths
