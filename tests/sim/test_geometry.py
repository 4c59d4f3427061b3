"""Geometry against shapely as an independent reference."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import Point, Polygon

from sim.geometry import (
    box_corners,
    boxes_overlap,
    local_to_world,
    points_in_polygon,
    resample_polyline,
    world_to_local,
)

box = st.tuples(
    st.floats(-10, 10), st.floats(-10, 10), st.floats(-np.pi, np.pi), st.floats(0.3, 8), st.floats(0.3, 4)
)


@settings(max_examples=200, deadline=None)
@given(box, box)
def test_box_overlap_matches_shapely(a, b):
    ca = box_corners(np.array([a[:2]]), np.array([a[2]]), np.array([a[3]]), np.array([a[4]]))[0]
    cb = box_corners(np.array([b[:2]]), np.array([b[2]]), np.array([b[3]]), np.array([b[4]]))
    pa, pb = Polygon(ca), Polygon(cb[0])
    distance = pa.distance(pb)
    if distance > 1e-6 or pa.intersection(pb).area > 1e-6:
        assert bool(boxes_overlap(ca, cb)[0]) == pa.intersects(pb)


def test_box_corners_area_and_centre():
    corners = box_corners(np.array([[3.0, -2.0]]), np.array([0.7]), np.array([4.0]), np.array([2.0]))[0]
    assert Polygon(corners).area == pytest.approx(8.0)
    assert corners.mean(axis=0) == pytest.approx([3.0, -2.0])


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5)), min_size=1, max_size=20))
def test_points_in_polygon_matches_shapely(points):
    polygon = np.array([[0.0, 0.0], [4.0, 0.5], [3.0, 3.0], [1.0, 4.0], [-1.0, 2.0]])
    pts = np.array(points)
    ours = points_in_polygon(pts, polygon)
    shape = Polygon(polygon)
    for p, inside in zip(pts, ours, strict=True):
        if shape.exterior.distance(Point(p)) > 1e-6:
            assert inside == shape.contains(Point(p))


@settings(max_examples=50, deadline=None)
@given(st.floats(-100, 100), st.floats(-100, 100), st.floats(-np.pi, np.pi))
def test_frames_round_trip(x, y, yaw):
    pts = np.array([[1.0, 2.0], [-3.0, 0.5]])
    assert local_to_world(world_to_local(pts, x, y, yaw), x, y, yaw) == pytest.approx(pts)


def test_resample_keeps_length_and_spacing():
    line = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 5.5]])
    out = resample_polyline(line, 1.0)
    steps = np.linalg.norm(np.diff(out, axis=0), axis=1)
    assert steps.sum() == pytest.approx(15.5)
    assert steps[:-1] == pytest.approx(np.ones(len(steps) - 1), abs=0.3)
    assert out[-1] == pytest.approx([10.0, 5.5])
