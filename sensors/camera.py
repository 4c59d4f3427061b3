"""Six-camera rasteriser: ground, markings, sky and actors with an exact per-pixel depth buffer.

Per pixel (u, v) (pixel centres at integer coordinates, OpenCV) the ray `K^-1 (u, v, 1)` is cast on the
ground plane z = 0, whose class comes from the map texture (`sensors.ground`); rays above the horizon
see the sky. Actors are unions of boxes (`sensors.shapes`): each visible face is clipped against the
near plane, scan-converted as a convex polygon, and its depth taken from the exact plane equation
(1/z is affine in u, v for a plane), so the depth image equals a ray-box intersection to rounding and a
car behind another is hidden pixel by pixel. Depth is the camera-frame z (metres), inf for sky.
All kernels are numba, single-threaded and deterministic to the bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from sensors.ground import RES, TILE, TILE_SHIFT, WINDOW, TileCache
from sensors.rig import Rig
from sensors.shapes import BEACONS, EMISSIVE_AT_NIGHT, FIXED_COLOUR, N_ROLES, Parts, Role
from sensors.weather import SUN_DIR, Look
from sim.types import EgoState

FOG_DQ = 0.5  # m per fog table entry
FOG_N = 4096
FAR = 5000.0
MID_GREY = 0.5
GRAIN_LEVELS = 4
# int(x + offset) - offset is floor(x) for |x| < offset, without a call to floor
FLOOR_OFFSET_INT = 1 << 24
FLOOR_OFFSET = float(FLOOR_OFFSET_INT)
FIXED_ONE = 4294967296.0


@dataclass(frozen=True)
class CameraFrame:
    """images (C, H, W, 3) uint8; depth (C, H, W) float32 camera z in metres, inf for sky;
    ids (C, H, W) int16 index of the actor seen at each pixel, -1 for ground, sky and scenery."""

    images: np.ndarray
    depth: np.ndarray
    ids: np.ndarray


@numba.njit(cache=True, inline="always")
def _headlight(ex: float, ey: float, ez: float) -> float:
    total = 0.0
    for k in range(2):
        dx = ex - 3.75
        dy = ey - (0.70 if k == 0 else -0.70)
        dz = ez - 0.70
        r2 = dx * dx + dy * dy + dz * dz
        if dx <= 0.0:
            continue
        cos = dx / math.sqrt(r2)
        cone = (cos - 0.80) / 0.20
        if cone <= 0.0:
            continue
        if cone > 1.0:
            cone = 1.0
        total += cone * 25.0 / (r2 + 25.0)
    return total


@numba.njit(cache=True)
def headlight_at(points: np.ndarray) -> np.ndarray:
    """(P,) ego headlight illumination at ego-frame points (P, 3)."""
    out = np.zeros(points.shape[0])
    for p in range(points.shape[0]):
        out[p] = _headlight(points[p, 0], points[p, 1], points[p, 2])
    return out


@numba.njit(cache=True, inline="always")
def _to_u8(x: float, contrast: float) -> np.uint8:
    x = x * (1.0 - contrast) + contrast * MID_GREY
    return np.uint8(min(max(x, 0.0), 1.0) * 255.0 + 0.5)


@numba.njit(cache=True, inline="always")
def _store(rgb: np.ndarray, c: int, v: int, u: int, r: float, g: float, b: float, k: float) -> None:
    r = r * (1.0 - k) + k * MID_GREY
    g = g * (1.0 - k) + k * MID_GREY
    b = b * (1.0 - k) + k * MID_GREY
    rgb[c, v, u, 0] = np.uint8(min(max(r, 0.0), 1.0) * 255.0 + 0.5)
    rgb[c, v, u, 1] = np.uint8(min(max(g, 0.0), 1.0) * 255.0 + 0.5)
    rgb[c, v, u, 2] = np.uint8(min(max(b, 0.0), 1.0) * 255.0 + 0.5)


@numba.njit(cache=True)
def render_ground(
    rgb: np.ndarray,
    depth: np.ndarray,
    ray_w: np.ndarray,
    pos_w: np.ndarray,
    headlight: np.ndarray,
    pool0: np.ndarray,
    pool1: np.ndarray,
    pool2: np.ndarray,
    pool3: np.ndarray,
    window: np.ndarray,
    tx0: int,
    ty0: int,
    coarse: np.ndarray,
    coarse_origin: np.ndarray,
    coarse_res: float,
    light: np.ndarray,
    light_origin: np.ndarray,
    light_res: float,
    albedo: np.ndarray,
    params: np.ndarray,
    sky_h: np.ndarray,
    sky_z: np.ndarray,
    fog_lut: np.ndarray,
    fog_col: np.ndarray,
) -> None:
    """Sky and ground for every pixel of every camera.

    ray_w (C, 3, 3) maps (u, v, 1) to the world-frame ray with camera z = 1 (cameras have no roll, so its
    height and the ground depth are constant along an image row); pos_w (C, 3) camera centres;
    headlight (C, H, W) ego headlight light on the ground (used when its gain is positive); pool0..3 the
    tile pool at its four mip levels, chosen per row by the pixel's footprint on the ground.
    params: ground_light, headlight_gain, lamp_gain, sheen, grain, contrast. By day every surface of a
    row has one colour per grain level, looked up; at night light varies per pixel.
    """
    n_cam, h, w = depth.shape
    n_surf = albedo.shape[0]
    ground_light, head_gain, lamp_gain, sheen, grain, contrast = (
        params[0], params[1], params[2], params[3], params[4], params[5]
    )  # fmt: skip
    night = head_gain > 0.0 or lamp_gain > 0.0
    inv_res = 1.0 / RES
    inv_coarse = 1.0 / coarse_res
    ch, cw = coarse.shape
    lh, lw = light.shape
    n_fog = fog_lut.shape[0]
    row_pal = np.empty((n_surf, GRAIN_LEVELS, 3), dtype=np.uint8)
    row_col = np.empty((n_surf, 3))
    row_cls = np.empty(w, dtype=np.int64)
    row_gl = np.empty(w, dtype=np.int64)
    grain_pattern = _grain_pattern()
    for c in range(n_cam):
        a = ray_w[c]
        px, py, pz = pos_w[c, 0], pos_w[c, 1], pos_w[c, 2]
        for v in range(h):
            dz = a[2, 1] * v + a[2, 2]
            # elevation of the row at the image centre column
            dxc = a[0, 0] * (w / 2) + a[0, 1] * v + a[0, 2]
            dyc = a[1, 0] * (w / 2) + a[1, 1] * v + a[1, 2]
            elev = dz / math.sqrt(dxc * dxc + dyc * dyc + dz * dz)
            t = FAR
            if dz < 0.0:
                t = -pz / dz
            if t >= FAR:
                e = math.sqrt(elev) if elev > 0.0 else 0.0
                r = sky_h[0] * (1 - e) + sky_z[0] * e
                g = sky_h[1] * (1 - e) + sky_z[1] * e
                b = sky_h[2] * (1 - e) + sky_z[2] * e
                cr, cg, cb = _to_u8(r, contrast), _to_u8(g, contrast), _to_u8(b, contrast)
                for u in range(w):
                    depth[c, v, u] = np.inf
                    rgb[c, v, u, 0] = cr
                    rgb[c, v, u, 1] = cg
                    rgb[c, v, u, 2] = cb
                continue
            k = int(t * (1.0 / FOG_DQ))
            if k >= n_fog:
                k = n_fog - 1
            tr = fog_lut[k]
            fres = 1.0 + elev
            fres = sheen * fres * fres * fres * fres
            for s in range(n_surf):
                for ch3 in range(3):
                    base = albedo[s, ch3]
                    add = fres * sky_h[ch3] if s >= 3 else 0.0
                    row_col[s, ch3] = base
                    if not night:
                        for gl in range(GRAIN_LEVELS):
                            lit = ground_light * (1.0 + grain * (gl / (GRAIN_LEVELS - 1) - 0.5))
                            val = (base * lit + add) * tr + fog_col[ch3] * (1 - tr)
                            row_pal[s, gl, ch3] = _to_u8(val, contrast)
            step = t * math.sqrt(a[0, 0] * a[0, 0] + a[1, 0] * a[1, 0]) * inv_res
            level = 0
            while level < 4 and step >= 2.0:
                step *= 0.5
                level += 1
            pool = pool0
            if level == 1:
                pool = pool1
            elif level == 2:
                pool = pool2
            elif level >= 3:
                pool = pool3
            shift = TILE_SHIFT - min(level, 3)
            mask = (TILE >> min(level, 3)) - 1
            lres = inv_res / (1 << min(level, 3))
            gshift = 2 - min(level, 2)
            wx0 = px + t * (a[0, 1] * v + a[0, 2])
            wy0 = py + t * (a[1, 1] * v + a[1, 2])
            sx = t * a[0, 0]
            sy = t * a[1, 0]
            for u in range(w):
                depth[c, v, u] = t
            # texel coordinates in 32.32 fixed point, stepped along the row
            fx0 = int((wx0 * lres + FLOOR_OFFSET) * FIXED_ONE) - (FLOOR_OFFSET_INT << 32)
            fy0 = int((wy0 * lres + FLOOR_OFFSET) * FIXED_ONE) - (FLOOR_OFFSET_INT << 32)
            dfx = int(sx * lres * FIXED_ONE)
            dfy = int(sy * lres * FIXED_ONE)
            for u in range(w):
                ix = (fx0 + u * dfx) >> 32
                iy = (fy0 + u * dfy) >> 32
                gx = (ix >> shift) - tx0
                gy = (iy >> shift) - ty0
                cls = 0
                if level < 4 and 0 <= gx < WINDOW and 0 <= gy < WINDOW:
                    slot = window[gy, gx]
                    if slot >= 0:
                        cls = pool[slot, iy & mask, ix & mask]
                else:
                    wx = wx0 + u * sx
                    wy = wy0 + u * sy
                    ci = int((wx - coarse_origin[0]) * inv_coarse + FLOOR_OFFSET) - FLOOR_OFFSET_INT
                    cj = int((wy - coarse_origin[1]) * inv_coarse + FLOOR_OFFSET) - FLOOR_OFFSET_INT
                    if 0 <= ci < cw and 0 <= cj < ch:
                        cls = coarse[cj, ci]
                row_cls[u] = cls
                row_gl[u] = grain_pattern[(iy >> gshift) & 63, (ix >> gshift) & 63]
            if not night:
                for u in range(w):
                    cls = row_cls[u]
                    gl = row_gl[u]
                    rgb[c, v, u, 0] = row_pal[cls, gl, 0]
                    rgb[c, v, u, 1] = row_pal[cls, gl, 1]
                    rgb[c, v, u, 2] = row_pal[cls, gl, 2]
                continue
            for u in range(w):
                cls = row_cls[u]
                wx = wx0 + u * sx
                wy = wy0 + u * sy
                lit = ground_light + head_gain * headlight[c, v, u]
                li = int(math.floor((wx - light_origin[0]) / light_res))
                lj = int(math.floor((wy - light_origin[1]) / light_res))
                if 0 <= li < lw and 0 <= lj < lh:
                    lit += lamp_gain * light[lj, li]
                lit *= 1.0 + grain * (row_gl[u] / (GRAIN_LEVELS - 1) - 0.5)
                for ch3 in range(3):
                    add = fres * sky_h[ch3] * lit if cls >= 3 else 0.0
                    val = (row_col[cls, ch3] * lit + add) * tr + fog_col[ch3] * (1 - tr)
                    rgb[c, v, u, ch3] = _to_u8(val, contrast)


@numba.njit(cache=True)
def _grain_pattern() -> np.ndarray:
    out = np.empty((64, 64), dtype=np.int64)
    for j in range(64):
        for i in range(64):
            x = np.uint64(j * 64 + i + 1) * np.uint64(0x9E3779B97F4A7C15)
            x = (x ^ (x >> np.uint64(29))) * np.uint64(0xBF58476D1CE4E5B9)
            x = x ^ (x >> np.uint64(32))
            out[j, i] = np.int64(x % np.uint64(GRAIN_LEVELS))
    return out


@numba.njit(cache=True)
def render_parts(
    rgb: np.ndarray,
    depth: np.ndarray,
    ids: np.ndarray,
    world2cam: np.ndarray,
    intr: np.ndarray,
    near: float,
    centre: np.ndarray,
    yaw: np.ndarray,
    half: np.ndarray,
    face_rgb: np.ndarray,
    owner: np.ndarray,
    fog_lut: np.ndarray,
    fog_col: np.ndarray,
    contrast: float,
    mode: int,
    stamp: np.ndarray,
    counts: np.ndarray,
) -> None:
    """Rasterise boxes into every camera.

    mode 0: depth-tested shading into rgb/depth/ids. mode 1: per-owner coverage ignoring other owners,
    counted into counts (N, C) with the scratch buffer stamp (C, H, W) (labels' unoccluded areas).
    """
    n_cam, h, w = depth.shape
    n_fog = fog_lut.shape[0]
    poly = np.empty((10, 3))
    tmp = np.empty((10, 3))
    pu = np.empty(10)
    pv = np.empty(10)
    axes = np.empty((3, 3))
    for c in range(n_cam):
        rot = world2cam[c, :, :3]
        tr = world2cam[c, :, 3]
        fx, fy, cx, cy = intr[c, 0, 0], intr[c, 1, 1], intr[c, 0, 2], intr[c, 1, 2]
        nl = math.sqrt(fx * fx + cx * cx)
        nr = math.sqrt(fx * fx + (w - 1 - cx) ** 2)
        nt = math.sqrt(fy * fy + cy * cy)
        nb = math.sqrt(fy * fy + (h - 1 - cy) ** 2)
        for bi in range(yaw.shape[0]):
            cwx, cwy, cwz = centre[bi, 0], centre[bi, 1], centre[bi, 2]
            p0 = rot[0, 0] * cwx + rot[0, 1] * cwy + rot[0, 2] * cwz + tr[0]
            p1 = rot[1, 0] * cwx + rot[1, 1] * cwy + rot[1, 2] * cwz + tr[1]
            p2 = rot[2, 0] * cwx + rot[2, 1] * cwy + rot[2, 2] * cwz + tr[2]
            hx, hy, hz = half[bi, 0], half[bi, 1], half[bi, 2]
            radius = math.sqrt(hx * hx + hy * hy + hz * hz)
            if p2 + radius < near:
                continue
            if (fx * p0 + cx * p2) / nl < -radius or (-fx * p0 + (w - 1 - cx) * p2) / nr < -radius:
                continue
            if (fy * p1 + cy * p2) / nt < -radius or (-fy * p1 + (h - 1 - cy) * p2) / nb < -radius:
                continue
            cs, sn = math.cos(yaw[bi]), math.sin(yaw[bi])
            for k in range(3):
                axes[0, k] = (rot[k, 0] * cs + rot[k, 1] * sn) * hx
                axes[1, k] = (-rot[k, 0] * sn + rot[k, 1] * cs) * hy
                axes[2, k] = rot[k, 2] * hz
            ob = owner[bi]
            for f in range(6):
                ai = f // 2
                sg = 1.0 if f % 2 == 0 else -1.0
                bj = (ai + 1) % 3
                ck = (ai + 2) % 3
                fc0 = p0 + sg * axes[ai, 0]
                fc1 = p1 + sg * axes[ai, 1]
                fc2 = p2 + sg * axes[ai, 2]
                n0, n1, n2 = sg * axes[ai, 0], sg * axes[ai, 1], sg * axes[ai, 2]
                dpl = n0 * fc0 + n1 * fc1 + n2 * fc2
                if dpl >= 0.0:
                    continue  # back face
                # face corners, cyclic
                nv = 4
                for q in range(4):
                    s1 = 1.0 if q == 0 or q == 3 else -1.0
                    s2 = 1.0 if q < 2 else -1.0
                    poly[q, 0] = fc0 + s1 * axes[bj, 0] + s2 * axes[ck, 0]
                    poly[q, 1] = fc1 + s1 * axes[bj, 1] + s2 * axes[ck, 1]
                    poly[q, 2] = fc2 + s1 * axes[bj, 2] + s2 * axes[ck, 2]
                # clip against z >= near
                m = 0
                for q in range(nv):
                    q2 = (q + 1) % nv
                    za, zb = poly[q, 2], poly[q2, 2]
                    if za >= near:
                        for k in range(3):
                            tmp[m, k] = poly[q, k]
                        m += 1
                    if (za >= near) != (zb >= near):
                        s = (near - za) / (zb - za)
                        for k in range(3):
                            tmp[m, k] = poly[q, k] + s * (poly[q2, k] - poly[q, k])
                        m += 1
                if m < 3:
                    continue
                vmin, vmax = 1e30, -1e30
                for q in range(m):
                    pu[q] = fx * tmp[q, 0] / tmp[q, 2] + cx
                    pv[q] = fy * tmp[q, 1] / tmp[q, 2] + cy
                    vmin = min(vmin, pv[q])
                    vmax = max(vmax, pv[q])
                r0 = max(0, int(math.ceil(vmin)))
                r1 = min(h - 1, int(math.ceil(vmax)) - 1)
                if r0 > r1:
                    continue
                ia = n0 / fx / dpl
                ib = n1 / fy / dpl
                ic = (n2 - n0 * cx / fx - n1 * cy / fy) / dpl
                col0, col1, col2 = face_rgb[bi, f, 0], face_rgb[bi, f, 1], face_rgb[bi, f, 2]
                for v in range(r0, r1 + 1):
                    xl, xr = 1e30, -1e30
                    for q in range(m):
                        q2 = (q + 1) % m
                        ya, yb = pv[q], pv[q2]
                        if (ya <= v < yb) or (yb <= v < ya):
                            x = pu[q] + (v - ya) * (pu[q2] - pu[q]) / (yb - ya)
                            xl = min(xl, x)
                            xr = max(xr, x)
                    u0 = max(0, int(math.ceil(xl)))
                    u1 = min(w - 1, int(math.ceil(xr)) - 1)
                    for u in range(u0, u1 + 1):
                        if mode == 1:
                            if stamp[c, v, u] != ob:
                                stamp[c, v, u] = ob
                                counts[ob, c] += 1
                            continue
                        iz = ia * u + ib * v + ic
                        if iz <= 0.0:
                            continue
                        z = np.float32(1.0 / iz)
                        if z >= depth[c, v, u]:
                            continue
                        depth[c, v, u] = z
                        ids[c, v, u] = ob
                        kk = int(z * (1.0 / FOG_DQ))
                        if kk >= n_fog:
                            kk = n_fog - 1
                        t = fog_lut[kk]
                        _store(
                            rgb, c, v, u,
                            col0 * t + fog_col[0] * (1 - t),
                            col1 * t + fog_col[1] * (1 - t),
                            col2 * t + fog_col[2] * (1 - t),
                            contrast,
                        )  # fmt: skip


def face_colours(
    parts: Parts,
    role_rgb: np.ndarray,
    light_on: np.ndarray,
    look: Look,
    ego: EgoState,
    tiles: TileCache,
    time: float,
) -> np.ndarray:
    """(B, 6, 3) float32 lit colour of every face: sun and sky light, at night the ego headlights and
    street lamps at the part centre; lights glow at night, beacons flash while `light_on`.

    role_rgb (N, N_ROLES, 3) per actor; scenery parts (owner -1) use the fixed colours.
    """
    fixed = np.zeros((1, N_ROLES, 3))
    for role, colour in FIXED_COLOUR.items():
        fixed[0, role] = colour
    table = np.concatenate([role_rgb, fixed])
    owner = np.where(parts.owner < 0, len(role_rgb), parts.owner)
    albedo = table[owner[:, None], parts.roles]  # (B, 6, 3)
    c, s = np.cos(parts.yaw), np.sin(parts.yaw)
    zero, one = np.zeros_like(c), np.ones_like(c)
    normals = np.stack(
        [
            np.stack([c, s, zero], -1),
            np.stack([-c, -s, zero], -1),
            np.stack([-s, c, zero], -1),
            np.stack([s, -c, zero], -1),
            np.stack([zero, zero, one], -1),
            np.stack([zero, zero, -one], -1),
        ],
        axis=1,
    )  # (B, 6, 3)
    shade = look.ambient + look.sun * np.maximum(normals @ SUN_DIR, 0.0)
    if look.night:
        scene = tiles.scene
        li = ((parts.centre[:, 0] - scene.light_origin[0]) / scene.light_res).astype(np.int64)
        lj = ((parts.centre[:, 1] - scene.light_origin[1]) / scene.light_res).astype(np.int64)
        ok = (li >= 0) & (li < scene.light.shape[1]) & (lj >= 0) & (lj < scene.light.shape[0])
        lamp = np.zeros(len(li))
        lamp[ok] = scene.light[lj[ok], li[ok]]
        rel = parts.centre[:, :2] - np.array([ego.x, ego.y])
        cy, sy = np.cos(ego.yaw), np.sin(ego.yaw)
        local = np.stack(
            [cy * rel[:, 0] + sy * rel[:, 1], -sy * rel[:, 0] + cy * rel[:, 1], parts.centre[:, 2]], 1
        )
        head = headlight_at(local)
        # faces turned towards the ego catch its headlights
        towards = np.maximum(-(normals[..., :2] @ np.array([cy, sy])), 0.0)
        shade = (
            shade
            + look.lamp_gain * lamp[:, None]
            + 0.5 * look.headlight_gain * head[:, None] * (0.2 + towards)
        )
    out = albedo * shade[..., None]
    roles = parts.roles
    if look.night:
        glow = np.isin(roles, [int(r) for r in EMISSIVE_AT_NIGHT])
        out = np.where(glow[..., None], np.minimum(albedo * 1.4, 1.0), out)
    lit = np.zeros(len(owner), dtype=bool)
    actor = parts.owner >= 0
    lit[actor] = light_on[parts.owner[actor]]
    phase = int(np.floor(time * 3.0)) % 2
    on_role = int(Role.BEACON_RED) if phase == 0 else int(Role.BEACON_BLUE)
    beacon = np.isin(roles, [int(r) for r in BEACONS])
    flashing = beacon & lit[:, None] & (roles == on_role)
    out = np.where(beacon[..., None], albedo * 0.35 * shade[..., None], out)
    out = np.where(flashing[..., None], albedo, out)
    return np.ascontiguousarray(out, dtype=np.float32)


class CameraRenderer:
    """Renders the rig's cameras for an ego pose: `render` (images, depth, actor ids) and `coverage`."""

    def __init__(self, rig: Rig) -> None:
        self.rig = rig
        self.n = len(rig.cameras)
        self.height, self.width = rig.image_size if self.n else (0, 0)
        self.intrinsics = np.ascontiguousarray(rig.intrinsics)
        self.cam2ego = np.ascontiguousarray(rig.cam2ego)
        k_inv = np.linalg.inv(self.intrinsics) if self.n else np.zeros((0, 3, 3))
        self._ray_e = np.ascontiguousarray(self.cam2ego[:, :3, :3] @ k_inv)
        self._pos_e = np.ascontiguousarray(self.cam2ego[:, :3, 3])
        self._headlights: np.ndarray | None = None
        self._no_headlight = np.zeros((1, 1, 1), dtype=np.float32)

    def _headlight_map(self) -> np.ndarray:
        """(C, H, W) ego headlight light on the ground seen by each pixel (fixed to the ego)."""
        if self._headlights is None:
            v, u = np.mgrid[0 : self.height, 0 : self.width]
            pix = np.stack([u, v, np.ones_like(u)], axis=-1).reshape(-1, 3).astype(np.float64)
            maps = []
            for c in range(self.n):
                ray = pix @ self._ray_e[c].T
                with np.errstate(divide="ignore", invalid="ignore"):
                    t = np.where(ray[:, 2] < 0, -self._pos_e[c, 2] / ray[:, 2], np.nan)
                ground = self._pos_e[c] + t[:, None] * ray
                ground[:, 2] = 0.0
                light = np.where(np.isfinite(t), headlight_at(np.nan_to_num(ground)), 0.0)
                maps.append(light.reshape(self.height, self.width))
            self._headlights = np.ascontiguousarray(np.array(maps), dtype=np.float32)
        return self._headlights

    def world2cam(self, ego: EgoState) -> np.ndarray:
        """(C, 3, 4) world-to-camera transforms."""
        cam2world = ego.ego2world()[None] @ self.cam2ego
        rot = np.transpose(cam2world[:, :3, :3], (0, 2, 1))
        t = -rot @ cam2world[:, :3, 3:4]
        return np.ascontiguousarray(np.concatenate([rot, t], axis=2))

    def render(
        self, ego: EgoState, tiles: TileCache, parts: Parts, face_rgb: np.ndarray, look: Look
    ) -> CameraFrame:
        """Images, depth and actor ids of all cameras (before post-processing)."""
        c, h, w = self.n, self.height, self.width
        rgb = np.empty((c, h, w, 3), dtype=np.uint8)
        depth = np.empty((c, h, w), dtype=np.float32)
        ids = np.full((c, h, w), -1, dtype=np.int16)
        if c == 0:
            return CameraFrame(rgb, depth, ids)
        ego2world = ego.ego2world()
        ray_w = np.ascontiguousarray(ego2world[None, :3, :3] @ self._ray_e)
        pos_w = np.ascontiguousarray(
            (ego2world[None, :3, :3] @ self._pos_e[..., None])[..., 0] + ego2world[:3, 3]
        )
        window, tx0, ty0 = tiles.window(ego.x, ego.y)
        scene = tiles.scene
        fog_lut = np.exp(-look.fog_density * np.arange(FOG_N) * FOG_DQ).astype(np.float32)
        fog_col = np.asarray(look.fog_colour, dtype=np.float64)
        params = np.array(
            [look.ground_light, look.headlight_gain, look.lamp_gain, look.sheen, look.grain, look.contrast]
        )
        render_ground(
            rgb, depth, ray_w, pos_w, self._headlight_map() if look.night else self._no_headlight,
            tiles.pool, *tiles.mips, window, tx0, ty0,
            scene.coarse, np.array(scene.coarse_origin), scene.coarse_res,
            scene.light, np.array(scene.light_origin), scene.light_res,
            look.albedo.astype(np.float64), params,
            np.asarray(look.sky_horizon, dtype=np.float64), np.asarray(look.sky_zenith, dtype=np.float64),
            fog_lut, fog_col,
        )  # fmt: skip
        if len(parts):
            render_parts(
                rgb, depth, ids, self.world2cam(ego), self.intrinsics, self.rig.near_plane,
                parts.centre, parts.yaw, parts.half, face_rgb, parts.owner,
                fog_lut, fog_col, look.contrast, 0,
                np.zeros((1, 1, 1), dtype=np.int32), np.zeros((1, 1), dtype=np.int64),
            )  # fmt: skip
        return CameraFrame(rgb, depth, ids)

    def coverage(self, ego: EgoState, parts: Parts, n_actors: int) -> np.ndarray:
        """(N, C) pixels each actor would cover in each camera with nothing else in the scene."""
        counts = np.zeros((n_actors, self.n), dtype=np.int64)
        keep = parts.owner >= 0
        if self.n == 0 or not keep.any():
            return counts
        stamp = np.full((self.n, self.height, self.width), -1, dtype=np.int32)
        dummy = np.zeros((self.n, self.height, self.width), dtype=np.float32)
        render_parts(
            np.zeros((1, 1, 1, 3), dtype=np.uint8), dummy, np.zeros((1, 1, 1), dtype=np.int16),
            self.world2cam(ego), self.intrinsics, self.rig.near_plane,
            parts.centre[keep], parts.yaw[keep], parts.half[keep],
            np.zeros((int(keep.sum()), 6, 3), dtype=np.float32), parts.owner[keep],
            np.ones(1, dtype=np.float32), np.zeros(3), 0.0, 1, stamp, counts,
        )  # fmt: skip
        return counts


def project_points(
    points_ego: np.ndarray, intrinsics: np.ndarray, cam2ego: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Project ego-frame points (P, 3) into every camera: pixels (C, P, 2) and camera depth (C, P)."""
    ego2cam = np.linalg.inv(cam2ego)
    cam = np.einsum("cij,pj->cpi", ego2cam[:, :3, :3], points_ego) + ego2cam[:, None, :3, 3]
    uvw = np.einsum("cij,cpj->cpi", intrinsics, cam)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[..., :2] / uvw[..., 2:3]
    return uv, cam[..., 2]
