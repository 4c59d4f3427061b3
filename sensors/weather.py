"""Weather and light: how a Weather turns into the rasteriser's colours, light and image effects.

`look_for(weather)` gives a `Look`: surface albedos, sky colours, sun and ambient light, fog
density and colour, contrast loss, wet-road sheen, rain streaks, night lighting (ego headlights, street
lamps, glowing lights) and sensor noise, each scaled by the condition's intensity 0..1; a secondary
condition (night with rain) is applied on top. `post_process` draws what is per-pixel random (rain
streaks, sensor noise) from a seed that the caller draws from the route's generator. The radar is
weather-robust: `radar_attenuation_db_per_km` is its only input (two-way loss in rain, none in fog).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numba
import numpy as np

from sim.types import Weather, WeatherKind

SUN_DIR = np.array([0.35, 0.45, 0.82]) / np.linalg.norm([0.35, 0.45, 0.82])

# Surface albedos (linear RGB) by ground.Surface value.
ALBEDO = np.array(
    [
        (0.28, 0.42, 0.18),  # grass verge
        (0.55, 0.54, 0.52),  # sidewalk
        (0.78, 0.78, 0.76),  # kerb
        (0.30, 0.30, 0.31),  # asphalt
        (0.36, 0.34, 0.33),  # parking lane
        (0.95, 0.95, 0.93),  # white marking
        (0.95, 0.72, 0.10),  # yellow marking
    ],
    dtype=np.float32,
)
WET_SURFACES = (3, 4, 5, 6)


@dataclass(frozen=True)
class Look:
    """Everything the rasteriser needs to colour a frame under one weather.

    albedo (S, 3): surface colours; ground_light: light on the ground from sun and sky; ambient, sun:
    face lighting `ambient + sun * max(0, n . SUN_DIR)`; sky_horizon, sky_zenith (3,); fog_density
    (1/m) and fog_colour; contrast: blend towards mid grey 0..1; sheen: wet-road sky reflection;
    night: lights glow, headlight_gain and lamp_gain light the scene; noise: sensor noise sigma;
    streaks: rain streaks per camera; grain: asphalt texture amplitude.
    """

    albedo: np.ndarray
    ground_light: float
    ambient: float
    sun: float
    sky_horizon: np.ndarray
    sky_zenith: np.ndarray
    fog_density: float
    fog_colour: np.ndarray
    contrast: float = 0.0
    sheen: float = 0.0
    night: bool = False
    headlight_gain: float = 0.0
    lamp_gain: float = 0.0
    noise: float = 0.0
    streaks: int = 0
    grain: float = 0.06


def _clear() -> Look:
    horizon = np.array([0.78, 0.86, 0.95])
    return Look(
        albedo=ALBEDO.copy(),
        ground_light=float(0.45 + 0.65 * SUN_DIR[2]),
        ambient=0.45,
        sun=0.65,
        sky_horizon=horizon,
        sky_zenith=np.array([0.30, 0.50, 0.85]),
        fog_density=0.0012,
        fog_colour=horizon,
    )


def _apply(look: Look, kind: WeatherKind, i: float) -> Look:
    i = float(np.clip(i, 0.0, 1.0))
    grey = np.array([0.62, 0.64, 0.67])
    if kind is WeatherKind.CLEAR:
        return look
    if kind in (WeatherKind.CLOUDY, WeatherKind.RAIN):
        cover = i if kind is WeatherKind.CLOUDY else max(i, 0.5)
        sun = look.sun * (1.0 - 0.85 * cover)
        ambient = look.ambient + 0.15 * cover
        look = replace(
            look,
            sun=sun,
            ambient=ambient,
            ground_light=ambient + sun * float(SUN_DIR[2]),
            sky_horizon=look.sky_horizon * (1 - 0.8 * cover) + grey * 0.8 * cover,
            sky_zenith=look.sky_zenith * (1 - 0.85 * cover) + grey * 0.85 * cover,
            fog_density=look.fog_density + 0.002 * cover,
            fog_colour=look.fog_colour * (1 - 0.8 * cover) + grey * 0.8 * cover,
        )
    if kind is WeatherKind.RAIN:
        dark = 1.0 - 0.35 * i
        albedo = look.albedo.copy()
        albedo[list(WET_SURFACES)] *= 1.0 - 0.35 * i
        look = replace(
            look,
            albedo=albedo,
            sky_horizon=look.sky_horizon * dark,
            sky_zenith=look.sky_zenith * dark,
            fog_colour=look.fog_colour * dark,
            fog_density=look.fog_density + 0.010 * i,
            contrast=look.contrast + 0.30 * i,
            sheen=look.sheen + 0.45 * i,
            noise=max(look.noise, 0.01 * i),
            streaks=look.streaks + int(round(500 * i)),
        )
    elif kind is WeatherKind.FOG:
        fog = np.array([0.74, 0.76, 0.78])
        mix = 0.3 + 0.7 * i
        sun = look.sun * (1.0 - 0.7 * i)
        ambient = look.ambient + 0.1 * i
        look = replace(
            look,
            sun=sun,
            ambient=ambient,
            ground_light=ambient + sun * float(SUN_DIR[2]),
            fog_density=look.fog_density + 0.004 + 0.056 * i,
            fog_colour=look.fog_colour * (1 - mix) + fog * mix,
            sky_horizon=look.sky_horizon * (1 - mix) + fog * mix,
            sky_zenith=look.sky_zenith * (1 - mix) + fog * mix,
            contrast=look.contrast + 0.1 * i,
        )
    elif kind is WeatherKind.NIGHT:
        ambient = 0.05 + 0.10 * (1.0 - i)
        scale = 0.04 + 0.16 * (1.0 - i)
        look = replace(
            look,
            sun=0.0,
            ambient=ambient,
            ground_light=ambient,
            sky_horizon=np.array([0.05, 0.06, 0.10]) * (1 + 3 * scale),
            sky_zenith=np.array([0.01, 0.015, 0.04]) * (1 + 3 * scale),
            fog_colour=look.fog_colour * scale,
            night=True,
            headlight_gain=1.6,
            lamp_gain=0.9,
            noise=max(look.noise, 0.015 + 0.035 * i),
        )
    return look


def look_for(weather: Weather) -> Look:
    """The Look of a scene's weather (primary condition, then the secondary on top)."""
    look = _apply(_clear(), weather.kind, weather.intensity)
    if weather.secondary is not None:
        look = _apply(look, weather.secondary, weather.secondary_intensity)
    return look


def radar_attenuation_db_per_km(weather: Weather) -> float:
    """One-way radar attenuation at 77 GHz: about 10 dB/km in heavy rain, nothing in fog or at night."""
    rain = 0.0
    for kind, i in ((weather.kind, weather.intensity), (weather.secondary, weather.secondary_intensity)):
        if kind is WeatherKind.RAIN:
            rain = max(rain, float(np.clip(i, 0.0, 1.0)))
    return 10.0 * rain


@numba.njit(cache=True, inline="always")
def _hash(x: np.uint64) -> np.uint64:
    x = x + np.uint64(0x9E3779B97F4A7C15)
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


@numba.njit(cache=True)
def post_process(
    rgb: np.ndarray, seed: np.uint64, streaks: int, streak_colour: np.ndarray, noise: float
) -> None:
    """Rain streaks (short bright slanted lines, nearer ones longer) and sensor noise, in place."""
    n_cam, h, w, _ = rgb.shape
    # rows as flat (W * 3) runs, so that the noise loop vectorises
    flat = rgb.reshape((n_cam, h, w * 3))
    for c in range(n_cam):
        for k in range(streaks):
            r = _hash(seed ^ np.uint64(c * 1000003 + k * 7919 + 1))
            u0 = (r & np.uint64(0xFFFF)) * (1.0 / 65536.0) * w
            v0 = ((r >> np.uint64(16)) & np.uint64(0xFFFF)) * (1.0 / 65536.0) * h
            near = ((r >> np.uint64(32)) & np.uint64(0xFF)) * (1.0 / 256.0)
            length = 6.0 + 28.0 * near * near
            alpha = 0.10 + 0.25 * near
            slant = 0.18
            steps = int(length)
            for s in range(steps):
                v = int(v0 + s)
                u = int(u0 + slant * s)
                if v < 0 or v >= h or u < 0 or u >= w:
                    continue
                for ch in range(3):
                    val = rgb[c, v, u, ch] * (1.0 - alpha) + streak_colour[ch] * 255.0 * alpha
                    rgb[c, v, u, ch] = np.uint8(min(255.0, val))
        if noise > 0.0:
            base = _hash(seed ^ np.uint64(0xABCDEF + c))
            amp = noise * 255.0 * 1.7320508
            for v in range(h):
                for u in range(w):
                    r = _hash(base ^ np.uint64(v * w + u))
                    a = (r & np.uint64(0xFFFFFF)) * (1.0 / 16777216.0) - 0.5
                    b = ((r >> np.uint64(24)) & np.uint64(0xFFFFFF)) * (1.0 / 16777216.0) - 0.5
                    e = (a + b) * amp
                    for ch in range(3):
                        val = flat[c, v, 3 * u + ch] + e
                        if val < 0.0:
                            val = 0.0
                        elif val > 255.0:
                            val = 255.0
                        flat[c, v, 3 * u + ch] = np.uint8(val + 0.5)
