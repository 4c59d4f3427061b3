from __future__ import annotations

import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sensor_helpers import car, make_world

from sensors import radar
from sensors.ground import build_ground
from sensors.radar import RADAR_FIELDS, RadarModel, ego_pose_at
from sensors.rig import Rig
from sim.types import ActorKind, EgoState

F = {name: i for i, name in enumerate(RADAR_FIELDS)}


def exact_rig(**model):
    rig = Rig.default()
    settings_ = {"noise": 0.0, "clutter": False, "false_alarms": 0.0, "multipath": False, **model}
    return rig.model_copy(update={"radar_model": rig.radar_model.model_copy(update=settings_)})


def run(rig, world, seed=0, frames=1):
    model = RadarModel(rig, seed)
    ground = build_ground(world.map)
    rng = np.random.default_rng(seed)
    frame = None
    for k in range(frames):
        frame = model.observe(world.ego, world.actors, world.time + 0.1 * k, ground, 0.0, rng)
    return frame


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    st.floats(8, 40),
    st.floats(-12, 12),
    st.floats(-np.pi, np.pi),
    st.floats(-15, 15),
    st.floats(-15, 15),
    st.floats(0, 25),
    st.floats(-0.5, 0.5),
    st.floats(-np.pi, np.pi),
)
def test_radial_velocity_equals_analytic_projection(road, dx, dy, yaw, vx, vy, speed, yaw_rate, ego_yaw):
    # targets ahead (the rig has no rear-facing radar); the ego's heading is random
    ego = EgoState(150.0, -1.75, ego_yaw, speed, yaw_rate=yaw_rate)
    c, s = math.cos(ego_yaw), math.sin(ego_yaw)
    world = make_world(road, [car(7, ego.x + c * dx - s * dy, ego.y + s * dx + c * dy, yaw, (vx, vy))], ego)
    rig = exact_rig()
    frame = run(rig, world)
    assert len(frame.points) > 0
    for p, r in zip(frame.points, frame.radar, strict=True):
        spec = rig.radars[r]
        dt = p[F["time_offset"]]
        x, y, yaw0 = ego_pose_at(ego, dt)
        c, s = math.cos(yaw0), math.sin(yaw0)
        sensor = np.array([x + c * spec.x - s * spec.y, y + s * spec.x + c * spec.y])
        v_ego = np.array([speed - yaw_rate * spec.y, yaw_rate * spec.x])
        v_sensor = np.array([c * v_ego[0] - s * v_ego[1], s * v_ego[0] + c * v_ego[1]])
        # the point, from the current ego frame back into the world
        cn, sn = math.cos(ego.yaw), math.sin(ego.yaw)
        point = np.array([ego.x + cn * p[0] - sn * p[1], ego.y + sn * p[0] + cn * p[1]])
        los = (point - sensor) / np.linalg.norm(point - sensor)
        v_rad = (np.array([vx, vy]) - v_sensor) @ los
        los_ego = np.array([cn * los[0] + sn * los[1], -sn * los[0] + cn * los[1]])
        np.testing.assert_allclose(p[[F["vx"], F["vy"]]], v_rad * los_ego, atol=1e-6)
        np.testing.assert_allclose(
            p[[F["vx_comp"], F["vy_comp"]]], (np.array([vx, vy]) @ los) * los_ego, atol=1e-6
        )
        assert p[F["z"]] == spec.z


def test_static_target_compensated_velocity_is_zero_while_driving_and_turning(road):
    ego = EgoState(150.0, -1.75, 0.2, 12.0, yaw_rate=0.3)
    rows = [car(3, 170.0, 2.0, kind=ActorKind.STATIC), car(4, 160.0, -9.0, kind=ActorKind.CONE)]
    frame = run(Rig.default(), make_world(road, rows, ego), frames=3)
    real = (frame.points[:, F["pdh0"]] == 1) & (frame.points[:, F["invalid_state"]] == 0)
    static = real & ((frame.source == 3) | (frame.source == -1))
    assert (frame.source == 3).sum() > 3 and static.sum() > 20
    comp = np.hypot(frame.points[static, F["vx_comp"]], frame.points[static, F["vy_comp"]])
    assert comp.max() < 0.3
    raw = np.hypot(frame.points[static, F["vx"]], frame.points[static, F["vy"]])
    assert np.median(raw) > 3.0  # the uncompensated Doppler does see the ego's motion


def test_nothing_detected_outside_field_of_view_or_range(road):
    rows = [
        car(i, 150.0 + 12 * math.cos(a), -1.75 + 12 * math.sin(a))
        for i, a in enumerate(np.linspace(0, 6, 12))
    ]
    rows += [car(40, 150.0 + 90.0, -1.75), car(41, 150.0 + 280.0, -5.25)]
    rig = exact_rig(clutter=True, false_alarms=3.0, multipath=True)
    frame = run(rig, make_world(road, rows, EgoState(150.0, -1.75, 0.0, 0.0)), frames=3)
    assert len(frame.points) > 20 and not np.any(frame.source == 41)  # 280 m: beyond every beam
    for p, r in zip(frame.points, frame.radar, strict=True):
        spec = rig.radars[r]
        d = p[:2] - [spec.x, spec.y]
        yaw = math.radians(spec.yaw_deg)
        az = math.atan2(
            -math.sin(yaw) * d[0] + math.cos(yaw) * d[1], math.cos(yaw) * d[0] + math.sin(yaw) * d[1]
        )
        rng = math.hypot(*d)
        inside = [
            rng <= b.range_m + 1e-6 and abs(math.degrees(az)) <= b.half_fov_deg + 1e-6 for b in spec.beams
        ]
        assert any(inside), (r, rng, math.degrees(az))


def test_detection_density_falls_with_range(road):
    counts = []
    for distance in (12.0, 35.0, 70.0, 140.0):
        world = make_world(road, [car(1, 150.0 + distance, -1.75, yaw=0.6)], EgoState(150.0, -1.75, 0.0, 0.0))
        frames = [run(exact_rig(noise=1.0), world, seed=s) for s in range(8)]
        counts.append(sum(int((f.source == 1).sum()) for f in frames))
    assert counts[0] > counts[1] > counts[2] > counts[3] > 0, counts


def test_occluded_car_returns_fewer_points(road):
    ego = EgoState(150.0, -1.75, 0.0, 0.0)
    far = car(2, 150.0 + 40.0, -1.75)
    blocker = car(1, 150.0 + 20.0, -1.75, kind=ActorKind.TRUCK)
    alone = sum(int((run(exact_rig(), make_world(road, [far], ego), s).source == 2).sum()) for s in range(5))
    hidden = sum(
        int((run(exact_rig(), make_world(road, [blocker, far], ego), s).source == 2).sum()) for s in range(5)
    )
    assert hidden < alone / 3, (hidden, alone)


def test_sweeps_accumulate_into_the_current_ego_frame(road):
    rig = Rig.default()
    model = RadarModel(rig, 0)
    world = make_world(road, [car(1, 175.0, -1.75, kind=ActorKind.STATIC)], EgoState(150.0, -1.75, 0.0, 10.0))
    ground = build_ground(world.map)
    rng = np.random.default_rng(0)
    frame = model.observe(world.ego, world.actors, 0.0, ground, 0.0, rng)
    offsets = frame.points[:, F["time_offset"]]
    assert offsets.min() >= 0 and offsets.max() < 6 / 13 + 1e-9
    assert len(np.unique(np.round(offsets, 6))) >= 6 * 5 // 2
    # a static car seen over 0.46 s while the ego drives 10 m/s stays put in the current ego frame
    hits = frame.points[frame.source == 1]
    assert np.all(np.abs(hits[:, 0] - 25.0) < 3.5)
    model.reset()
    assert len(model.observe(world.ego, world.actors, 5.0, ground, 0.0, rng).points) > 0


def test_occlusion_index_hides_exactly_what_testing_every_footprint_hides():
    rng = np.random.default_rng(5)
    sensor = np.array([1.0, -2.0, 0.5, 0.7, 0.0, 0.0])
    beams = np.array([[200.0, math.radians(60.0), 0.1, 0.001, 0.1, 0.4, 3.0, 0.1]])
    counts = np.zeros(2, np.int64)  # points considered, hidden
    for _ in range(12):
        n = 30
        ang, dist = rng.uniform(-np.pi, np.pi, n), rng.uniform(5.0, 60.0, n)
        half = np.column_stack([rng.uniform(0.2, 3.0, n), rng.uniform(0.2, 1.2, n)])
        # a small footprint whose bounding circle may hold the sensor
        dist[0], half[0] = rng.uniform(0.6, 1.5), rng.uniform(0.3, 0.6, 2)
        boxes = np.column_stack(
            [
                sensor[0] + dist * np.cos(ang),
                sensor[1] + dist * np.sin(ang),
                rng.uniform(-np.pi, np.pi, n),
                half,
            ]
        )
        cs = np.column_stack([np.cos(boxes[:, 2]), np.sin(boxes[:, 2])])
        off = boxes[:, :2] - sensor[:2]
        c, s = math.cos(sensor[3]), math.sin(sensor[3])
        geo = np.zeros((n, 7))
        geo[:, radar.G_OX], geo[:, radar.G_OY] = off[:, 0], off[:, 1]
        geo[:, radar.G_RANGE] = np.hypot(off[:, 0], off[:, 1])
        geo[:, radar.G_AZ] = np.arctan2(-s * off[:, 0] + c * off[:, 1], c * off[:, 0] + s * off[:, 1])
        geo[:, radar.G_RADIUS] = np.hypot(boxes[:, 3], boxes[:, 4])
        geo[:, radar.G_NEAR] = geo[:, radar.G_RANGE] - geo[:, radar.G_RADIUS]
        geo[:, radar.G_INNER] = np.minimum(boxes[:, 3], boxes[:, 4])
        index = radar._occlusion_index(geo)
        # random points, and points on the rays through footprint corners, where the tests are tight
        local = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]]) * boxes[:, None, 3:5]
        c_, s_ = cs[:, None, 0], cs[:, None, 1]
        corners = boxes[:, None, :2] + np.stack(
            [c_ * local[..., 0] - s_ * local[..., 1], s_ * local[..., 0] + c_ * local[..., 1]], -1
        )
        along = corners.reshape(-1, 2) - sensor[:2]
        points = np.concatenate(
            [
                sensor[:2] + rng.uniform(-150.0, 150.0, (400, 2)),
                sensor[:2] + along * rng.choice([1.0, 1.0 + 1e-9, 1.5, 3.0], (len(along), 1)),
            ]
        )
        for skip in (-1, 4):
            out = np.empty((len(points), 3))
            radar._sight(points, len(points), sensor, beams, boxes, cs, geo, index, skip, True, out)
            every = [
                any(
                    radar._crosses(
                        *sensor[:2], *q, boxes[b, 0], boxes[b, 1], cs[b, 0], cs[b, 1], *boxes[b, 3:5]
                    )
                    for b in range(n)
                    if b != skip
                )
                for q in points
            ]
            considered = out[:, 2] != radar.SIGHT_NONE
            hidden = out[:, 2] == radar.SIGHT_HIDDEN
            np.testing.assert_array_equal(hidden[considered], np.array(every)[considered])
            counts += [considered.sum(), hidden.sum()]
    assert counts[0] > 5000 and 0.2 * counts[0] < counts[1] < 0.8 * counts[0], counts
