"""Where one local frame's origin lies in another's: ArduPilot's flat earth.

An autopilot's local frame (ArduPilot's EKF) starts where the boat was at its first GPS fix; the
reference starts at the guidance file's ``simulation.origin``. ArduPilot's SITL turns the
physics' NED into GPS with the same flat earth (``Location::get_distance_NE``), so the offset
below maps one frame onto the other exactly in the SITL and to centimetres over a lake.
"""

from __future__ import annotations

import math

__all__ = ["DEG_TO_E7", "LOCATION_SCALING_FACTOR", "ne_offset"]

LOCATION_SCALING_FACTOR = 0.011131884502145034  # [m per 1e-7 deg] ArduPilot (AP_Common/Location)
DEG_TO_E7 = 1.0e7  # [1e-7 deg / deg]


def ne_offset(origin: tuple[float, float], point: tuple[float, float]) -> tuple[float, float]:
    """[m] north, east of ``point`` from ``origin`` (both [deg] latitude, longitude), as
    ArduPilot's ``Location::get_distance_NE`` computes it (flat earth, its radius; longitude
    scaled by the cosine of the mean latitude)."""
    dlat = (point[0] - origin[0]) * DEG_TO_E7
    dlon = (point[1] - origin[1] + 180.0) % 360.0 - 180.0
    scale = max(math.cos(math.radians(0.5 * (origin[0] + point[0]))), 0.01)
    return dlat * LOCATION_SCALING_FACTOR, dlon * DEG_TO_E7 * LOCATION_SCALING_FACTOR * scale
