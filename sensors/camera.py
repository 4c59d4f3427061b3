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
import sys
from dataclasses import dataclass

import numba
import numpy as np

from sensors.ground import (
    GRAIN,
    GRAIN_LEVELS,
    GRAIN_SHIFT,
    GRAIN_SIDE,
    RES,
    TILE,
    TILE_SHIFT,
    WINDOW,
    TileCache,
)
from sensors.rig import Rig
from sensors.shapes import BEACONS, EMISSIVE_AT_NIGHT, FIXED_TABLE, N_ROLES, Parts, Role
from sensors.weather import SUN_DIR, Look
from sim.types import EgoState

FOG_DQ = 0.5  # m per fog table entry
FOG_N = 4096
FAR = 5000.0
MID_GREY = 0.5
# int(x + offset) - offset is floor(x) for |x| < offset, without a call to floor
FLOOR_OFFSET_INT = 1 << 24
FLOOR_OFFSET = float(FLOOR_OFFSET_INT)
FIXED_ONE = 4294967296.0
LITTLE_ENDIAN = sys.byteorder == "little"
SPARE_FRAMES = 3  # output buffer sets a renderer keeps for reuse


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


@numba.njit(cache=True)
def _face_buffers(n_boxes: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Room for the faces `_camera_faces` finds: face_id, face_n, face_uv, face_rows, face_plane."""
    n_max = 6 * n_boxes
    return (
        np.empty(n_max, dtype=np.int64),
        np.empty(n_max, dtype=np.int64),
        np.empty((n_max, 10, 2)),
        np.empty((n_max, 2), dtype=np.int64),
        np.empty((n_max, 3)),
    )


@numba.njit(cache=True, error_model="numpy")
def _camera_faces(
    c: int,
    h: int,
    w: int,
    world2cam: np.ndarray,
    intr: np.ndarray,
    near: float,
    centre: np.ndarray,
    yaw: np.ndarray,
    half: np.ndarray,
    face_id: np.ndarray,
    face_n: np.ndarray,
    face_uv: np.ndarray,
    face_rows: np.ndarray,
    face_plane: np.ndarray,
) -> int:
    """The box faces that camera c sees, in box then face order; returns their number F.

    Per face: face_id box * 6 + face, face_n and face_uv (F, 10, 2) its polygon clipped at the near plane
    in pixels, face_rows its first and last image row, face_plane (a, b, c) with 1/z = a u + b v + c.
    """
    fx, fy, cx, cy = intr[c, 0, 0], intr[c, 1, 1], intr[c, 0, 2], intr[c, 1, 2]
    rot = world2cam[c, :, :3]
    tr = world2cam[c, :, 3]
    nl = math.sqrt(fx * fx + cx * cx)
    nr = math.sqrt(fx * fx + (w - 1 - cx) ** 2)
    nt = math.sqrt(fy * fy + cy * cy)
    nb = math.sqrt(fy * fy + (h - 1 - cy) ** 2)
    poly = np.empty((4, 3))
    tmp = np.empty((10, 3))
    axes = np.empty((3, 3))
    n_faces = 0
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
            for q in range(4):
                s1 = 1.0 if q == 0 or q == 3 else -1.0
                s2 = 1.0 if q < 2 else -1.0
                poly[q, 0] = fc0 + s1 * axes[bj, 0] + s2 * axes[ck, 0]
                poly[q, 1] = fc1 + s1 * axes[bj, 1] + s2 * axes[ck, 1]
                poly[q, 2] = fc2 + s1 * axes[bj, 2] + s2 * axes[ck, 2]
            # clip against z >= near
            m = 0
            for q in range(4):
                q2 = (q + 1) % 4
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
                face_uv[n_faces, q, 0] = fx * tmp[q, 0] / tmp[q, 2] + cx
                face_uv[n_faces, q, 1] = fy * tmp[q, 1] / tmp[q, 2] + cy
                vmin = min(vmin, face_uv[n_faces, q, 1])
                vmax = max(vmax, face_uv[n_faces, q, 1])
            r0 = max(0, int(math.ceil(vmin)))
            r1 = min(h - 1, int(math.ceil(vmax)) - 1)
            if r0 > r1:
                continue
            face_id[n_faces] = bi * 6 + f
            face_n[n_faces] = m
            face_rows[n_faces, 0], face_rows[n_faces, 1] = r0, r1
            face_plane[n_faces, 0] = n0 / fx / dpl
            face_plane[n_faces, 1] = n1 / fy / dpl
            face_plane[n_faces, 2] = (n2 - n0 * cx / fx - n1 * cy / fy) / dpl
            n_faces += 1
    return n_faces


@numba.njit(cache=True, inline="always")
def _face_span(face_uv: np.ndarray, j: int, m: int, v: int, w: int) -> tuple[int, int]:
    """First and last pixel of image row v inside face j's polygon face_uv[j, :m] (empty when the first
    is larger)."""
    xl, xr = 1e30, -1e30
    for q in range(m):
        q2 = (q + 1) % m
        ya, yb = face_uv[j, q, 1], face_uv[j, q2, 1]
        if (ya <= v < yb) or (yb <= v < ya):
            x = face_uv[j, q, 0] + (v - ya) * (face_uv[j, q2, 0] - face_uv[j, q, 0]) / (yb - ya)
            xl = min(xl, x)
            xr = max(xr, x)
    return max(0, int(math.ceil(xl))), min(w - 1, int(math.ceil(xr)) - 1)


@numba.njit(cache=True, error_model="numpy")
def render_cameras(
    rgb: np.ndarray,
    depth: np.ndarray,
    ids: np.ndarray,
    ray_w: np.ndarray,
    pos_w: np.ndarray,
    headlight: np.ndarray,
    pools: tuple[np.ndarray, ...],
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
    world2cam: np.ndarray,
    intr: np.ndarray,
    near: float,
    centre: np.ndarray,
    yaw: np.ndarray,
    half: np.ndarray,
    face_rgb: np.ndarray,
    owner: np.ndarray,
) -> None:
    """Sky, ground and boxes for every pixel of every camera, row by row: a row's buffers stay in cache
    while its ground and then the faces crossing it are drawn (each pixel sees the faces in box then
    face order, as if they were drawn one after the other).

    ray_w (C, 3, 3) maps (u, v, 1) to the world-frame ray with camera z = 1 (cameras have no roll, so its
    height and the ground depth are constant along an image row); pos_w (C, 3) camera centres;
    headlight (C, H, W) ego headlight light on the ground (used when its gain is positive); pools the
    tile pool's shade indices at its four mip levels (slots, side * side), chosen per row by the pixel's
    footprint on the ground. params: ground_light, headlight_gain, lamp_gain, sheen, grain, contrast.
    By day every surface of a row has one colour per grain level, looked up; at night light varies per
    pixel. Boxes: world2cam (C, 3, 4), intr (C, 3, 3), centre, yaw, half, face_rgb (B, 6, 3), owner (B,).

    The per-row work is written out in the loop body or inlined (`inline="always"`): a call that takes
    arrays, or a view, costs atomic reference count updates at each row.
    """
    n_cam, h, w = depth.shape
    n_surf = albedo.shape[0]
    n_fog = fog_lut.shape[0]
    ground_light, head_gain, lamp_gain, sheen, grain, contrast = (
        params[0], params[1], params[2], params[3], params[4], params[5]
    )  # fmt: skip
    night = head_gain > 0.0 or lamp_gain > 0.0
    keep = 1.0 - contrast
    grey = contrast * MID_GREY
    inv_res = 1.0 / RES
    inv_coarse = 1.0 / coarse_res
    ch, cw = coarse.shape
    co0, co1 = coarse_origin[0], coarse_origin[1]
    lh, lw = light.shape
    ox, oy = light_origin[0], light_origin[1]
    # dividing by a power of two and multiplying by its reciprocal round alike
    light_pow2 = math.frexp(light_res)[0] == 0.5
    inv_light = 1.0 / light_res
    gmask = GRAIN_SIDE - 1
    flat = rgb.reshape((n_cam, h, w * 3))
    # per shade index: the grain's light factor, wet surface, albedo
    n_shade = n_surf * GRAIN_LEVELS
    shade_gain = np.empty(n_shade)
    shade_wet = np.empty(n_shade, dtype=np.bool_)
    shade_albedo = np.empty((n_shade, 3))
    for sd in range(n_shade):
        cls, gl = sd // GRAIN_LEVELS, sd % GRAIN_LEVELS
        shade_gain[sd] = 1.0 + grain * (gl / (GRAIN_LEVELS - 1) - 0.5)
        shade_wet[sd] = cls >= 3
        for ch3 in range(3):
            shade_albedo[sd, ch3] = albedo[cls, ch3]
    # the day palette (also as words of three bytes), kept while rows share their fog step and sheen term
    pal = np.empty(n_shade * 3, dtype=np.uint8)
    pal32 = np.empty(n_shade, dtype=np.uint32)
    packed = LITTLE_ENDIAN and w % 4 == 0
    words = rgb.reshape(-1).view(np.uint32) if packed else np.empty(0, dtype=np.uint32)
    pal_k, pal_fres = -1, 0.0
    shade = np.empty(w, dtype=np.uint8)
    texel = np.empty(w, dtype=np.int64)
    lamp_i = np.empty(w, dtype=np.int64)
    lamp_j = np.empty(w, dtype=np.int64)
    lit_row = np.empty(w)
    wet = np.empty(w, dtype=np.bool_)
    base0 = np.empty(w)
    base1 = np.empty(w)
    base2 = np.empty(w)
    face_id, face_n, face_uv, face_rows, face_plane = _face_buffers(yaw.shape[0])
    # the last fog step each face was coloured for, and those colours
    face_kk = np.empty(len(face_id), dtype=np.int64)
    face_col = np.empty((len(face_id), 3), dtype=np.uint8)
    active = np.empty(len(face_id), dtype=np.int64)
    span_z = np.empty(w, dtype=np.float32)
    span_hit = np.empty(w, dtype=np.bool_)
    for c in range(n_cam):
        a00, a01, a02 = ray_w[c, 0, 0], ray_w[c, 0, 1], ray_w[c, 0, 2]
        a10, a11, a12 = ray_w[c, 1, 0], ray_w[c, 1, 1], ray_w[c, 1, 2]
        a21, a22 = ray_w[c, 2, 1], ray_w[c, 2, 2]
        px, py, pz = pos_w[c, 0], pos_w[c, 1], pos_w[c, 2]
        foot = math.sqrt(a00 * a00 + a10 * a10)
        n_faces = _camera_faces(
            c, h, w, world2cam, intr, near, centre, yaw, half, face_id, face_n, face_uv, face_rows, face_plane
        )
        by_row = np.argsort(face_rows[:n_faces, 0], kind="mergesort")
        face_kk[:n_faces] = -1
        n_active = 0
        nxt = 0
        for v in range(h):
            dz = a21 * v + a22
            # elevation of the row at the image centre column
            dxc = a00 * (w / 2) + a01 * v + a02
            dyc = a10 * (w / 2) + a11 * v + a12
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
                    flat[c, v, 3 * u] = cr
                    flat[c, v, 3 * u + 1] = cg
                    flat[c, v, 3 * u + 2] = cb
            else:
                fog_k = int(t * (1.0 / FOG_DQ))
                if fog_k >= n_fog:
                    fog_k = n_fog - 1
                tr = fog_lut[fog_k]
                fres = 1.0 + elev
                fres = sheen * fres * fres * fres * fres
                if not night and (fog_k != pal_k or fres != pal_fres):
                    pal_k, pal_fres = fog_k, fres
                    for s in range(n_surf):
                        for ch3 in range(3):
                            base = albedo[s, ch3]
                            add = fres * sky_h[ch3] if s >= 3 else 0.0
                            for gl in range(GRAIN_LEVELS):
                                lit = ground_light * (1.0 + grain * (gl / (GRAIN_LEVELS - 1) - 0.5))
                                val = (base * lit + add) * tr + fog_col[ch3] * (1 - tr)
                                pal[3 * (s * GRAIN_LEVELS + gl) + ch3] = _to_u8(val, contrast)
                    for q in range(n_shade):
                        r, g, b = np.uint32(pal[3 * q]), np.uint32(pal[3 * q + 1]), np.uint32(pal[3 * q + 2])
                        pal32[q] = r | (g << 8) | (b << 16)
                step = t * foot * inv_res
                level = 0
                while level < 4 and step >= 2.0:
                    step *= 0.5
                    level += 1
                lv = min(level, 3)
                pool = pools[lv]
                lres = inv_res / (1 << lv)
                wx0 = px + t * (a01 * v + a02)
                wy0 = py + t * (a11 * v + a12)
                sx = t * a00
                sy = t * a10
                tf = np.float32(t)
                for u in range(w):
                    depth[c, v, u] = tf
                # texel coordinates in 32.32 fixed point, stepped along the row
                fx = int((wx0 * lres + FLOOR_OFFSET) * FIXED_ONE) - (FLOOR_OFFSET_INT << 32)
                fy = int((wy0 * lres + FLOOR_OFFSET) * FIXED_ONE) - (FLOOR_OFFSET_INT << 32)
                dfx = int(sx * lres * FIXED_ONE)
                dfy = int(sy * lres * FIXED_ONE)
                # shade index (class * GRAIN_LEVELS + grain level) of every pixel, the row walked in runs
                # that stay on one tile (found from where the fixed-point coordinates cross a tile
                # edge), so that a run reads its tile without per-pixel window look-ups
                shift = TILE_SHIFT - lv
                mask = (TILE >> lv) - 1
                side = mask + 1
                edge = 32 + shift
                gshift = GRAIN_SHIFT[level]
                u = 0
                while u < w:
                    ix = fx >> 32
                    iy = fy >> 32
                    tgx = ix >> shift
                    tgy = iy >> shift
                    gx = tgx - tx0
                    gy = tgy - ty0
                    if level < 4 and 0 <= gx < WINDOW and 0 <= gy < WINDOW:
                        n = w - u
                        if dfx > 0:
                            n = min(n, (((tgx + 1) << edge) - fx + dfx - 1) // dfx)
                        elif dfx < 0:
                            n = min(n, (fx - (tgx << edge)) // -dfx + 1)
                        if dfy > 0:
                            n = min(n, (((tgy + 1) << edge) - fy + dfy - 1) // dfy)
                        elif dfy < 0:
                            n = min(n, (fy - (tgy << edge)) // -dfy + 1)
                        slot = window[gy, gx]
                        if slot >= 0:
                            # indices first, in a loop without loads, then the reads
                            fxk, fyk = fx, fy
                            for k in range(n):
                                lx = (fxk >> 32) & mask
                                ly = (fyk >> 32) & mask
                                texel[k] = ly * side + lx
                                fxk += dfx
                                fyk += dfy
                            for k in range(n):
                                shade[u + k] = pool[slot, texel[k]]
                        else:
                            for k in range(n):
                                gi = ((fy + k * dfy) >> 32 >> gshift) & gmask
                                gj = ((fx + k * dfx) >> 32 >> gshift) & gmask
                                shade[u + k] = GRAIN[gi, gj]
                        fx += n * dfx
                        fy += n * dfy
                        u += n
                    else:
                        # beyond the fine window: the coarse texture, one pixel at a time
                        ci = int((wx0 + u * sx - co0) * inv_coarse + FLOOR_OFFSET) - FLOOR_OFFSET_INT
                        cj = int((wy0 + u * sy - co1) * inv_coarse + FLOOR_OFFSET) - FLOOR_OFFSET_INT
                        cls = 0
                        if 0 <= ci < cw and 0 <= cj < ch:
                            cls = coarse[cj, ci]
                        shade[u] = cls * GRAIN_LEVELS + GRAIN[(iy >> gshift) & gmask, (ix >> gshift) & gmask]
                        fx += dfx
                        fy += dfy
                        u += 1
                if not night and packed:
                    # four pixels are three little-endian words: r0 g0 b0 r1 | g1 b1 r2 g2 | b2 r3 g3 b3
                    o = (c * h + v) * (3 * w // 4)
                    for q in range(w // 4):
                        p0, p1 = pal32[shade[4 * q]], pal32[shade[4 * q + 1]]
                        p2, p3 = pal32[shade[4 * q + 2]], pal32[shade[4 * q + 3]]
                        words[o + 3 * q] = p0 | (p1 << 24)
                        words[o + 3 * q + 1] = (p1 >> 8) | (p2 << 16)
                        words[o + 3 * q + 2] = (p2 >> 16) | (p3 << 8)
                elif not night:
                    for u in range(w):
                        p = 3 * shade[u]
                        flat[c, v, 3 * u] = pal[p]
                        flat[c, v, 3 * u + 1] = pal[p + 1]
                        flat[c, v, 3 * u + 2] = pal[p + 2]
                else:
                    for u in range(w):
                        lit_row[u] = ground_light + head_gain * headlight[c, v, u]
                    if light_pow2:
                        for u in range(w):
                            lamp_i[u] = int(math.floor((wx0 + u * sx - ox) * inv_light))
                            lamp_j[u] = int(math.floor((wy0 + u * sy - oy) * inv_light))
                    else:
                        for u in range(w):
                            lamp_i[u] = int(math.floor((wx0 + u * sx - ox) / light_res))
                            lamp_j[u] = int(math.floor((wy0 + u * sy - oy) / light_res))
                    # table reads here, so that the colour loop below has none and vectorises
                    for u in range(w):
                        li, lj = lamp_i[u], lamp_j[u]
                        lit = lit_row[u]
                        if 0 <= li < lw and 0 <= lj < lh:
                            lit += lamp_gain * light[lj, li]
                        sd = shade[u]
                        lit_row[u] = lit * shade_gain[sd]
                        wet[u] = shade_wet[sd]
                        base0[u] = shade_albedo[sd, 0]
                        base1[u] = shade_albedo[sd, 1]
                        base2[u] = shade_albedo[sd, 2]
                    sh0, sh1, sh2 = fres * sky_h[0], fres * sky_h[1], fres * sky_h[2]
                    fog0, fog1, fog2 = fog_col[0] * (1 - tr), fog_col[1] * (1 - tr), fog_col[2] * (1 - tr)
                    for u in range(w):
                        lit = lit_row[u]
                        add0 = sh0 * lit if wet[u] else 0.0
                        add1 = sh1 * lit if wet[u] else 0.0
                        add2 = sh2 * lit if wet[u] else 0.0
                        x0 = ((base0[u] * lit + add0) * tr + fog0) * keep + grey
                        x1 = ((base1[u] * lit + add1) * tr + fog1) * keep + grey
                        x2 = ((base2[u] * lit + add2) * tr + fog2) * keep + grey
                        flat[c, v, 3 * u] = np.uint8(min(max(x0, 0.0), 1.0) * 255.0 + 0.5)
                        flat[c, v, 3 * u + 1] = np.uint8(min(max(x1, 0.0), 1.0) * 255.0 + 0.5)
                        flat[c, v, 3 * u + 2] = np.uint8(min(max(x2, 0.0), 1.0) * 255.0 + 0.5)
            for u in range(w):
                ids[c, v, u] = -1
            # faces starting on this row join the active ones, kept in box then face order
            while nxt < n_faces and face_rows[by_row[nxt], 0] == v:
                j = by_row[nxt]
                nxt += 1
                pos = n_active
                while pos > 0 and active[pos - 1] > j:
                    active[pos] = active[pos - 1]
                    pos -= 1
                active[pos] = j
                n_active += 1
            for ka in range(n_active):
                j = active[ka]
                u0, u1 = _face_span(face_uv, j, face_n[j], v, w)
                ia, ibv, ic = face_plane[j, 0], face_plane[j, 1] * v, face_plane[j, 2]
                bi, f = face_id[j] // 6, face_id[j] % 6
                ob = owner[bi]
                # depths and depth tests first, in a loop that vectorises, then the writes
                for k in range(u1 - u0 + 1):
                    iz = ia * (u0 + k) + ibv + ic
                    z = np.float32(1.0 / iz)
                    span_z[k] = z
                    span_hit[k] = not (iz <= 0.0) and not (z >= depth[c, v, u0 + k])
                last_kk = face_kk[j]
                c0, c1, c2 = face_col[j, 0], face_col[j, 1], face_col[j, 2]
                for k in range(u1 - u0 + 1):
                    if not span_hit[k]:
                        continue
                    u = u0 + k
                    z = span_z[k]
                    depth[c, v, u] = z
                    ids[c, v, u] = ob
                    kk = int(z * (1.0 / FOG_DQ))
                    if kk >= n_fog:
                        kk = n_fog - 1
                    if kk != last_kk:
                        last_kk = kk
                        tk = fog_lut[kk]
                        c0 = _to_u8(face_rgb[bi, f, 0] * tk + fog_col[0] * (1 - tk), contrast)
                        c1 = _to_u8(face_rgb[bi, f, 1] * tk + fog_col[1] * (1 - tk), contrast)
                        c2 = _to_u8(face_rgb[bi, f, 2] * tk + fog_col[2] * (1 - tk), contrast)
                    flat[c, v, 3 * u] = c0
                    flat[c, v, 3 * u + 1] = c1
                    flat[c, v, 3 * u + 2] = c2
                face_kk[j] = last_kk
                face_col[j, 0], face_col[j, 1], face_col[j, 2] = c0, c1, c2
            n_kept = 0
            for ka in range(n_active):
                if face_rows[active[ka], 1] > v:
                    active[n_kept] = active[ka]
                    n_kept += 1
            n_active = n_kept


@numba.njit(cache=True, error_model="numpy")
def coverage_counts(
    h: int,
    w: int,
    world2cam: np.ndarray,
    intr: np.ndarray,
    near: float,
    centre: np.ndarray,
    yaw: np.ndarray,
    half: np.ndarray,
    owner: np.ndarray,
    stamp: np.ndarray,
    counts: np.ndarray,
) -> None:
    """Pixels of every camera each owner's boxes cover, ignoring other owners, added into counts (N, C),
    with the scratch buffer stamp (C, H, W) of the last owner counted at each pixel (initially -1)."""
    face_id, face_n, face_uv, face_rows, face_plane = _face_buffers(yaw.shape[0])
    for c in range(stamp.shape[0]):
        n_faces = _camera_faces(
            c, h, w, world2cam, intr, near, centre, yaw, half, face_id, face_n, face_uv, face_rows, face_plane
        )
        for j in range(n_faces):
            ob = owner[face_id[j] // 6]
            for v in range(face_rows[j, 0], face_rows[j, 1] + 1):
                u0, u1 = _face_span(face_uv, j, face_n[j], v, w)
                for u in range(u0, u1 + 1):
                    if stamp[c, v, u] != ob:
                        stamp[c, v, u] = ob
                        counts[ob, c] += 1


def _any_role(roles: np.ndarray, wanted: tuple[Role, ...]) -> np.ndarray:
    out = roles == int(wanted[0])
    for role in wanted[1:]:
        out |= roles == int(role)
    return out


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
    # the scenery's colours are one more actor's
    table = np.concatenate([role_rgb, FIXED_TABLE[None]]).reshape(-1, 3)
    owner = np.where(parts.owner < 0, len(role_rgb), parts.owner)
    albedo = np.take(table, owner[:, None] * N_ROLES + parts.roles, axis=0)  # (B, 6, 3)
    c, s = np.cos(parts.yaw), np.sin(parts.yaw)
    normals = np.zeros((len(c), 6, 3))
    normals[:, 0, 0], normals[:, 0, 1] = c, s
    normals[:, 1, 0], normals[:, 1, 1] = -c, -s
    normals[:, 2, 0], normals[:, 2, 1] = -s, c
    normals[:, 3, 0], normals[:, 3, 1] = s, -c
    normals[:, 4, 2], normals[:, 5, 2] = 1.0, -1.0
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
        glow = _any_role(roles, EMISSIVE_AT_NIGHT)
        out = np.where(glow[..., None], np.minimum(albedo * 1.4, 1.0), out)
    lit = np.zeros(len(owner), dtype=bool)
    actor = parts.owner >= 0
    lit[actor] = light_on[parts.owner[actor]]
    phase = int(np.floor(time * 3.0)) % 2
    on_role = int(Role.BEACON_RED) if phase == 0 else int(Role.BEACON_BLUE)
    beacon = _any_role(roles, BEACONS)
    flashing = beacon & lit[:, None] & (roles == on_role)
    out = np.where(beacon[..., None], albedo * 0.35 * shade[..., None], out)
    out = np.where(flashing[..., None], albedo, out)
    return np.ascontiguousarray(out, dtype=np.float32)


def _most_refs(arrays: tuple[np.ndarray, ...]) -> int:
    return max(sys.getrefcount(a) for a in arrays)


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
        self._spare: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        # what _most_refs counts for arrays that nothing but their tuple holds
        self._free_refs = _most_refs((np.empty(0), np.empty(0), np.empty(0)))
        # the fog table of the last fog density rendered
        self._fog: tuple[float, np.ndarray] | None = None

    def _buffers(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """rgb, depth and ids arrays for a frame: those of one of the last SPARE_FRAMES frames that nothing
        else holds any more (every pixel is drawn again), else new ones. Fresh arrays cost page faults,
        about a fifth of a frame's time."""
        for bufs in self._spare:
            if _most_refs(bufs) <= self._free_refs:
                return bufs
        c, h, w = self.n, self.height, self.width
        bufs = (
            np.empty((c, h, w, 3), dtype=np.uint8),
            np.empty((c, h, w), dtype=np.float32),
            np.empty((c, h, w), dtype=np.int16),
        )
        self._spare = [bufs, *self._spare[: SPARE_FRAMES - 1]]
        return bufs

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
        if self.n == 0:
            return CameraFrame(
                np.empty((0, 0, 0, 3), dtype=np.uint8),
                np.empty((0, 0, 0), dtype=np.float32),
                np.empty((0, 0, 0), dtype=np.int16),
            )
        rgb, depth, ids = self._buffers()
        ego2world = ego.ego2world()
        ray_w = np.ascontiguousarray(ego2world[None, :3, :3] @ self._ray_e)
        pos_w = np.ascontiguousarray(
            (ego2world[None, :3, :3] @ self._pos_e[..., None])[..., 0] + ego2world[:3, 3]
        )
        window, tx0, ty0 = tiles.window(ego.x, ego.y)
        scene = tiles.scene
        if self._fog is None or self._fog[0] != look.fog_density:
            lut = np.exp(-look.fog_density * np.arange(FOG_N) * FOG_DQ).astype(np.float32)
            self._fog = (look.fog_density, lut)
        fog_lut = self._fog[1]
        params = np.array(
            [look.ground_light, look.headlight_gain, look.lamp_gain, look.sheen, look.grain, look.contrast]
        )
        render_cameras(
            rgb, depth, ids, ray_w, pos_w, self._headlight_map() if look.night else self._no_headlight,
            tuple(p.reshape(len(p), -1) for p in (tiles.pool, *tiles.mips)), window, tx0, ty0,
            scene.coarse, np.array(scene.coarse_origin), scene.coarse_res,
            scene.light, np.array(scene.light_origin), scene.light_res,
            look.albedo.astype(np.float64), params,
            np.asarray(look.sky_horizon, dtype=np.float64), np.asarray(look.sky_zenith, dtype=np.float64),
            fog_lut, np.asarray(look.fog_colour, dtype=np.float64),
            self.world2cam(ego), self.intrinsics, self.rig.near_plane,
            parts.centre, parts.yaw, parts.half, face_rgb, parts.owner,
        )  # fmt: skip
        return CameraFrame(rgb, depth, ids)

    def coverage(self, ego: EgoState, parts: Parts, n_actors: int) -> np.ndarray:
        """(N, C) pixels each actor would cover in each camera with nothing else in the scene."""
        counts = np.zeros((n_actors, self.n), dtype=np.int64)
        keep = parts.owner >= 0
        if self.n == 0 or not keep.any():
            return counts
        stamp = np.full((self.n, self.height, self.width), -1, dtype=np.int32)
        coverage_counts(
            self.height, self.width, self.world2cam(ego), self.intrinsics, self.rig.near_plane,
            parts.centre[keep], parts.yaw[keep], parts.half[keep], parts.owner[keep], stamp, counts,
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
