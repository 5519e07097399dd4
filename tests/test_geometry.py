"""Geometry: paths and oriented-box overlap with closed-form answers."""

import math

import numpy as np
import pytest

from intersection_sim.geometry import Path, box_corners, boxes_overlap
from intersection_sim.layout import parse_layouts


def test_straight_path_pose_is_linear():
    p = Path.from_points(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]))
    assert p.length == pytest.approx(20.0)
    x, y, yaw = p.pose(np.array([2.5, 15.0]))
    assert x.tolist() == pytest.approx([2.5, 10.0])
    assert y.tolist() == pytest.approx([0.0, 5.0])
    assert yaw.tolist() == pytest.approx([0.0, math.pi / 2])
    assert p.project(np.array([4.0, 3.0])) == pytest.approx(4.0)


def box(x, y, yaw, length=4.0, width=2.0):
    return box_corners(x, y, yaw, length, width)


@pytest.mark.parametrize(('other', 'expected'), [
    (box(3.9, 0.0, 0.0), True),                 # overlapping by 0.1 m along x
    (box(4.1, 0.0, 0.0), False),                # 0.1 m apart
    (box(0.0, 1.9, 0.0), True),                 # side by side, overlapping laterally
    (box(0.0, 2.1, 0.0), False),
    (box(0.0, 0.0, math.pi / 2), True),         # crossing at the centre
    # rotated 45 deg: its corner reaches 2.0 + sqrt(2) * ... along x
    (box(2.0 + 3.0 * math.sqrt(2) / 2 + 0.05, 0.0, math.pi / 4, 3.0, 3.0), False),
    (box(2.0 + 3.0 * math.sqrt(2) / 2 - 0.05, 0.0, math.pi / 4, 3.0, 3.0), True),
])
def test_box_overlap_cases(other, expected):
    ego = box(0.0, 0.0, 0.0)
    assert boxes_overlap(ego, other) is expected
    assert boxes_overlap(other, ego) is expected


def test_touching_boxes_do_not_overlap():
    assert not boxes_overlap(box(0.0, 0.0, 0.0), box(4.0, 0.0, 0.0))


def test_parse_layouts_names_the_unknown_and_the_known():
    assert parse_layouts(' A, C ,') == ('A', 'C')
    with pytest.raises(ValueError, match=r"unknown \['Z'\]; known layouts \['A', 'B', 'C'\]"):
        parse_layouts('A,Z')
    with pytest.raises(ValueError, match=r'unknown \[\]'):
        parse_layouts(' , ')
