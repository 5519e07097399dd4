"""Driver models: the Intelligent Driver Model and the paper's yield-to-ego rule."""

from __future__ import annotations

from typing import Any

import numpy as np

from intersection_sim.geometry import FloatArray

MAX_BRAKE = 8.0    # m/s^2, physical braking limit of environmental vehicles


def idm_acceleration(v: FloatArray, v0: FloatArray, gap: FloatArray, dv: FloatArray,
                     a_max: FloatArray, b: FloatArray, s0: FloatArray, headway: FloatArray,
                     delta: float = 4.0) -> FloatArray:
    """IDM acceleration (Treiber et al. 2000), vectorised.

    Args:
        v: own speed, m/s.
        v0: desired speed, m/s.
        gap: bumper-to-bumper gap to the leader, m (``inf`` for a free road).
        dv: approach rate ``v - v_leader``, m/s.
        a_max: maximum acceleration, m/s^2.
        b: comfortable deceleration, m/s^2.
        s0: minimum gap at standstill, m.
        headway: desired time headway, s.
        delta: free-road exponent.

    Returns:
        acceleration, m/s^2, clipped below at ``-MAX_BRAKE``.
    """
    s_star = s0 + np.maximum(0.0, v * headway + v * dv / (2.0 * np.sqrt(a_max * b)))
    free = 1.0 - (np.maximum(v, 0.0) / v0) ** delta
    with np.errstate(divide='ignore', invalid='ignore'):
        inter = np.where(np.isfinite(gap), (s_star / np.maximum(gap, 1e-3)) ** 2, 0.0)
    return np.asarray(np.maximum(a_max * (free - inter), -MAX_BRAKE), dtype=np.float64)


def yield_trigger(ego_front: Any, ego_rear: Any, ego_length: float, ego_in: Any,
                  ego_out: Any, veh_front: FloatArray, veh_in: FloatArray,
                  reaction_distance: FloatArray, fraction: float) -> FloatArray:
    """Apply the paper's rule: yield when most of the ego's body is in the shared zone.

    A vehicle yields when the ego has put more than ``fraction`` of its length into the
    conflict zone and has not cleared it, while the vehicle has not reached the zone and
    is within its reaction distance of it. All arguments broadcast: the engine passes
    ``(B, 1)`` ego values and ``(B, N)`` zones and vehicles.

    Args:
        ego_front, ego_rear: m, the ego's bumpers on its path.
        ego_length: m.
        ego_in, ego_out: m, the conflict zone on the ego's path (NaN: none).
        veh_front: m, the vehicle's front bumper on its path.
        veh_in: m, the zone's entry on the vehicle's path (NaN: none).
        reaction_distance: m, how far before the zone the driver reacts.
        fraction: share of the ego's length inside the zone that triggers.

    Returns:
        boolean array, one entry per vehicle.
    """
    ego_inside = ((ego_front - ego_in) > fraction * ego_length) & (ego_rear < ego_out)
    ahead_of_vehicle = veh_front < veh_in
    within_reach = (veh_in - veh_front) <= reaction_distance
    return np.asarray(ego_inside & ahead_of_vehicle & within_reach)
