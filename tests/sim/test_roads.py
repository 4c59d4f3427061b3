"""Road layouts: our primitives, the MapData and highway-env's lanes are the same geometry."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.backends.highway import to_highway_lane
from sim.roads import (
    Arc,
    LaneKind,
    LineKind,
    Section,
    Straight,
    corridor,
    four_way_junction,
    highway_with_exit,
    highway_with_merge,
)
from sim.route import Leg, build_route, lane_path
from sim.types import Command


@settings(max_examples=40, deadline=None)
@given(
    st.floats(-50, 50),
    st.floats(-50, 50),
    st.floats(-np.pi, np.pi),
    st.floats(20, 300),
    st.floats(0.2, 1.5),
    st.sampled_from([-1.0, 1.0]),
    st.floats(-4, 4),
)
def test_highway_env_lanes_match_our_primitives(x, y, heading, radius, angle, sign, d):
    from sim.roads import LaneSpec

    for shape in (Straight((x, y), heading, radius), Arc((x, y), heading, radius, sign * angle)):
        lane = to_highway_lane(LaneSpec("a", "b", 0, shape))
        assert lane.length == pytest.approx(shape.length)
        s = np.linspace(0, shape.length, 7)
        ours = shape.position(s, d)
        theirs = np.array([lane.position(si, d) for si in s])
        assert ours == pytest.approx(theirs, abs=1e-9)
        # The wrapped difference of the headings: a mirrored or negated heading shows, a 2 pi turn does not.
        turn = shape.heading_at(s) - np.array([lane.heading_at(si) for si in s])
        assert np.angle(np.exp(1j * turn)) == pytest.approx(np.zeros_like(s), abs=1e-9)


def test_arc_offset_and_reverse_are_consistent():
    arc = Arc((0.0, 0.0), 0.0, 50.0, np.pi / 2)
    assert arc.position(np.array([arc.length]))[0] == pytest.approx([50.0, 50.0])
    inner = arc.offset(2.0)
    assert inner.radius == pytest.approx(48.0)
    back = arc.reversed()
    assert back.position(np.array([back.length]))[0] == pytest.approx([0.0, 0.0], abs=1e-9)


def test_two_way_corridor_markings():
    layout = corridor("t", (Section(100.0),), lanes_forward=2, lanes_backward=1, parking_right=True)
    m = layout.map_data()
    kinds = sorted(p.kind for p in m.polylines)
    assert kinds.count(LineKind.CENTERLINE) == 4
    assert kinds.count(LineKind.CENTRE_YELLOW) == 1
    assert kinds.count(LineKind.DIVIDER_DASHED) == 1  # between the two forward lanes
    assert kinds.count(LineKind.DIVIDER_SOLID) == 1  # edge of the parking lane
    assert kinds.count(LineKind.ROAD_BOUNDARY) == 2
    yellow = m.polylines_of(LineKind.CENTRE_YELLOW)[0]
    assert yellow[:, 1] == pytest.approx(np.zeros(len(yellow)))
    assert m.lanes[m.lane_index[("c0", "c1", 2)]].kind == LaneKind.PARKING
    lanes = m.lanes_at(np.array([[50.0, -1.75], [50.0, 1.75], [50.0, -11.0]]))
    assert lanes[0] == [m.lane_index[("c0", "c1", 0)]]
    assert lanes[1] == [m.lane_index[("c1~", "c0~", 0)]]
    assert lanes[2] == []


def test_junction_turn_commands_and_successors():
    m = four_way_junction("j", lanes=1).map_data()
    route = build_route(
        m, "r", lane_path(m, [("o3", "i3", 0), ("i3", "i2~", 0), ("i2~", "o2~", 0)], 50.0, 40.0)
    )
    assert Command.LEFT in set(route.commands.tolist())
    right = build_route(
        m, "r", lane_path(m, [("o3", "i3", 0), ("i3", "i0~", 0), ("i0~", "o0~", 0)], 50.0, 40.0)
    )
    assert Command.RIGHT in set(right.commands.tolist())
    incoming = m.lanes[m.lane_index[("o3", "i3", 0)]]
    assert len(incoming.successors) == 3
    # The route is continuous at 1 m spacing.
    steps = np.linalg.norm(np.diff(route.waypoints, axis=0), axis=1)
    assert steps.max() == pytest.approx(1.0, abs=0.01)


def test_lane_change_route_moves_one_lane_over():
    m = corridor("t", (Section(200.0),), lanes_forward=3).map_data()
    legs = [Leg(m.lane_index[("c0", "c1", 0)], 0.0, 50.0), Leg(m.lane_index[("c0", "c1", 1)], 0.0, 150.0)]
    route = build_route(m, "r", legs)
    assert route.waypoints[0, 1] == pytest.approx(-1.75)
    assert route.waypoints[-1, 1] == pytest.approx(-5.25)
    assert Command.CHANGE_LANE_RIGHT in set(route.commands.tolist())
    assert route.length == pytest.approx(150.0, abs=1.0)


def test_exit_and_merge_layouts_connect():
    ex = highway_with_exit("e", 150.0, 100.0, lanes=3).map_data()
    decel = ex.lanes[ex.lane_index[("c1", "c2", 3)]]
    assert [ex.lanes[s].key for s in decel.successors] == [("c2", "x1", 3)]
    mg = highway_with_merge("m", 100.0, 80.0, 100.0, lanes=2).map_data()
    ramp = mg.lanes[mg.lane_index[("r0", "r1", 0)]]
    assert [mg.lanes[s].key for s in ramp.successors] == [("r1", "c2", 2)]


def test_route_targets_are_downsampled_as_the_leaderboard_does():
    m = four_way_junction("j", lanes=1).map_data()
    route = build_route(
        m, "r", lane_path(m, [("o3", "i3", 0), ("i3", "i2~", 0), ("i2~", "o2~", 0)], 50.0, 40.0)
    )
    commands = route.commands
    kept = route.target_indices
    # A brute-force reading of downsample_route(plan, 50): a point is kept where the command changes,
    # at the end, or once more than 50 m have passed since the last kept point.
    expected = [0]
    for i in range(1, len(commands)):
        gap = route.stations[i - 1] - route.stations[expected[-1]]
        if commands[i] != commands[i - 1] or gap > 50.0 or i == len(commands) - 1:
            expected.append(i)
    assert kept.tolist() == expected
    turn = int(np.flatnonzero(commands == Command.LEFT)[0])
    assert turn in kept


def test_route_target_is_the_next_kept_point_beyond_4_m():
    m = corridor("t", (Section(300.0),), lanes_forward=1).map_data()
    route = build_route(m, "r", lane_path(m, [("c0", "c1", 0)], 0.0, 300.0))
    kept = route.target_indices
    assert len(kept) > 3 and np.diff(route.stations[kept]).max() <= 52.0
    ego = route.waypoints[kept[1]] - np.array([3.0, 0.0])  # 3 m short of a kept point: it is reached
    index = route.nearest_index(ego)
    target, command = route.target_and_command(ego, 0.0, index)
    assert target == pytest.approx(route.waypoints[kept[2]] - ego)
    assert command == Command.LANE_FOLLOW
    ego = route.waypoints[kept[1]] - np.array([10.0, 0.0])
    target, _ = route.target_and_command(ego, 0.0, route.nearest_index(ego))
    assert target == pytest.approx(route.waypoints[kept[1]] - ego)
