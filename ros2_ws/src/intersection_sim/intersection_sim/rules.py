"""The motion and contact rules as array functions, shared by the engine and the bag tools.

Every function works on numpy arrays (any shape that broadcasts), so the engine calls it for
``B`` scenarios at once and the bag replay and the reward recomputed from bags call it for
one. The driver model (IDM, yield trigger) is in :mod:`intersection_sim.behavior`, the
outcome and the reward terms in :mod:`intersection_sim.reward`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from intersection_sim.geometry import FloatArray, bounding_reach, box_corners, boxes_overlap


def integrate(s: FloatArray, v: FloatArray, a: FloatArray,
              h: float) -> tuple[FloatArray, FloatArray]:
    """Exact constant-acceleration step of length ``h`` that stops at zero speed.

    Args:
        s: m, arc lengths.
        v: m/s, speeds (not negative).
        a: m/s^2, accelerations.
        h: s, step length.

    Returns:
        the arc lengths and speeds after the step; a vehicle that would reverse stops where
        its speed reaches zero.
    """
    v_end = v + a * h
    # -v / a is only used where a < 0; elsewhere (a = 0, or a subnormal) it may divide by
    # zero or overflow, harmlessly.
    with np.errstate(divide='ignore', invalid='ignore', over='ignore'):
        t = np.where(v_end < 0.0, np.where(a < 0.0, -v / a, 0.0), h)
    return s + v * t + 0.5 * a * t * t, np.maximum(v_end, 0.0)


def advance_ego(s: FloatArray, v: FloatArray, a_cmd: FloatArray, dt: float,
                substeps: int) -> tuple[list[FloatArray], list[FloatArray], FloatArray]:
    """Move the ego through one decision period of ``substeps`` :func:`integrate` calls.

    Args:
        s: m, the ego's arc lengths on its path.
        v: m/s, its speeds.
        a_cmd: m/s^2, the commands, already clipped to the action range.
        dt: s, the decision period.
        substeps: integration sub-steps per period.

    Returns:
        the arc lengths and speeds at the start of every sub-step followed by the end of the
        period (``substeps + 1`` entries each), and the mean acceleration over the period.
    """
    h = dt / substeps
    ss, vs = [s], [v]
    for _ in range(substeps):
        s, v = integrate(s, v, a_cmd, h)
        ss.append(s)
        vs.append(v)
    return ss, vs, (vs[-1] - vs[0]) / dt


def abs_jerk(a: Any, a_prev: Any, dt: float) -> Any:
    """m/s^3, the magnitude of the change of acceleration over one decision period ``dt``."""
    return np.abs(a - a_prev) / dt


EXIT_MARGIN = 0.5   # m, a zone ending this close to the end of the ego path runs to its exit


def shares_ego_exit(z_ego_out: Any, ego_path_length: Any) -> Any:
    """Whether a vehicle's conflict zone with the ego runs on to the ego's exit lane.

    Such a vehicle (a right turner, or a left turner of another arm) drives on the ego's
    exit after the zone, so once the ego has merged it is that vehicle's leader.

    Args:
        z_ego_out: m, the zone's exit on the ego path (NaN without a zone: False).
        ego_path_length: m, length of the ego path.
    """
    return z_ego_out >= ego_path_length - EXIT_MARGIN


def ego_on_merged_path(ego_s: Any, ego_front: Any, shares_exit: Any, z_ego_in: Any,
                       z_veh_in: Any) -> tuple[Any, Any]:
    """Whether the ego has merged onto a vehicle's path, and where it stands on it.

    The ego has merged when the vehicle :func:`shares_ego_exit` and the ego's front is past
    the zone entry; it then stands at ``z_veh_in + (ego_s - z_ego_in)`` along the vehicle's
    own path (the engine makes it that vehicle's leader; the bag replay asks whether a
    logged vehicle may have followed the logged ego).

    Args:
        ego_s: m, the ego's arc length (its centre).
        ego_front: m, arc length of the ego's front.
        shares_exit: :func:`shares_ego_exit` of each vehicle's zone.
        z_ego_in: m, the zone's entry on the ego path.
        z_veh_in: m, the zone's entry on the vehicle's path.

    Returns:
        ``merged`` (bool) and ``ego_on_path`` (m along the vehicle's path), broadcast.
    """
    return shares_exit & (ego_front > z_ego_in), z_veh_in + (ego_s - z_ego_in)


def time_to_collision(ego_x: FloatArray, ego_y: FloatArray, ego_v: FloatArray,
                      ego_cos: FloatArray, ego_sin: FloatArray, ego_width: Any,
                      x: FloatArray, y: FloatArray, v: FloatArray, cos: FloatArray,
                      sin: FloatArray, width: FloatArray, margin: float) -> FloatArray:
    """Constant-velocity time until the centres come within ``(w1 + w2) / 2 + margin``.

    Ego arrays have shape ``(B,)``, vehicle arrays ``(B, N)``; headings come as their cosine
    and sine. Returns ``(B, N)`` times: ``inf`` when the discs do not meet, 0 when they
    already overlap.
    """
    radius = 0.5 * (ego_width + width) + margin
    px, py = x - ego_x[:, None], y - ego_y[:, None]
    vx = v * cos - ego_v[:, None] * ego_cos[:, None]
    vy = v * sin - ego_v[:, None] * ego_sin[:, None]
    c = px * px + py * py - radius * radius
    a = vx * vx + vy * vy
    b = 2.0 * (px * vx + py * vy)
    disc = b * b - 4.0 * a * c
    with np.errstate(divide='ignore', invalid='ignore'):
        hit = (-b - np.sqrt(disc)) / (2.0 * a)
    return np.asarray(np.where(c <= 0.0, 0.0,
                               np.where((a < 1e-12) | (b >= 0.0) | (disc < 0.0), np.inf, hit)),
                      dtype=np.float64)


def min_time_to_collision(ego_x: FloatArray, ego_y: FloatArray, ego_v: FloatArray,
                          ego_cos: FloatArray, ego_sin: FloatArray, ego_width: Any,
                          x: FloatArray, y: FloatArray, v: FloatArray, cos: FloatArray,
                          sin: FloatArray, width: FloatArray, present: np.ndarray,
                          margin: float) -> FloatArray:
    """Smallest :func:`time_to_collision` over the ``present`` vehicles, ``(B,)`` (inf: none)."""
    ttc = time_to_collision(ego_x, ego_y, ego_v, ego_cos, ego_sin, ego_width, x, y, v, cos,
                            sin, width, margin)
    return np.asarray(np.where(present, ttc, np.inf).min(axis=1, initial=np.inf),
                      dtype=np.float64)


def collisions(ego_x: FloatArray, ego_y: FloatArray, ego_yaw: FloatArray, ego_length: Any,
               ego_width: Any, x: FloatArray, y: FloatArray, yaw: FloatArray,
               length: FloatArray, width: FloatArray, present: np.ndarray) -> np.ndarray:
    """Whether the ego's oriented box overlaps any ``present`` vehicle's, ``(B,)`` booleans.

    Ego arrays have shape ``(B,)`` (size: scalars or ``(B,)``), vehicle arrays ``(B, N)``.
    Pairs farther apart than :func:`geometry.bounding_reach` on an axis are ruled out at
    once; the few others get the separating-axis test of :func:`geometry.boxes_overlap`.
    Boxes that only touch do not collide.
    """
    e_len = np.asarray(ego_length, dtype=np.float64)
    e_wid = np.asarray(ego_width, dtype=np.float64)
    reach = bounding_reach(e_len[..., None], e_wid[..., None], length, width)
    near = (present & ~(np.abs(ego_x[:, None] - x) > reach)
            & ~(np.abs(ego_y[:, None] - y) > reach))
    collided = np.zeros(len(ego_x), dtype=bool)
    for r, i in zip(*np.nonzero(near), strict=True):
        if collided[r]:
            continue
        ego = box_corners(float(ego_x[r]), float(ego_y[r]), float(ego_yaw[r]),
                          float(e_len if e_len.ndim == 0 else e_len[r]),
                          float(e_wid if e_wid.ndim == 0 else e_wid[r]))
        other = box_corners(float(x[r, i]), float(y[r, i]), float(yaw[r, i]),
                            float(length[r, i]), float(width[r, i]))
        collided[r] = boxes_overlap(ego, other)
    return collided
