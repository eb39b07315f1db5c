"""The run record: one row per control tick, its CSV form and its summary.

Written by the in-process simulator, the SITL vehicle and the telemetry recorder alike, and read
by the figures and the summary, so all three produce the same outputs.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from protocol.types import wrap_angle
from service.config.arguments import UsageError

COLUMNS: tuple[str, ...] = (
    "t",
    "x", "y", "psi", "u", "v", "r",
    "x_d", "y_d", "psi_d",
    "tau_surge", "tau_sway", "tau_yaw",
    "b_surge", "b_sway", "b_yaw",
    "bhat_surge", "bhat_sway", "bhat_yaw",
)  # fmt: skip
"""CSV header, SI units: s; m, m, rad (psi not wrapped); m/s, m/s, rad/s; N, N, N m."""

NAN3 = (math.nan, math.nan, math.nan)  # a triple the row's source does not know

ESTIMATION_COLUMNS: tuple[str, ...] = (
    "x_m", "y_m", "psi_m",
    "x_hat", "y_hat", "psi_hat", "u_hat", "v_hat", "r_hat",
)  # fmt: skip
"""Extra columns of a run with a state estimator: the newest measurement of the pose that came
in for the tick (NaN where none did; m, m, rad) and the estimate the tick used (as the state)."""


def row(
    *,
    t: float,
    state: Sequence[float],
    reference: Sequence[float] = NAN3,
    tau: Sequence[float],
    b: Sequence[float] = NAN3,
    b_hat: Sequence[float] = NAN3,
) -> tuple[float, ...]:
    """One row of :data:`COLUMNS`, by name: ``t`` [s]; ``state`` (x, y, psi, u, v, r);
    ``reference`` (x_d, y_d, psi_d); ``tau`` the applied force; ``b`` the true disturbance;
    ``b_hat`` its estimate (NaN where the writer does not know one)."""
    return (t, *state, *reference, *tau, *b, *b_hat)


COLUMN_INDEX = {name: i for i, name in enumerate(COLUMNS)}
STATE_COLUMNS = slice(COLUMN_INDEX["x"], COLUMN_INDEX["r"] + 1)  # x, y, psi, u, v, r
TAU_COLUMNS = slice(COLUMN_INDEX["tau_surge"], COLUMN_INDEX["tau_yaw"] + 1)  # applied force
DISTURBANCE_COLUMNS = slice(COLUMN_INDEX["b_surge"], COLUMN_INDEX["b_yaw"] + 1)  # true b

POSITION_TOLERANCE = 0.05  # [m] for the summary's convergence time
AXES = ("surge", "sway", "yaw")
GAP_MIN = 0.1  # [s] ticks without a pose measured for this long at least are a gap (summary)


class TimeseriesError(UsageError, ValueError):
    """A recording cannot be read (names the file and what is wrong)."""


@dataclass
class Timeseries:
    """Rows of :data:`COLUMNS` (plus optional extra columns at the end)."""

    data: np.ndarray  # (n, len(columns))
    columns: tuple[str, ...] = COLUMNS

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[:, self.columns.index(name)]

    def __len__(self) -> int:
        return int(self.data.shape[0])

    def write_csv(self, path: Path) -> None:
        """Write with the exact header and full float precision."""
        with path.open("w", newline="", encoding="utf-8") as fh:
            fh.write(",".join(self.columns) + "\n")
            np.savetxt(fh, self.data, delimiter=",", fmt="%.12g")

    @classmethod
    def read_csv(cls, path: Path) -> Timeseries:
        """Read a recording; its first columns must be :data:`COLUMNS`."""
        try:
            with path.open(newline="", encoding="utf-8") as fh:
                header = next(csv.reader(fh), None)
        except FileNotFoundError:
            raise TimeseriesError(f"{path}: file not found") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise TimeseriesError(f"{path}: cannot read: {exc}") from None
        if header is None or tuple(header[: len(COLUMNS)]) != COLUMNS:
            raise TimeseriesError(
                f"{path}: header must start with {','.join(COLUMNS[:4])},... (timeseries.csv)"
            )
        try:
            data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
        except ValueError as exc:
            raise TimeseriesError(f"{path}: bad row: {exc}") from None
        if data.size == 0:
            data = np.empty((0, len(header)))
        if data.shape[1] != len(header):
            raise TimeseriesError(f"{path}: rows have {data.shape[1]} values, header {len(header)}")
        return cls(data, tuple(header))


class TimeseriesWriter:
    """Append rows to a timeseries CSV as they happen, so a stop at any moment leaves a file
    that parses: the header is written at once, each row is one complete line, and the buffer
    is flushed every ``flush_every`` rows and on :meth:`flush` / :meth:`close`.
    """

    def __init__(
        self, path: Path, columns: Sequence[str] = COLUMNS, flush_every: int = 200
    ) -> None:
        self.path = path
        self.columns = tuple(columns)
        self._fh = path.open("w", encoding="utf-8", newline="")
        self._fh.write(",".join(self.columns) + "\n")
        self._fh.flush()
        self._pending = 0
        self._flush_every = flush_every
        self._format = ",".join(["%.12g"] * len(self.columns)) + "\n"
        self.rows = 0

    def write_row(self, values: Sequence[float]) -> None:
        """Write one row (as many values as columns)."""
        if len(values) != len(self.columns):
            raise ValueError(f"row has {len(values)} values, expected {len(self.columns)}")
        self._fh.write(self._format % tuple(values))
        self.rows += 1
        self._pending += 1
        if self._pending >= self._flush_every:
            self.flush()

    def flush(self) -> None:
        """Push buffered rows to the file."""
        if not self._fh.closed:
            self._fh.flush()
        self._pending = 0

    def close(self) -> None:
        """Flush and close (idempotent)."""
        if not self._fh.closed:
            self._fh.flush()
            self._fh.close()

    def __enter__(self) -> TimeseriesWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def tracking_errors(ts: Timeseries) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``x - x_d``, ``y - y_d`` and the wrapped heading error."""
    return ts["x"] - ts["x_d"], ts["y"] - ts["y_d"], wrap_angle(ts["psi"] - ts["psi_d"])


def settling_time(t: np.ndarray, position_error: np.ndarray, tol: float) -> float | None:
    """Time after which the position error stays below ``tol`` (None if it never does)."""
    above = np.nonzero(position_error >= tol)[0]
    if above.size == 0:
        return float(t[0]) if t.size else None
    last = int(above[-1])
    return None if last + 1 >= t.size else float(t[last + 1])


def rms(x: np.ndarray) -> float | None:
    """Root mean square of ``x``, None over no samples (a run shorter than its window)."""
    return float(np.sqrt(np.mean(x * x))) if x.size else None


def summary(
    ts: Timeseries,
    steady_window: Sequence[float] = (200.0, 400.0),
    observer_after: float = 50.0,
) -> dict[str, Any]:
    """Convergence, steady tracking, effort and observer figures of a run."""
    t = ts["t"]
    ex, ey, epsi = tracking_errors(ts)
    pos = np.hypot(ex, ey)
    lo, hi = steady_window
    w = (t >= lo) & (t <= hi)
    obs = t >= observer_after
    tau = np.column_stack([ts[f"tau_{axis}"] for axis in AXES])
    out: dict[str, Any] = {
        "ticks": len(ts),
        "duration_s": float(t[-1] - t[0]) if len(ts) else 0.0,
        "settling_time_5cm_s": settling_time(t, pos, POSITION_TOLERANCE),
        "steady_window_s": [lo, hi],
        "steady_rms": {
            "x_e_m": rms(ex[w]),
            "y_e_m": rms(ey[w]),
            "psi_e_rad": rms(epsi[w]),
            "position_m": rms(pos[w]),
        },
        "steady_max_position_error_m": float(pos[w].max()) if w.any() else None,
        "max_abs_tau": {
            axis: float(np.max(np.abs(ts[f"tau_{axis}"]))) if len(ts) else None for axis in AXES
        },
        # What thrusters must follow: the RMS change of the force from one tick to the next.
        "steady_tau_change_rms": {axis: rms(np.diff(tau[w, i])) for i, axis in enumerate(AXES)},
        "observer_after_s": observer_after,
        "observer_rms_error": {
            axis: rms(ts[f"b_{axis}"][obs] - ts[f"bhat_{axis}"][obs]) for axis in AXES
        },
    }
    if "x_hat" in ts.columns:
        e = {q: ts[f"{q}_hat"][w] - ts[q][w] for q in ("x", "y", "psi", "u", "v", "r")}
        out["steady_estimate_rms_error"] = {
            "position_m": rms(np.hypot(e["x"], e["y"])),
            "psi_rad": rms(wrap_angle(e["psi"])),
            **{
                f"{q}_{unit}": rms(e[q]) for q, unit in (("u", "m_s"), ("v", "m_s"), ("r", "rad_s"))
            },
        }
        out["measurement_gaps"] = measurement_gaps(ts, pos)
    return out


def measurement_gaps(ts: Timeseries, position_error: np.ndarray) -> dict[str, Any]:
    """The runs of ticks without a position measured (``x_m`` NaN) for `GAP_MIN` or longer
    after the first measurement (occlusions, dropouts): how many, the longest, and the largest
    estimate and tracking errors within them (to the first tick measured again)."""
    t = ts["t"]
    measured = np.isfinite(ts["x_m"])
    first = int(np.argmax(measured)) if measured.any() else len(t)
    edges = np.diff(np.concatenate(([0], (~measured[first:]).astype(np.int8), [0])))
    starts, ends = np.nonzero(edges == 1)[0] + first, np.nonzero(edges == -1)[0] + first
    period = float(np.median(np.diff(t))) if len(t) > 1 else math.inf
    gaps = [(a, b) for a, b in zip(starts, ends, strict=True) if (b - a) * period >= GAP_MIN]
    estimate = np.hypot(ts["x_hat"] - ts["x"], ts["y_hat"] - ts["y"])
    inside = [slice(a, min(b + 1, len(t))) for a, b in gaps]
    return {
        "count": len(gaps),
        "longest_s": max((float(b - a) * period for a, b in gaps), default=None),
        "max_estimate_error_m": max((float(estimate[s].max()) for s in inside), default=None),
        "max_position_error_m": max((float(position_error[s].max()) for s in inside), default=None),
    }


def write_summary(summary_: dict[str, Any], path: Path) -> None:
    """Write the summary as JSON (NaN-free: missing figures are null)."""

    def clean(x: Any) -> Any:
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, list):
            return [clean(v) for v in x]
        return x

    path.write_text(json.dumps(clean(summary_), indent=2) + "\n", encoding="utf-8")


def format_summary(s: dict[str, Any]) -> str:
    """A few human-readable lines of a summary (missing figures read ``n/a``)."""

    def f(x: float | None, spec: str, unit: str, scale: float = 1.0) -> str:
        return "n/a" if x is None else f"{scale * x:{spec}} {unit}"

    settle = s["settling_time_5cm_s"]
    rms = s["steady_rms"]
    tau = s["max_abs_tau"]
    obs = s["observer_rms_error"]
    chatter = s.get("steady_tau_change_rms", dict.fromkeys(AXES))
    est = s.get("steady_estimate_rms_error")
    gaps = s.get("measurement_gaps")
    lo, hi = s["steady_window_s"]
    return "\n".join(
        [
            "position error below 5 cm from: "
            + ("never" if settle is None else f(settle, ".2f", "s")),
            f"steady RMS ({lo:g}-{hi:g} s): x_e {f(rms['x_e_m'], '.2f', 'mm', 1e3)}, "
            f"y_e {f(rms['y_e_m'], '.2f', 'mm', 1e3)}, psi_e {f(rms['psi_e_rad'], '.2e', 'rad')}, "
            f"position {f(rms['position_m'], '.2f', 'mm', 1e3)}",
            f"max |tau|: surge {f(tau['surge'], '.2f', 'N')}, sway {f(tau['sway'], '.2f', 'N')}, "
            f"yaw {f(tau['yaw'], '.2f', 'N m')}",
            f"observer RMS error after {s['observer_after_s']:g} s: "
            f"surge {f(obs['surge'], '.3f', 'N')}, sway {f(obs['sway'], '.3f', 'N')}, "
            f"yaw {f(obs['yaw'], '.3f', 'N m')}",
            f"steady RMS change of tau per tick: surge {f(chatter['surge'], '.3f', 'N')}, "
            f"sway {f(chatter['sway'], '.3f', 'N')}, yaw {f(chatter['yaw'], '.3f', 'N m')}",
        ]
        + (
            [
                f"steady estimate RMS error: position {f(est['position_m'], '.2f', 'mm', 1e3)}, "
                f"psi {f(est['psi_rad'], '.2e', 'rad')}, u {f(est['u_m_s'], '.1f', 'mm/s', 1e3)}, "
                f"v {f(est['v_m_s'], '.1f', 'mm/s', 1e3)}, r {f(est['r_rad_s'], '.2e', 'rad/s')}"
            ]
            if est
            else []
        )
        + (
            [
                f"pose measurement gaps of {GAP_MIN:g} s or more: {gaps['count']}, longest "
                f"{f(gaps['longest_s'], '.2f', 's')}; within them estimate error up to "
                f"{f(gaps['max_estimate_error_m'], '.2f', 'mm', 1e3)}, position error up to "
                f"{f(gaps['max_position_error_m'], '.2f', 'mm', 1e3)}"
            ]
            if gaps
            else []
        )
    )
