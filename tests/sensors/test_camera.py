from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sensor_helpers import car, make_world

from sensors.camera import project_points
from sensors.observation import SensorSuite
from sensors.shapes import actor_parts
from sim.types import ACTOR_SIZE, ActorKind, Command, EgoState, Weather, WeatherKind


def render(rig, world, seed=0):
    suite = SensorSuite(rig, seed=seed)
    obs = suite.observe(world, np.zeros(2), Command.LANE_FOLLOW, np.random.default_rng(seed))
    return suite, obs, suite._last.camera


def ray_cast(rig, world, parts, stride=3):
    """Independent depth: every pixel ray against the ground plane and every box (slab method).

    parts: the scene's boxes (actor parts and lamp posts) as `sensors.shapes` builds them."""
    h, w = rig.image_size
    v, u = np.mgrid[0:h:stride, 0:w:stride]
    pix = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3).astype(float)
    e2w = world.ego.ego2world()
    out = []
    for c in range(len(rig.cameras)):
        c2w = e2w @ rig.cam2ego[c]
        d = pix @ (c2w[:3, :3] @ np.linalg.inv(rig.intrinsics[c])).T  # camera z = 1 per unit t
        o = c2w[:3, 3]
        t_best = np.where(d[:, 2] < 0, -o[2] / np.where(d[:, 2] < 0, d[:, 2], -1), np.inf)
        for b in range(len(parts)):
            cy, sy = np.cos(parts.yaw[b]), np.sin(parts.yaw[b])
            rot = np.array([[cy, sy, 0], [-sy, cy, 0], [0, 0, 1]])
            lo = rot @ (o - parts.centre[b])
            ld = d @ rot.T
            with np.errstate(divide="ignore", invalid="ignore"):
                t1 = (-parts.half[b] - lo) / ld
                t2 = (parts.half[b] - lo) / ld
            tn = np.nanmax(np.minimum(t1, t2), axis=1)
            tf = np.nanmin(np.maximum(t1, t2), axis=1)
            hit = (tn <= tf) & (tn > 0)
            t_best = np.where(hit & (tn < t_best), tn, t_best)
        out.append(t_best.reshape(v.shape))
    return np.array(out), (slice(None), slice(0, h, stride), slice(0, w, stride))


kinds = st.sampled_from([k for k in ActorKind])


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    st.lists(
        st.tuples(kinds, st.floats(-25, 25), st.floats(-12, 12), st.floats(-np.pi, np.pi)),
        min_size=1,
        max_size=6,
    ),
    st.floats(-np.pi, np.pi),
)
def test_depth_equals_independent_ray_box_intersection(small_rig, road, actors, ego_yaw):
    ego = EgoState(150.0, -1.75, ego_yaw, 5.0)
    # keep actors clear of the ego's cameras (nothing inside the near plane)
    rows = [
        car(i + 1, ego.x + dx, ego.y + dy, yaw, kind=kind)
        for i, (kind, dx, dy, yaw) in enumerate(actors)
        if np.hypot(dx, dy) > 4.0 + np.hypot(*ACTOR_SIZE[kind][:2]) / 2
    ]
    world = make_world(road, rows, ego)
    suite, _, frame = render(small_rig, world)
    parts = suite._last.parts
    assert np.array_equal(np.sort(np.unique(parts.owner[parts.owner >= 0])), np.arange(len(rows)))
    np.testing.assert_array_equal(
        parts.centre[parts.owner >= 0].shape, actor_parts(world.actors).centre.shape
    )
    expected, index = ray_cast(small_rig, world, parts)
    got = frame.depth[index].astype(np.float64)
    both_inf = np.isinf(expected) & np.isinf(got)
    with np.errstate(invalid="ignore"):
        close = both_inf | (np.abs(got - expected) <= 1e-3 * np.maximum(expected, 1.0))
    # only pixels whose centre lies on a silhouette edge may differ
    assert close.mean() > 0.995, close.mean()


def test_occlusion_order_pixel_by_pixel(small_rig, road):
    front = car(1, 70.0, -1.75)
    back = car(2, 85.0, -1.75, kind=ActorKind.TRUCK)
    _, _, both = render(small_rig, make_world(road, [front, back]))
    _, _, alone = render(small_rig, make_world(road, [back]))
    ids = both.ids[0]
    assert (ids == 0).sum() > 100  # the car is seen
    hidden = (alone.ids[0] == 0) & (ids == 0)  # truck (index 0 when alone) behind the car
    assert hidden.sum() > 50
    # where the car is drawn in front of the truck, the depth is the car's
    assert np.all(both.depth[0][hidden] < alone.depth[0][hidden])
    # the truck's top still shows above the car
    assert (ids == 1).sum() > 50


def test_markings_land_where_the_map_says(small_rig, road):
    world = make_world(road, [])
    _, obs, frame = render(small_rig, world)
    img = obs.images[0].astype(int)

    def pixel_at(x, y):
        local = np.array([[x - world.ego.x, y - world.ego.y, 0.0]])
        uv, _ = project_points(local, small_rig.intrinsics, small_rig.cam2ego)
        return img[int(round(uv[0, 0, 1])), int(round(uv[0, 0, 0]))]

    # dashed divider between the forward lanes at y = -3.5: dashes at stations [0, 3) mod 8
    white = pixel_at(57.5, -3.5)
    gap = pixel_at(61.5, -3.5)
    asphalt = pixel_at(50.0 + 14.0, -1.75)
    yellow = pixel_at(50.0 + 14.0, 0.16)
    assert white.min() > 170 and asphalt.max() < 110 and gap.max() < 110
    assert yellow[0] > 150 and yellow[2] < 90 and yellow[0] > yellow[2] + 80
    # road boundary at y = -7 has a kerb outside it and a white edge line 0.3 m inside
    edge = pixel_at(50.0 + 10.0, -7.0 + 0.3)
    assert edge.min() > 170


def test_renders_are_deterministic_to_the_bit(small_rig, road):
    rows = [car(i, 60.0 + 7 * i, -1.75 if i % 2 else 1.75, v=(5.0, 0.0)) for i in range(1, 8)]
    for weather in (Weather(), Weather(WeatherKind.NIGHT, 1.0, WeatherKind.RAIN, 0.8)):
        world = make_world(road, rows, weather=weather)
        a = render(small_rig, world, seed=3)[1]
        b = render(small_rig, world, seed=3)[1]
        assert a.images.tobytes() == b.images.tobytes()
        assert a.radar_points.tobytes() == b.radar_points.tobytes()


def test_near_plane_clipping(small_rig, road):
    # a bus whose box crosses the front camera's near plane, and one enclosing the back camera
    ego = EgoState(50.0, -1.75, 0.0, 0.0)
    rows = [car(1, 50.0 + 8.0, -1.75, kind=ActorKind.BUS), car(2, 50.0 - 0.5, -1.75, kind=ActorKind.TRUCK)]
    _, _, frame = render(small_rig, make_world(road, rows, ego))
    assert np.all(frame.depth >= small_rig.near_plane * 0.999)
    assert (frame.ids[0] == 0).mean() > 0.3


def test_colour_varies_per_actor_and_is_stable_per_seed(small_rig, road):
    rows = [car(i, 60.0 + 9 * (i // 2), -1.75 if i % 2 else -5.25) for i in range(1, 9)]
    world = make_world(road, rows)
    _, _, frame = render(small_rig, world, seed=1)
    img = render(small_rig, world, seed=1)[1].images[0]
    means = [
        tuple(img[frame.ids[0] == k].mean(axis=0).round()) for k in range(8) if (frame.ids[0] == k).sum() > 30
    ]
    assert len(set(means)) >= 3
    other = render(small_rig, world, seed=2)[1].images[0]
    assert other.tobytes() != img.tobytes()
