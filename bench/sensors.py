"""Benchmark: the full default rig (six 256x704 cameras, five radars) on a 50-actor scene, one core.

Side by side with a peer rasteriser drawing the same boxes (every actor part and lamp post, 12
triangles each) into the same six cameras: moderngl on Mesa's software OpenGL (llvmpipe), one thread.
The peer is optional: without moderngl or a software GL context it is skipped with a message.

    python bench/sensors.py [--frames 30] [--weather clear]
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("LP_NUM_THREADS", "1")
# This file is bench/sensors.py: keep `import sensors` pointing at the package, not at this script.
ROOT = Path(__file__).resolve().parents[1]
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != ROOT / "bench"]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from bench.machine import describe  # noqa: E402
from sensors.observation import SensorSuite  # noqa: E402
from sensors.rig import Rig  # noqa: E402
from sensors.scenes import demo_map, demo_world  # noqa: E402
from sim.types import Command, Weather, WeatherKind  # noqa: E402

logger = logging.getLogger("bench.sensors")


def _time(fn, frames: int) -> np.ndarray:
    out = []
    for _ in range(frames):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return np.array(out) * 1e3


def _moving_worlds(world, frames: int):
    from dataclasses import replace

    from sim.types import EgoState

    ego = world.ego
    return [
        replace(
            world,
            time=k * 0.1,
            tick=2 * k,
            ego=EgoState(ego.x + ego.speed * 0.1 * k, ego.y, ego.yaw, ego.speed),
        )
        for k in range(frames)
    ]


def peer(suite: SensorSuite, world, frames: int) -> np.ndarray | None:
    """Per-frame ms of moderngl (llvmpipe) drawing the same boxes into the six cameras, or None."""
    try:
        import moderngl
    except ImportError:
        logger.warning("peer skipped: moderngl is not installed (pip install moderngl)")
        return None
    ctx = None
    errors = []
    # Headless first (EGL with Mesa's llvmpipe), then an X display if there is one.
    for kwargs in ({"backend": "egl"}, {}):
        try:
            ctx = moderngl.create_standalone_context(**kwargs)
            break
        except Exception as exc:  # noqa: BLE001 - any GL failure means try the next way
            errors.append(str(exc))
    if ctx is None:
        logger.warning("peer skipped: no software OpenGL context (%s)", "; ".join(errors))
        return None
    from sensors.shapes import actor_parts, concat_parts, lamp_parts

    cache = suite._ground(world.map)
    parts = concat_parts(actor_parts(world.actors), lamp_parts(cache.ground.lamps))
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tri_idx = np.array([[f[0], f[1], f[2], f[0], f[2], f[3]] for f in faces]).reshape(-1)
    c, s = np.cos(parts.yaw), np.sin(parts.yaw)
    local = corners[None] * parts.half[:, None]
    lx, ly = local[..., 0], local[..., 1]
    world_pts = np.stack(
        [c[:, None] * lx - s[:, None] * ly, s[:, None] * lx + c[:, None] * ly, local[..., 2]], -1
    )
    world_pts += parts.centre[:, None]
    verts = world_pts[:, tri_idx].reshape(-1, 3).astype("f4")
    colours = np.repeat(np.random.default_rng(0).random((len(verts) // 3, 3)), 3, axis=0).astype("f4")
    prog = ctx.program(
        vertex_shader="""#version 330
        uniform mat4 mvp; in vec3 pos; in vec3 col; out vec3 v_col;
        void main() { gl_Position = mvp * vec4(pos, 1.0); v_col = col; }""",
        fragment_shader="""#version 330
        in vec3 v_col; out vec4 f; void main() { f = vec4(v_col, 1.0); }""",
    )
    vbo = ctx.buffer(np.hstack([verts, colours]).astype("f4").tobytes())
    vao = ctx.vertex_array(prog, [(vbo, "3f 3f", "pos", "col")])
    h, w = suite.rig.image_size
    fbo = ctx.simple_framebuffer((w, h))
    fbo.use()
    ctx.enable(moderngl.DEPTH_TEST)
    k = suite.rig.intrinsics
    near, far = 0.1, 500.0

    def mvps(ego):
        world2cam = suite.camera.world2cam(ego)
        out = []
        for i in range(len(k)):
            fx, fy, cx, cy = k[i, 0, 0], k[i, 1, 1], k[i, 0, 2], k[i, 1, 2]
            depth_row = [0, 0, (far + near) / (far - near), -2 * far * near / (far - near)]
            proj = np.array(
                [
                    [2 * fx / w, 0, 1 - 2 * cx / w, 0],
                    [0, 2 * fy / h, 2 * cy / h - 1, 0],
                    depth_row,
                    [0, 0, 1, 0],
                ]
            )
            flip = np.diag([1.0, -1.0, 1.0, 1.0])
            view = np.vstack([world2cam[i], [0, 0, 0, 1]])
            out.append((flip @ proj @ view).T.astype("f4").tobytes())
        return out

    worlds = _moving_worlds(world, frames)
    state = {"k": 0}

    def frame():
        ego = worlds[state["k"] % len(worlds)].ego
        state["k"] += 1
        for m in mvps(ego):
            ctx.clear(0.5, 0.7, 0.9, depth=1.0)
            prog["mvp"].write(m)
            vao.render(moderngl.TRIANGLES)
            fbo.read(components=3)

    frame()
    return _time(frame, frames)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--weather", default="clear", choices=[k.value for k in WeatherKind])
    parser.add_argument("--actors", type=int, default=50)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logger.info("%s", describe())
    intensity = 0.0 if args.weather == "clear" else 1.0
    world = demo_world(demo_map(), args.actors, seed=0, weather=Weather(WeatherKind(args.weather), intensity))
    suite = SensorSuite(Rig.default(), seed=0)
    rng = np.random.default_rng(0)
    worlds = _moving_worlds(world, args.frames)
    t0 = time.perf_counter()
    suite.observe(worlds[0], np.zeros(2), Command.LANE_FOLLOW, rng)
    logger.info("first frame (numba load or compile, map texture): %.0f ms", (time.perf_counter() - t0) * 1e3)
    cams = suite.camera
    from sensors.camera import face_colours
    from sensors.shapes import actor_parts, concat_parts, lamp_parts, role_colours
    from sensors.weather import look_for

    cache = suite._ground(world.map)
    look = look_for(world.weather)
    state = {"k": 0}

    def full():
        w = worlds[state["k"] % len(worlds)]
        state["k"] += 1
        suite.observe(w, np.zeros(2), Command.LANE_FOLLOW, rng)

    def cameras_only():
        w = worlds[state["k"] % len(worlds)]
        state["k"] += 1
        parts = concat_parts(actor_parts(w.actors), lamp_parts(cache.ground.lamps))
        colours = face_colours(
            parts, role_colours(w.actors, 0), w.actors.light_on, look, w.ego, cache.tiles, w.time
        )
        cams.render(w.ego, cache.tiles, parts, colours, look)

    def radar_only():
        w = worlds[state["k"] % len(worlds)]
        state["k"] += 1
        suite.radar.observe(w.ego, w.actors, 100.0 + state["k"] * 0.1, cache.ground, 0.0, rng)

    suite.reset()
    t_full = _time(full, args.frames)
    t_cam = _time(cameras_only, args.frames)
    suite.reset()
    t_radar = _time(radar_only, args.frames)
    t_peer = peer(suite, world, args.frames)
    n_parts = len(actor_parts(world.actors)) + 2 * len(cache.ground.lamps)
    logger.info(
        "scene: %d actors, %d boxes (%d triangles), weather %s; median of %d frames, one core",
        args.actors, n_parts, 12 * n_parts, args.weather, args.frames,
    )  # fmt: skip
    logger.info(
        "full rig (6 cameras + 5 radars + Observation): %6.2f ms/frame  (goal <= 20)", np.median(t_full)
    )
    logger.info(
        "cameras (6 x %dx%d, rgb + depth + ids):   %6.2f ms/frame",
        *suite.rig.image_size[::-1],
        np.median(t_cam),
    )
    logger.info(
        "radars (5, 13 Hz sweeps due per 10 Hz frame): %6.2f ms/frame  (goal < 2)", np.median(t_radar)
    )
    if t_peer is not None:
        logger.info("peer moderngl llvmpipe, same boxes, 6 cameras: %6.2f ms/frame", np.median(t_peer))
        logger.info("ratio peer / ours (cameras): %.2fx", np.median(t_peer) / np.median(t_cam))


if __name__ == "__main__":
    main()
