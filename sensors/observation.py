"""The sensor suite: assembles each agent tick's Observation and the ground-truth Labels.

`SensorSuite(rig, seed)` renders the cameras (`sensors.camera`), applies the weather (`sensors.weather`)
and runs the radars (`sensors.radar`), whose multi-sweep accumulation makes it stateful per route:
call `reset()` when a route starts. `labels(world)` reuses what `observe` rendered for the same tick.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass, field

import numpy as np

from sensors.camera import CameraFrame, CameraRenderer, face_colours
from sensors.ground import GroundScene, TileCache, build_ground
from sensors.radar import RADAR_FIELDS, RadarFrame, RadarModel
from sensors.rig import Rig
from sensors.shapes import Parts, actor_parts, concat_parts, lamp_parts, role_colours
from sensors.weather import look_for, post_process, radar_attenuation_db_per_km
from sim.geometry import wrap_angle
from sim.roads import LineKind, MapData
from sim.types import Command, Observation, WorldState

logger = logging.getLogger(__name__)

RENDER_RANGE = 250.0  # m: actors farther than this are not drawn
LAMP_RANGE = 150.0
STREAK_COLOUR = np.array([0.80, 0.82, 0.86])
POLYLINE_POINTS = 20


class MapClass(enum.IntEnum):
    """Map label classes in SparseDrive's order."""

    CROSSING = 0
    DIVIDER = 1
    BOUNDARY = 2


MAP_CLASS_OF = {
    LineKind.DIVIDER_DASHED: MapClass.DIVIDER,
    LineKind.DIVIDER_SOLID: MapClass.DIVIDER,
    LineKind.CENTRE_YELLOW: MapClass.DIVIDER,
    LineKind.ROAD_BOUNDARY: MapClass.BOUNDARY,
    LineKind.CROSSING: MapClass.CROSSING,
}


@dataclass(frozen=True)
class Labels:
    """Ground truth of one tick, all in the ego frame.

    Boxes of actors within `label_range` of the ego: ids (K,), classes (K,) ActorKind, centres (K, 3),
    sizes (K, 3) length, width, height, yaw (K,), velocity (K, 2) ground velocity rotated into the ego
    frame, visible_pixels (K, C) per camera, visibility (K,) visible over unoccluded pixels in all
    cameras (0 where the actor is in no camera), radar_hits (K,) accumulated radar points it returned.
    Map: polylines (M, 20, 2) clipped to the map region and resampled by arc length, map_classes (M,)
    MapClass. depth (C, H, W) float32 camera z in metres, 0 where a pixel sees the sky.
    """

    timestamp: float
    ids: np.ndarray
    classes: np.ndarray
    centres: np.ndarray
    sizes: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    visible_pixels: np.ndarray
    visibility: np.ndarray
    radar_hits: np.ndarray
    polylines: np.ndarray
    map_classes: np.ndarray
    depth: np.ndarray


@dataclass
class _Frame:
    tick: int
    time: float
    camera: CameraFrame
    radar: RadarFrame
    parts: Parts


@dataclass
class _MapCache:
    map: MapData
    ground: GroundScene
    tiles: TileCache = field(init=False)

    def __post_init__(self) -> None:
        self.tiles = TileCache(self.ground)


class SensorSuite:
    """Cameras and radars of a rig for one route at a time.

    seed: the scene seed (actor colours and per-vehicle RCS); per-frame noise comes from the `rng`
    passed to `observe`. label_range: box label radius (m); map_roi: half extents (forward, left) of
    the map label region (m), SparseDrive's 30 x 15.
    """

    def __init__(
        self, rig: Rig, seed: int, label_range: float = 50.0, map_roi: tuple[float, float] = (30.0, 15.0)
    ) -> None:
        self.rig = rig
        self.seed = seed
        self.label_range = label_range
        self.map_roi = map_roi
        self.camera = CameraRenderer(rig)
        self.radar = RadarModel(rig, seed)
        self._map: _MapCache | None = None
        self._last: _Frame | None = None

    def reset(self) -> None:
        """Start a new route: forget radar sweeps and the last frame (the map texture cache stays)."""
        self.radar.reset()
        self._last = None

    def _ground(self, map_data: MapData) -> _MapCache:
        if self._map is None or self._map.map is not map_data:
            self._map = _MapCache(map_data, build_ground(map_data, self.rig.radar_model.clutter_spacing))
        return self._map

    def observe(
        self, world: WorldState, route_target: np.ndarray, command: Command, rng: np.random.Generator
    ) -> Observation:
        """The Observation at this tick. route_target: (2,) next route target in the ego frame."""
        cache = self._ground(world.map)
        ego = world.ego
        actors = world.actors
        post_seed = np.uint64(rng.integers(0, 2**63))
        images = None
        camera = CameraFrame(
            np.zeros((0, 0, 0, 3), np.uint8), np.zeros((0, 0, 0), np.float32), np.zeros((0, 0, 0), np.int16)
        )
        parts = actor_parts(actors, np.zeros(len(actors), dtype=bool))
        if self.camera.n:
            look = look_for(world.weather)
            near = np.hypot(actors.xyz[:, 0] - ego.x, actors.xyz[:, 1] - ego.y) < RENDER_RANGE
            lamps = cache.ground.lamps
            lamps = lamps[np.hypot(lamps[:, 0] - ego.x, lamps[:, 1] - ego.y) < LAMP_RANGE]
            parts = concat_parts(actor_parts(actors, near), lamp_parts(lamps))
            parts = parts.take(
                np.argsort(np.hypot(parts.centre[:, 0] - ego.x, parts.centre[:, 1] - ego.y), kind="stable")
            )
            colours = face_colours(
                parts, role_colours(actors, self.seed), actors.light_on, look, ego, cache.tiles, world.time
            )
            camera = self.camera.render(ego, cache.tiles, parts, colours, look)
            if look.streaks or look.noise > 0:
                post_process(camera.images, post_seed, look.streaks, STREAK_COLOUR, look.noise)
            images = camera.images
        radar = self.radar.observe(
            ego, actors, world.time, cache.ground, radar_attenuation_db_per_km(world.weather), rng
        )
        self._last = _Frame(world.tick, world.time, camera, radar, parts)
        return Observation(
            timestamp=world.time,
            speed=ego.speed,
            imu=np.array([ego.accel, ego.lat_accel, ego.yaw_rate]),
            command=command,
            target_point=np.asarray(route_target, dtype=np.float64),
            images=images,
            cam_intrinsics=self.camera.intrinsics.copy() if self.camera.n else None,
            cam2ego=self.camera.cam2ego.copy() if self.camera.n else None,
            radar_points=radar.points,
            radar_fields=RADAR_FIELDS,
            extras={"radar_sensor": radar.radar},
        )

    def labels(self, world: WorldState) -> Labels:
        """Ground truth for the tick last observed; raises ValueError for a world `observe` has not seen."""
        last = self._last
        if last is None or last.tick != world.tick or last.time != world.time:
            raise ValueError(
                f"labels(world) needs observe(world, ...) for the same tick first (tick {world.tick}, "
                f"last observed {None if last is None else last.tick}): radar hits and depth come from it"
            )
        ego, actors = world.ego, world.actors
        c, s = math.cos(ego.yaw), math.sin(ego.yaw)
        dx, dy = actors.xyz[:, 0] - ego.x, actors.xyz[:, 1] - ego.y
        keep = np.flatnonzero(actors.valid & (np.hypot(dx, dy) <= self.label_range))
        n_cam = self.camera.n
        visible = np.zeros((len(actors), n_cam), dtype=np.int64)
        for cam in range(n_cam):
            ids = last.camera.ids[cam]
            visible[:, cam] = np.bincount(ids[ids >= 0].astype(np.int64), minlength=len(actors))[
                : len(actors)
            ]
        full = self.camera.coverage(ego, last.parts, len(actors))
        total = full.sum(axis=1)
        visibility = np.where(total > 0, visible.sum(axis=1) / np.maximum(total, 1), 0.0)
        src = last.radar.source
        hits = np.array([int(np.count_nonzero(src == i)) for i in actors.id[keep]], dtype=np.int64)
        vel = actors.velocity[keep]
        polylines, classes = self._map_labels(world)
        depth = np.where(np.isfinite(last.camera.depth), last.camera.depth, 0.0).astype(np.float32)
        return Labels(
            timestamp=world.time,
            ids=actors.id[keep].copy(),
            classes=actors.kind[keep].copy(),
            centres=np.column_stack(
                [c * dx[keep] + s * dy[keep], -s * dx[keep] + c * dy[keep], actors.xyz[keep, 2]]
            ),
            sizes=actors.lwh[keep].copy(),
            yaw=np.asarray(wrap_angle(actors.yaw[keep] - ego.yaw)),
            velocity=np.column_stack([c * vel[:, 0] + s * vel[:, 1], -s * vel[:, 0] + c * vel[:, 1]]),
            visible_pixels=visible[keep],
            visibility=visibility[keep],
            radar_hits=hits,
            polylines=polylines,
            map_classes=classes,
            depth=depth,
        )

    def _map_labels(self, world: WorldState) -> tuple[np.ndarray, np.ndarray]:
        ego = world.ego
        return map_polyline_labels(world.map, ego.x, ego.y, ego.yaw, *self.map_roi, POLYLINE_POINTS)


def map_polyline_labels(
    map_data: MapData, x: float, y: float, yaw: float, half_x: float, half_y: float, points: int
) -> tuple[np.ndarray, np.ndarray]:
    """Map label polylines in the ego frame at (x, y, yaw): every divider, boundary and crossing
    clipped to |x| <= half_x, |y| <= half_y and resampled to `points` points (M, points, 2), with
    their MapClass (M,)."""
    c, s = math.cos(yaw), math.sin(yaw)
    out, classes = [], []
    for line in map_data.polylines:
        cls = MAP_CLASS_OF.get(line.kind)
        if cls is None:
            continue
        pts = np.asarray(line.points, dtype=np.float64)
        if cls is MapClass.CROSSING:
            pts = np.concatenate([pts, pts[:1]])
        d = pts - np.array([x, y])
        local = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])
        for piece in clip_polyline(densify(local, 0.5), half_x, half_y):
            out.append(resample(piece, points))
            classes.append(int(cls))
    return np.array(out).reshape(-1, points, 2), np.array(classes, dtype=np.int64)


def densify(points: np.ndarray, step: float) -> np.ndarray:
    """Insert points so that no segment is longer than `step`."""
    seg = np.diff(points, axis=0)
    n = np.maximum(1, np.ceil(np.linalg.norm(seg, axis=1) / step).astype(int))
    parts = [points[i] + seg[i] * (np.arange(n[i])[:, None] / n[i]) for i in range(len(seg))]
    return np.concatenate([*parts, points[-1:]]) if parts else points


def clip_polyline(points: np.ndarray, half_x: float, half_y: float) -> list[np.ndarray]:
    """Runs of consecutive points inside |x| <= half_x, |y| <= half_y with at least two points."""
    inside = (np.abs(points[:, 0]) <= half_x) & (np.abs(points[:, 1]) <= half_y)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], inside.astype(int), [0]])))
    return [points[a:b] for a, b in zip(edges[::2], edges[1::2], strict=True) if b - a >= 2]


def resample(points: np.ndarray, n: int) -> np.ndarray:
    """n points evenly spaced by arc length along a polyline (K >= 2, 2)."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    t = np.linspace(0.0, s[-1], n)
    return np.column_stack([np.interp(t, s, points[:, 0]), np.interp(t, s, points[:, 1])])
