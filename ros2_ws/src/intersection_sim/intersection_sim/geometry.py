"""Plane geometry: polyline paths with arc-length lookup and oriented-box overlap."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Path:
    """A planar path sampled as a dense polyline, parameterised by arc length.

    Attributes:
        points: (N, 2) vertices in metres, map frame.
        s: (N,) cumulative arc length at each vertex, s[0] == 0.
        yaw: (N,) heading of the segment leaving each vertex (last one repeats), rad.
    """

    points: FloatArray
    s: FloatArray
    yaw: FloatArray

    @classmethod
    def from_points(cls, points: FloatArray) -> Path:
        """Build a path from vertices, dropping repeated points."""
        pts = np.asarray(points, dtype=np.float64)
        keep = np.ones(len(pts), dtype=bool)
        keep[1:] = np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9
        pts = pts[keep]
        if len(pts) < 2:
            raise ValueError('a path needs at least two distinct points')
        seg = np.diff(pts, axis=0)
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
        yaw_seg = np.arctan2(seg[:, 1], seg[:, 0])
        yaw = np.concatenate([yaw_seg, yaw_seg[-1:]])
        return cls(points=pts, s=s, yaw=yaw)

    @property
    def length(self) -> float:
        """Total arc length in metres."""
        return float(self.s[-1])

    def pose(self, s: FloatArray | float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Position and heading at arc length ``s`` (clamped to the path, vectorised).

        Returns:
            x, y, yaw arrays of the broadcast shape of ``s``.
        """
        x, y, yaw, _ = self.pose_index(s)
        return x, y, yaw

    def pose_index(self, s: FloatArray | float) -> tuple[FloatArray, FloatArray, FloatArray,
                                                         NDArray[np.intp]]:
        """Return :meth:`pose` and the index of the segment each ``s`` falls on.

        ``yaw == self.yaw[index]``, so per-vertex tables (such as cos and sin of the
        heading) can be looked up instead of recomputed.
        """
        # np.minimum/np.maximum rather than np.clip: the same values, less call overhead.
        sq = np.minimum(np.maximum(np.asarray(s, dtype=np.float64), 0.0), self.s[-1])
        idx = np.minimum(np.maximum(np.searchsorted(self.s, sq, side='right') - 1, 0),
                         len(self.s) - 2)
        s0 = self.s[idx]
        ds = self.s[idx + 1] - s0
        t = (sq - s0) / ds
        p0 = self.points[idx]
        p1 = self.points[idx + 1]
        x = p0[..., 0] + t * (p1[..., 0] - p0[..., 0])
        y = p0[..., 1] + t * (p1[..., 1] - p0[..., 1])
        return x, y, self.yaw[idx], idx

    def project(self, xy: FloatArray) -> float:
        """Arc length of the point of the path closest to ``xy``."""
        p = np.asarray(xy, dtype=np.float64)
        a = self.points[:-1]
        d = self.points[1:] - a
        t = np.clip(np.einsum('ij,ij->i', p - a, d) / np.einsum('ij,ij->i', d, d), 0.0, 1.0)
        closest = a + t[:, None] * d
        i = int(np.argmin(np.linalg.norm(closest - p, axis=1)))
        return float(self.s[i] + t[i] * (self.s[i + 1] - self.s[i]))


def box_corners(x: float, y: float, yaw: float, length: float, width: float) -> FloatArray:
    """Corners (4, 2) of an oriented box centred at (x, y), counter-clockwise."""
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = 0.5 * length, 0.5 * width
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    rot = np.array([[c, -s], [s, c]])
    return np.asarray(local @ rot.T + np.array([x, y]), dtype=np.float64)


def bounding_reach(length_a: Any, width_a: Any, length_b: Any, width_b: Any) -> Any:
    """Centre distance per axis beyond which two boxes cannot overlap, whatever their yaw.

    A box reaches at most half its diagonal from its centre along any axis. Works on
    floats and on numpy arrays (broadcast).
    """
    return 0.5 * (np.hypot(length_a, width_a) + np.hypot(length_b, width_b))


def boxes_overlap(a: FloatArray, b: FloatArray) -> bool:
    """Separating-axis test for two convex quadrilaterals given by their corners.

    Boxes that only touch along an edge or a corner do not overlap.
    """
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1)
        for n in normals:
            pa = a @ n
            pb = b @ n
            if pa.max() <= pb.min() or pb.max() <= pa.min():
                return False
    return True


def cubic_bezier(p0: FloatArray, p1: FloatArray, p2: FloatArray, p3: FloatArray,
                 n: int) -> FloatArray:
    """Sample ``n`` points of a cubic Bezier curve, end points included."""
    t = np.linspace(0.0, 1.0, n)[:, None]
    u = 1.0 - t
    return np.asarray(u**3 * p0 + 3 * u**2 * t * p1 + 3 * u * t**2 * p2 + t**3 * p3)
