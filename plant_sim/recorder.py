"""What the SITL vehicle records of a run: ``timeseries.csv`` (a row per control tick),
``vehicle.tlog`` (every MAVLink frame sent and every frame received that passed its CRC) and,
on zenoh, the simulator's truth (``vessel/N/sim/``)."""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from pathlib import Path

from plant_sim.truth import SimTruthPublisher
from protocol.tlog import TlogWriter
from service.record.timeseries import (
    COLUMNS,
    DISTURBANCE_COLUMNS,
    STATE_COLUMNS,
    TAU_COLUMNS,
    TimeseriesWriter,
)
from service.telemetry.session import SessionSettings

__all__ = ["VehicleRecord"]

log = logging.getLogger("plant_sim")


class VehicleRecord:
    """The SITL vehicle's outputs, each optional.

    Parameters
    ----------
    out_dir : Path or None
        Where ``timeseries.csv`` and ``vehicle.tlog`` go (created); None: neither.
    telemetry : SessionSettings or None
        The zenoh session the truth is published on; None: not published.
    sysid : int
        The vehicle's MAVLink system id (the truth's key, ``vessel/<sysid>/sim/``).
    decimation : int
        Publish the truth every N-th row.
    """

    def __init__(
        self,
        out_dir: Path | None,
        telemetry: SessionSettings | None,
        sysid: int,
        decimation: int = 1,
        columns: tuple[str, ...] = COLUMNS,
    ) -> None:
        self.writer: TimeseriesWriter | None = None
        self.tlog: TlogWriter | None = None
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
            self.writer = TimeseriesWriter(out_dir / "timeseries.csv", columns=columns)
            self.tlog = TlogWriter(out_dir / "vehicle.tlog")
        self.truth: SimTruthPublisher | None = None
        if telemetry is not None:
            self.truth = SimTruthPublisher(
                sysid, settings=telemetry, decimation=decimation, on_problem=log.warning
            ).start()

    @property
    def row_sink(self) -> Callable[[Sequence[float]], None] | None:
        """What takes the vessel's rows, or None when nothing records them."""
        return self._on_row if (self.writer or self.truth) else None

    def _on_row(self, row: Sequence[float]) -> None:
        """One control tick's record: to the CSV and, on zenoh, the truth."""
        if self.writer is not None:
            self.writer.write_row(row)
        if self.truth is not None:
            self.truth.publish(
                row[0], row[STATE_COLUMNS], row[DISTURBANCE_COLUMNS], tau_applied=row[TAU_COLUMNS]
            )

    def close_truth(self) -> None:
        """Stop publishing (before the figures are written: its thread is joined)."""
        if self.truth is not None:
            self.truth.close()

    def close(self) -> None:
        """Flush and close the files (idempotent with `close_truth`)."""
        self.close_truth()
        if self.writer is not None:
            self.writer.close()
        if self.tlog is not None:
            self.tlog.close()
