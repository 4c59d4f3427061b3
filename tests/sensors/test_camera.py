from __future__ import annotations

import weakref

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sensor_helpers import car, make_world

from sensors.camera import FOG_DQ, FOG_N, MID_GREY, face_colours, project_points
from sensors.ground import RES, TILE, TILE_M, WINDOW, fill_quads
from sensors.observation import SensorSuite
from sensors.shapes import actor_parts, concat_parts, lamp_parts, role_colours
from sensors.weather import look_for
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


def test_recycled_buffers_keep_no_trace_and_held_frames_stay(small_rig, road):
    # the renderer draws into the arrays of earlier frames that nothing holds any more
    rows = [car(i, 55.0 + 6 * i, -1.75) for i in range(1, 6)]
    busy = make_world(road, rows, weather=Weather(WeatherKind.FOG, 1.0))
    quiet = make_world(road, [car(1, 80.0, 1.75)])
    suite = SensorSuite(small_rig, seed=0)
    rng = np.random.default_rng(0)

    def observe(world):
        return suite.observe(world, np.zeros(2), Command.LANE_FOLLOW, rng).images

    held = observe(busy)
    held_copy = held.copy()
    dropped = [weakref.ref(observe(busy)) for _ in range(4)]
    observe(quiet)
    frame = suite._last.camera
    assert any(ref() is frame.images for ref in dropped)
    _, _, fresh = render(small_rig, quiet)
    assert frame.images.tobytes() == fresh.images.tobytes()
    assert frame.depth.tobytes() == fresh.depth.tobytes() and frame.ids.tobytes() == fresh.ids.tobytes()
    assert held.tobytes() == held_copy.tobytes()
    assert all(ref() is not held for ref in dropped)


def _u8(x, contrast):
    x = x * (1.0 - contrast) + contrast * MID_GREY
    return (np.clip(x, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def _grain_levels():
    """The grain level of every cell of the 64 x 64 pattern, from its definition (a hash)."""
    out = np.empty((64, 64), dtype=np.int64)
    for j in range(64):
        for i in range(64):
            x = (j * 64 + i + 1) * 0x9E3779B97F4A7C15 % 2**64
            x = (x ^ (x >> 29)) * 0xBF58476D1CE4E5B9 % 2**64
            out[j, i] = (x ^ (x >> 32)) % 4
    return out


def reference_frame(renderer, ego, scene, parts, face_rgb, look):
    """rgb, depth, ids as the rasteriser is specified, pixel by pixel in NumPy: the ground from class
    textures rasterised here for each tile and mip level, then every visible face of every box in order,
    depth-tested (a straightforward transcription, no tile pool, palettes or row merging). Also the
    coverage: (N, C) pixels inside each actor's faces, depth ignored."""
    n, h, w = renderer.n, renderer.height, renderer.width
    rgb = np.zeros((n, h, w, 3), dtype=np.uint8)
    depth = np.zeros((n, h, w), dtype=np.float32)
    ids = np.full((n, h, w), -1, dtype=np.int16)
    covered = np.zeros((parts.owner.max() + 1, n, h, w), dtype=bool)
    e2w = ego.ego2world()
    ray_w = e2w[None, :3, :3] @ renderer._ray_e
    pos_w = (e2w[None, :3, :3] @ renderer._pos_e[..., None])[..., 0] + e2w[:3, 3]
    fog_lut = np.exp(-look.fog_density * np.arange(FOG_N) * FOG_DQ).astype(np.float32)
    fog_col = np.asarray(look.fog_colour, dtype=np.float64)
    sky_h, sky_z = np.asarray(look.sky_horizon, float), np.asarray(look.sky_zenith, float)
    albedo = look.albedo.astype(np.float64)
    contrast, grain = look.contrast, look.grain
    headlight = renderer._headlight_map()
    pattern = _grain_levels()
    tx_first = int(np.floor(ego.x / TILE_M)) - WINDOW // 2
    ty_first = int(np.floor(ego.y / TILE_M)) - WINDOW // 2
    textures = {}

    def texture(tx, ty, level):
        if (tx, ty, level) not in textures:
            tex = np.zeros((TILE, TILE), dtype=np.uint8)
            fill_quads(tex, tx * TILE_M, ty * TILE_M, RES, scene.quads, scene.classes)
            for _ in range(level):
                m = tex.shape[0] // 2
                tex = tex.reshape(m, 2, m, 2).max(axis=(1, 3))
            textures[tx, ty, level] = tex
        return textures[tx, ty, level]

    u = np.arange(w)
    for c in range(n):
        a, (px, py, pz) = ray_w[c], pos_w[c]
        for v in range(h):
            dz = a[2, 1] * v + a[2, 2]
            dxc = a[0, 0] * (w / 2) + a[0, 1] * v + a[0, 2]
            dyc = a[1, 0] * (w / 2) + a[1, 1] * v + a[1, 2]
            elev = dz / np.sqrt(dxc * dxc + dyc * dyc + dz * dz)
            t = -pz / dz if dz < 0.0 else 5000.0
            if t >= 5000.0:
                e = np.sqrt(elev) if elev > 0.0 else 0.0
                rgb[c, v] = _u8(sky_h * (1 - e) + sky_z * e, contrast)
                depth[c, v] = np.inf
                continue
            depth[c, v] = t
            tr = float(fog_lut[min(int(t * 2.0), FOG_N - 1)])
            fres = 1.0 + elev
            fres = look.sheen * fres * fres * fres * fres
            step = t * np.sqrt(a[0, 0] * a[0, 0] + a[1, 0] * a[1, 0]) * (1.0 / RES)
            level = 0
            while level < 4 and step >= 2.0:
                step *= 0.5
                level += 1
            lv = min(level, 3)
            wx0, wy0 = px + t * (a[0, 1] * v + a[0, 2]), py + t * (a[1, 1] * v + a[1, 2])
            sx, sy = t * a[0, 0], t * a[1, 0]
            lres = (1.0 / RES) / (1 << lv)
            ix = (int((wx0 * lres + 2.0**24) * 2.0**32) - (2**24 << 32) + u * int(sx * lres * 2.0**32)) >> 32
            iy = (int((wy0 * lres + 2.0**24) * 2.0**32) - (2**24 << 32) + u * int(sy * lres * 2.0**32)) >> 32
            side = TILE >> lv
            cls = np.zeros(w, dtype=np.int64)
            for k in range(w):
                tx, ty = ix[k] // side, iy[k] // side
                if level < 4 and 0 <= tx - tx_first < WINDOW and 0 <= ty - ty_first < WINDOW:
                    cls[k] = texture(tx, ty, lv)[iy[k] % side, ix[k] % side]
                else:
                    ci = (
                        int((wx0 + k * sx - scene.coarse_origin[0]) * (1.0 / scene.coarse_res) + 2**24)
                        - 2**24
                    )
                    cj = (
                        int((wy0 + k * sy - scene.coarse_origin[1]) * (1.0 / scene.coarse_res) + 2**24)
                        - 2**24
                    )
                    inside = 0 <= ci < scene.coarse.shape[1] and 0 <= cj < scene.coarse.shape[0]
                    cls[k] = scene.coarse[cj, ci] if inside else 0
            gshift = 2 - min(level, 2)
            gain = 1.0 + grain * (pattern[(iy >> gshift) & 63, (ix >> gshift) & 63] / 3 - 0.5)
            wet = cls >= 3
            if look.night:
                lit = look.ground_light + look.headlight_gain * headlight[c, v].astype(np.float64)
                li = np.floor((wx0 + u * sx - scene.light_origin[0]) / scene.light_res).astype(np.int64)
                lj = np.floor((wy0 + u * sy - scene.light_origin[1]) / scene.light_res).astype(np.int64)
                ok = (li >= 0) & (li < scene.light.shape[1]) & (lj >= 0) & (lj < scene.light.shape[0])
                lamp = np.zeros(w)
                lamp[ok] = scene.light[lj[ok], li[ok]]
                lit = (lit + look.lamp_gain * lamp) * gain
                add = np.where(wet[:, None], fres * sky_h[None] * lit[:, None], 0.0)
            else:
                lit = look.ground_light * gain
                add = np.where(wet[:, None], fres * sky_h[None], 0.0)
            rgb[c, v] = _u8((albedo[cls] * lit[:, None] + add) * tr + fog_col * (1 - tr), contrast)
    w2c = renderer.world2cam(ego)
    for c in range(n):
        rot, tr3 = w2c[c, :, :3], w2c[c, :, 3]
        k = renderer.intrinsics[c]
        fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
        for b in range(len(parts)):
            cs, sn = np.cos(parts.yaw[b]), np.sin(parts.yaw[b])
            hx, hy, hz = parts.half[b]
            axes = np.array(
                [
                    (rot[:, 0] * cs + rot[:, 1] * sn) * hx,
                    (-rot[:, 0] * sn + rot[:, 1] * cs) * hy,
                    rot[:, 2] * hz,
                ]
            )
            (bx, by, bz) = parts.centre[b]
            p = rot[:, 0] * bx + rot[:, 1] * by + rot[:, 2] * bz + tr3
            for f in range(6):
                ai, sg = f // 2, 1.0 if f % 2 == 0 else -1.0
                bj, ck = (ai + 1) % 3, (ai + 2) % 3
                normal = sg * axes[ai]
                fc = p + normal
                dpl = normal[0] * fc[0] + normal[1] * fc[1] + normal[2] * fc[2]
                if dpl >= 0.0:
                    continue
                corners = [
                    fc + s1 * axes[bj] + s2 * axes[ck] for s1, s2 in ((1, 1), (-1, 1), (-1, -1), (1, -1))
                ]
                poly = []
                for q in range(4):
                    qa, qb = corners[q], corners[(q + 1) % 4]
                    if qa[2] >= renderer.rig.near_plane:
                        poly.append(qa)
                    if (qa[2] >= renderer.rig.near_plane) != (qb[2] >= renderer.rig.near_plane):
                        poly.append(qa + (renderer.rig.near_plane - qa[2]) / (qb[2] - qa[2]) * (qb - qa))
                if len(poly) < 3:
                    continue
                pu = np.array([fx * q[0] / q[2] + cx for q in poly])
                pv = np.array([fy * q[1] / q[2] + cy for q in poly])
                ia, ib = normal[0] / fx / dpl, normal[1] / fy / dpl
                ic = (normal[2] - normal[0] * cx / fx - normal[1] * cy / fy) / dpl
                col = face_rgb[b, f]
                for v in range(max(0, int(np.ceil(pv.min()))), min(h - 1, int(np.ceil(pv.max())) - 1) + 1):
                    nxt = [(q + 1) % len(poly) for q in range(len(poly))]
                    xs = [
                        pu[q] + (v - pv[q]) * (pu[q2] - pu[q]) / (pv[q2] - pv[q])
                        for q, q2 in enumerate(nxt)
                        if (pv[q] <= v < pv[q2]) or (pv[q2] <= v < pv[q])
                    ]
                    if not xs:
                        continue
                    span = np.arange(max(0, int(np.ceil(min(xs)))), min(w - 1, int(np.ceil(max(xs))) - 1) + 1)
                    if parts.owner[b] >= 0:
                        covered[parts.owner[b], c, v, span] = True
                    iz = ia * span + ib * v + ic
                    with np.errstate(divide="ignore"):
                        z = (1.0 / iz).astype(np.float32)
                    hit = ~(iz <= 0.0) & ~(z >= depth[c, v, span])
                    span, z = span[hit], z[hit]
                    depth[c, v, span] = z
                    ids[c, v, span] = parts.owner[b]
                    fog = fog_lut[np.minimum((z.astype(np.float64) * 2.0).astype(np.int64), FOG_N - 1)]
                    rgb[c, v, span] = _u8(
                        (col[None] * fog[:, None]) + fog_col[None] * (1 - fog[:, None].astype(np.float64)),
                        contrast,
                    )
    return rgb, depth, ids, covered.sum(axis=(2, 3))


@pytest.mark.parametrize(
    "weather",
    [Weather(), Weather(WeatherKind.RAIN, 0.8), Weather(WeatherKind.NIGHT, 1.0, WeatherKind.FOG, 0.5)],
)
def test_frame_equals_pixel_by_pixel_reference(small_rig, road, weather):
    # a turned ego between tiles, actors near and far (some crossing the near plane), lamp posts
    ego = EgoState(76.0, -1.75, 0.35, 5.0)
    rows = [
        car(i + 1, 60.0 + 9.0 * i, -5.25 + 3.5 * (i % 4), 0.3 * i, kind=ActorKind(i % len(ActorKind)))
        for i in range(12)
    ]
    rows.append(car(13, 76.5, -1.75, kind=ActorKind.TRUCK))
    world = make_world(road, rows, ego, weather=weather, time=0.5)
    suite = SensorSuite(small_rig, seed=4)
    cache = suite._ground(road)
    parts = concat_parts(actor_parts(world.actors), lamp_parts(cache.ground.lamps))
    look = look_for(weather)
    colours = face_colours(
        parts, role_colours(world.actors, 4), world.actors.light_on, look, ego, cache.tiles, 0.5
    )
    frame = suite.camera.render(ego, cache.tiles, parts, colours, look)
    rgb, depth, ids, coverage = reference_frame(suite.camera, ego, cache.ground, parts, colours, look)
    assert (ids >= 0).mean() > 0.05 and np.isinf(depth).mean() > 0.05
    np.testing.assert_array_equal(frame.depth, depth)
    np.testing.assert_array_equal(frame.ids, ids)
    np.testing.assert_array_equal(frame.images, rgb)
    np.testing.assert_array_equal(suite.camera.coverage(ego, parts, len(rows)), coverage)
