"""The ground as the cameras see it: a world-aligned class texture of the map, built in tiles.

The MapData turns once into convex quads, each with a surface class, drawn in painter's order: sidewalk,
kerb, asphalt, then markings (white dashed and solid dividers, double yellow centre line, edge lines
just inside road boundaries, zebra crossings, stop lines). Tiles of 25.6 m at 5 cm are rasterised on
demand near the ego and kept in a fixed pool, each texel with its grain level (a fixed pseudo-random
pattern of 20 cm cells that gives the surfaces texture); farther ground comes from a coarse whole-map
texture without markings. Urban roads (speed limit up to 60 km/h) get sidewalks and street lamps; the lamps'
light on the ground is a coarse light map for night scenes.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass, field

import numba
import numpy as np

from sim.roads import LaneKind, LineKind, MapData

logger = logging.getLogger(__name__)


class Surface(enum.IntEnum):
    GRASS = 0
    SIDEWALK = 1
    KERB = 2
    ROAD = 3
    PARKING = 4
    WHITE = 5
    YELLOW = 6


TILE_SHIFT = 9
TILE = 1 << TILE_SHIFT  # texels per tile side
RES = 0.05  # metres per texel
TILE_M = TILE * RES
MIP_LEVELS = 4
WINDOW = 9  # tiles per side of the fine window around the ego
POOL = 128  # tiles kept in memory
COARSE_MAX = 2048  # texels per side of the coarse texture at most
GRAIN_LEVELS = 4
GRAIN_SIDE = 64  # grain cells per side of the repeating pattern
# log2 of the texels per grain cell side at mip levels 0..3 and the coarse texture: 20 cm cells, then 40 cm
GRAIN_SHIFT = (2, 1, 0, 0, 0)
URBAN_SPEED = 16.7  # m/s: roads up to this limit have sidewalks and street lamps

LINE_WIDTH = 0.15
STOP_WIDTH = 0.40
DASH_ON, DASH_PERIOD = 3.0, 8.0
KERB_WIDTH = 0.30
SIDEWALK_WIDTH = 2.5
EDGE_INSET = 0.30
LAMP_SPACING = 30.0
LAMP_SIGMA = 7.0


@dataclass(frozen=True)
class GroundScene:
    """Static ground of one map: quads with classes, lamps, the coarse texture and the light map.

    quads (M, 4, 2) counter-clockwise; classes (M,) uint8; boxes (M, 4) xmin, ymin, xmax, ymax.
    coarse: (H, W) uint8 class texture with origin `coarse_origin` and `coarse_res`; light: (H, W)
    float32 street light intensity with `light_origin`, `light_res`; lamps (L, 2) lamp post positions;
    boundary_points (P, 2) road boundaries sampled for radar clutter, boundary_segments (S, 2, 2) the
    same as segments (multipath mirrors).
    """

    quads: np.ndarray
    classes: np.ndarray
    boxes: np.ndarray
    coarse: np.ndarray
    coarse_origin: tuple[float, float]
    coarse_res: float
    light: np.ndarray
    light_origin: tuple[float, float]
    light_res: float
    lamps: np.ndarray
    boundary_points: np.ndarray
    boundary_segments: np.ndarray


def _grain_pattern() -> np.ndarray:
    """(GRAIN_SIDE, GRAIN_SIDE) uint8 grain level of every cell of the repeating pattern (a hash)."""
    with np.errstate(over="ignore"):
        x = np.arange(1, GRAIN_SIDE * GRAIN_SIDE + 1, dtype=np.uint64) * np.uint64(0x9E3779B97F4A7C15)
        x = (x ^ (x >> np.uint64(29))) * np.uint64(0xBF58476D1CE4E5B9)
        x = x ^ (x >> np.uint64(32))
    return (x % np.uint64(GRAIN_LEVELS)).astype(np.uint8).reshape(GRAIN_SIDE, GRAIN_SIDE)


GRAIN = _grain_pattern()


def _grain_tile(level: int) -> np.ndarray:
    """(side, side) grain levels of one tile at a mip level; tiles hold whole patterns, so every tile
    shares it."""
    side = TILE >> level
    cells = np.arange(side) >> GRAIN_SHIFT[level]
    return GRAIN[(cells % GRAIN_SIDE)[:, None], (cells % GRAIN_SIDE)[None, :]]


@dataclass
class TileCache:
    """Fine tiles of one GroundScene: a fixed pool, the tile -> slot table and least-recent use order.

    Texels hold `shade = class * GRAIN_LEVELS + grain level`, so the cameras read both at once.
    `mips` hold each tile at 2x, 4x and 8x coarser texels (the highest class of each block, so markings
    survive) for distant ground, which keeps texture reads cache-friendly and thin lines from aliasing.
    """

    scene: GroundScene
    pool: np.ndarray = field(default_factory=lambda: np.zeros((POOL, TILE, TILE), dtype=np.uint8))
    mips: tuple[np.ndarray, ...] = field(
        default_factory=lambda: tuple(
            np.zeros((POOL, TILE >> k, TILE >> k), dtype=np.uint8) for k in range(1, MIP_LEVELS)
        )
    )
    slots: dict[tuple[int, int], int] = field(default_factory=dict)
    last_used: np.ndarray = field(default_factory=lambda: np.full(POOL, -1, dtype=np.int64))
    clock: int = 0
    # the last window's first tile column and row and its table: while the ego stays on the same tile
    # the table is the same, and only the use order needs updating
    _last: tuple[int, int, np.ndarray] | None = field(default=None, repr=False)

    def window(self, x: float, y: float) -> tuple[np.ndarray, int, int]:
        """Slots (WINDOW, WINDOW) int32 of the tiles around (x, y): -1 grass only, else a pool index.

        Returns the table and the tile indices of its first column and row.
        """
        self.clock += 1
        tx0 = int(np.floor(x / TILE_M)) - WINDOW // 2
        ty0 = int(np.floor(y / TILE_M)) - WINDOW // 2
        if self._last is not None and self._last[:2] == (tx0, ty0):
            table = self._last[2]
            self.last_used[table[table >= 0]] = self.clock
            return table.copy(), tx0, ty0
        table = np.full((WINDOW, WINDOW), -1, dtype=np.int32)
        for gy in range(WINDOW):
            for gx in range(WINDOW):
                table[gy, gx] = self._slot(tx0 + gx, ty0 + gy)
        self._last = (tx0, ty0, table.copy())
        return table, tx0, ty0

    def _slot(self, tx: int, ty: int) -> int:
        key = (tx, ty)
        slot = self.slots.get(key)
        if slot is not None:
            if slot >= 0:
                self.last_used[slot] = self.clock
            return slot
        x0, y0 = tx * TILE_M, ty * TILE_M
        b = self.scene.boxes
        hit = np.flatnonzero(
            (b[:, 0] < x0 + TILE_M) & (b[:, 2] > x0) & (b[:, 1] < y0 + TILE_M) & (b[:, 3] > y0)
        )
        if len(hit) == 0:
            self.slots[key] = -1
            return -1
        slot = int(np.argmin(self.last_used))
        for old_key, old_slot in list(self.slots.items()):
            if old_slot == slot:
                del self.slots[old_key]
        level = np.full((TILE, TILE), Surface.GRASS, dtype=np.uint8)
        fill_quads(level, x0, y0, RES, self.scene.quads[hit], self.scene.classes[hit])
        self.pool[slot] = level * GRAIN_LEVELS + _GRAIN_TILES[0]
        for k, mip in enumerate(self.mips, 1):
            n = level.shape[0] // 2
            level = level.reshape(n, 2, n, 2).max(axis=(1, 3))
            mip[slot] = level * GRAIN_LEVELS + _GRAIN_TILES[k]
        self.slots[key] = slot
        self.last_used[slot] = self.clock
        return slot


_GRAIN_TILES = tuple(_grain_tile(k) for k in range(MIP_LEVELS))


@numba.njit(cache=True)
def fill_quads(
    texture: np.ndarray, x0: float, y0: float, res: float, quads: np.ndarray, classes: np.ndarray
) -> None:
    """Paint convex counter-clockwise quads (M, 4, 2) in order into texture (H, W) with origin (x0, y0)."""
    h, w = texture.shape
    for m in range(quads.shape[0]):
        q = quads[m]
        xmin = min(q[0, 0], q[1, 0], q[2, 0], q[3, 0])
        xmax = max(q[0, 0], q[1, 0], q[2, 0], q[3, 0])
        ymin = min(q[0, 1], q[1, 1], q[2, 1], q[3, 1])
        ymax = max(q[0, 1], q[1, 1], q[2, 1], q[3, 1])
        i0 = max(0, int(np.ceil((xmin - x0) / res - 0.5)))
        i1 = min(w - 1, int(np.floor((xmax - x0) / res - 0.5)))
        j0 = max(0, int(np.ceil((ymin - y0) / res - 0.5)))
        j1 = min(h - 1, int(np.floor((ymax - y0) / res - 0.5)))
        if i0 > i1 or j0 > j1:
            continue
        value = classes[m]
        for j in range(j0, j1 + 1):
            py = y0 + (j + 0.5) * res
            for i in range(i0, i1 + 1):
                px = x0 + (i + 0.5) * res
                inside = True
                for k in range(4):
                    ax, ay = q[k, 0], q[k, 1]
                    bx, by = q[(k + 1) % 4, 0], q[(k + 1) % 4, 1]
                    if (bx - ax) * (py - ay) - (by - ay) * (px - ax) < 0.0:
                        inside = False
                        break
                if inside:
                    texture[j, i] = value


def _strip_quads(points: np.ndarray, left: float, right: float) -> np.ndarray:
    """Quads (K-1, 4, 2) of a band along a polyline from `right` to `left` lateral offset (left positive)."""
    d = np.diff(points, axis=0)
    length = np.linalg.norm(d, axis=1, keepdims=True)
    keep = length[:, 0] > 1e-9
    t = d[keep] / length[keep]
    n = np.stack([-t[:, 1], t[:, 0]], axis=1)
    a, b = points[:-1][keep], points[1:][keep]
    return np.stack([a + n * right, b + n * right, b + n * left, a + n * left], axis=1)


def _stations(points: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def _ccw(quads: np.ndarray) -> np.ndarray:
    x, y = quads[..., 0], quads[..., 1]
    area = np.sum(x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y, axis=1)
    quads = quads.copy()
    quads[area < 0] = quads[area < 0][:, ::-1]
    return quads


def _crossing_stripes(polygon: np.ndarray) -> np.ndarray:
    """Zebra bars (0.5 m on, 0.5 m off) across a crossing polygon (4, 2), running along its short side."""
    e0, e1 = polygon[1] - polygon[0], polygon[2] - polygon[1]
    if np.linalg.norm(e0) >= np.linalg.norm(e1):
        origin, long_edge, short_edge = polygon[0], e0, polygon[3] - polygon[0]
    else:
        origin, long_edge, short_edge = polygon[1], e1, polygon[0] - polygon[1]
    length = float(np.linalg.norm(long_edge))
    u = long_edge / length
    starts = np.arange(0.25, length - 0.5 + 1e-9, 1.0)
    a = origin + starts[:, None] * u
    b = a + 0.5 * u
    return np.stack([a, b, b + short_edge, a + short_edge], axis=1)


def _road_side(map_data: MapData, points: np.ndarray) -> tuple[float, float]:
    """For a road boundary: +1 if the road lies to its left, -1 if right; and the lane speed limit there."""
    mid = len(points) // 2
    i = min(mid, len(points) - 2)
    t = points[i + 1] - points[i]
    t = t / max(np.linalg.norm(t), 1e-9)
    n = np.array([-t[1], t[0]])
    probe = (points[i] + points[i + 1]) / 2
    for side in (1.0, -1.0):
        lanes = map_data.lanes_at((probe + side * 0.8 * n)[None])[0]
        if lanes:
            return side, map_data.lanes[lanes[0]].speed_limit
    return 1.0, np.inf


def build_ground(map_data: MapData, boundary_spacing: float = 1.5) -> GroundScene:
    """Turn a MapData into ground quads, lamps, the coarse texture and the street light map."""
    layers: dict[Surface, list[np.ndarray]] = {s: [] for s in Surface}
    sidewalk: list[np.ndarray] = []
    lamps: list[np.ndarray] = []
    boundary_points: list[np.ndarray] = []
    boundary_segments: list[np.ndarray] = []
    for lane in map_data.lanes:
        half = lane.width / 2
        kind = Surface.PARKING if lane.kind == LaneKind.PARKING else Surface.ROAD
        layers[kind].append(_strip_quads(lane.points, half, -half))
    for polygon in map_data.junctions:
        layers[Surface.ROAD].append(np.asarray(polygon, dtype=np.float64)[None])
    white, yellow = layers[Surface.WHITE], layers[Surface.YELLOW]
    for line in map_data.polylines:
        pts = np.asarray(line.points, dtype=np.float64)
        if line.kind == LineKind.DIVIDER_DASHED:
            quads = _strip_quads(pts, LINE_WIDTH / 2, -LINE_WIDTH / 2)
            s = _stations(pts)
            mid = (s[:-1] + s[1:])[np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9] / 2
            white.append(quads[np.mod(mid, DASH_PERIOD) < DASH_ON])
        elif line.kind == LineKind.DIVIDER_SOLID:
            white.append(_strip_quads(pts, LINE_WIDTH / 2, -LINE_WIDTH / 2))
        elif line.kind == LineKind.CENTRE_YELLOW:
            yellow.append(_strip_quads(pts, 0.22, 0.10))
            yellow.append(_strip_quads(pts, -0.10, -0.22))
        elif line.kind == LineKind.STOP_LINE:
            white.append(_strip_quads(pts, STOP_WIDTH / 2, -STOP_WIDTH / 2))
        elif line.kind == LineKind.CROSSING:
            white.append(_crossing_stripes(pts))
        elif line.kind == LineKind.ROAD_BOUNDARY:
            side, speed = _road_side(map_data, pts)
            inset = side * EDGE_INSET
            white.append(_strip_quads(pts, inset + LINE_WIDTH / 2, inset - LINE_WIDTH / 2))
            layers[Surface.KERB].append(_strip_quads(pts, 0.0, -side * KERB_WIDTH))
            urban = speed <= URBAN_SPEED
            if urban:
                sidewalk.append(_strip_quads(pts, -side * KERB_WIDTH, -side * (KERB_WIDTH + SIDEWALK_WIDTH)))
            s = _stations(pts)
            t = np.gradient(pts, axis=0)
            t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
            n = np.stack([-t[:, 1], t[:, 0]], axis=1)
            samples = np.arange(0.0, s[-1], boundary_spacing)
            on_line = np.stack([np.interp(samples, s, pts[:, 0]), np.interp(samples, s, pts[:, 1])], axis=1)
            boundary_points.append(on_line)
            if len(on_line) > 1:
                boundary_segments.append(np.stack([on_line[:-1], on_line[1:]], axis=1))
            if urban and s[-1] > LAMP_SPACING / 2:
                at = np.arange(LAMP_SPACING / 2, s[-1], LAMP_SPACING)
                idx = np.searchsorted(s, at).clip(0, len(pts) - 1)
                base = np.stack([np.interp(at, s, pts[:, 0]), np.interp(at, s, pts[:, 1])], axis=1)
                lamps.append(base - side * n[idx] * (KERB_WIDTH + 0.5))
    order = [
        (Surface.SIDEWALK, sidewalk),
        (Surface.KERB, layers[Surface.KERB]),
        (Surface.ROAD, layers[Surface.ROAD]),
        (Surface.PARKING, layers[Surface.PARKING]),
        (Surface.WHITE, white),
        (Surface.YELLOW, yellow),
    ]
    quads_list, classes_list = [], []
    for surface, parts in order:
        parts = [p for p in parts if len(p)]
        if parts:
            q = np.concatenate(parts)
            quads_list.append(q)
            classes_list.append(np.full(len(q), int(surface), dtype=np.uint8))
    quads = _ccw(np.concatenate(quads_list)) if quads_list else np.zeros((0, 4, 2))
    classes = np.concatenate(classes_list) if classes_list else np.zeros(0, dtype=np.uint8)
    boxes = np.concatenate([quads.min(axis=1), quads.max(axis=1)], axis=1)
    lamp_xy = np.concatenate(lamps) if lamps else np.zeros((0, 2))
    bpoints = np.concatenate(boundary_points) if boundary_points else np.zeros((0, 2))
    bsegments = np.concatenate(boundary_segments) if boundary_segments else np.zeros((0, 2, 2))

    margin = 60.0
    lo = boxes[:, :2].min(axis=0) - margin if len(boxes) else np.array([-margin, -margin])
    hi = boxes[:, 2:].max(axis=0) + margin if len(boxes) else np.array([margin, margin])
    res = max(0.5, float(np.max(hi - lo)) / COARSE_MAX)
    shape = np.ceil((hi - lo) / res).astype(int)
    coarse = np.zeros((shape[1], shape[0]), dtype=np.uint8)
    keep = classes < Surface.WHITE
    fill_quads(coarse, float(lo[0]), float(lo[1]), res, quads[keep], classes[keep])

    light_res = max(0.5, float(np.max(hi - lo)) / COARSE_MAX)
    lshape = np.ceil((hi - lo) / light_res).astype(int)
    light = _light_map(lamp_xy, float(lo[0]), float(lo[1]), light_res, int(lshape[0]), int(lshape[1]))
    logger.debug(
        "ground: %d quads, %d lamps, coarse %s at %.2f m", len(quads), len(lamp_xy), coarse.shape, res
    )
    return GroundScene(
        quads=quads,
        classes=classes,
        boxes=boxes,
        coarse=coarse,
        coarse_origin=(float(lo[0]), float(lo[1])),
        coarse_res=res,
        light=light,
        light_origin=(float(lo[0]), float(lo[1])),
        light_res=light_res,
        lamps=lamp_xy,
        boundary_points=bpoints,
        boundary_segments=bsegments,
    )


def _light_map(lamps: np.ndarray, x0: float, y0: float, res: float, w: int, h: int) -> np.ndarray:
    light = np.zeros((h, w), dtype=np.float32)
    radius = int(np.ceil(3 * LAMP_SIGMA / res))
    offsets = np.arange(-radius, radius + 1)
    for lx, ly in lamps:
        i = int((lx - x0) / res)
        j = int((ly - y0) / res)
        ii, jj = i + offsets, j + offsets
        ok_i, ok_j = (ii >= 0) & (ii < w), (jj >= 0) & (jj < h)
        dx = (x0 + (ii[ok_i] + 0.5) * res) - lx
        dy = (y0 + (jj[ok_j] + 0.5) * res) - ly
        pool = np.exp(-(dy[:, None] ** 2 + dx[None, :] ** 2) / (2 * LAMP_SIGMA**2))
        light[np.ix_(jj[ok_j], ii[ok_i])] += pool.astype(np.float32)
    return np.minimum(light, 1.5)
