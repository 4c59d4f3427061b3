"""The sensor rig as data: cameras and radars, their poses in the ego frame, optics and beams.

A rig file is TOML, validated by pydantic; a wrong file raises `RigError` naming the file, the field
and what is allowed. Poses are in our ego frame (origin at the rear axle centre on the ground, x
forward, y left, z up; yaw left positive, degrees in files). The default rig (`sensors/rigs/default.toml`)
is Bench2Drive's six cameras and five radars converted from CARLA's left-handed vehicle frame, whose
origin is the centre of the vehicle's bounding box on the ground: x_ego = x_carla + 1.40 (rear axle to
box centre of the Lincoln MKZ), y_ego = -y_carla, yaw_ego = -yaw_carla.
"""

from __future__ import annotations

import logging
from functools import cached_property
from pathlib import Path
from typing import Annotated

import numpy as np
import tomllib
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

logger = logging.getLogger(__name__)

RIG_DIR = Path(__file__).parent / "rigs"

Metres = Annotated[float, Field(ge=-50.0, le=50.0)]


class RigError(ValueError):
    """A rig file that cannot be used: names the file, the field and what is allowed."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class CameraSpec(_Model):
    """One pinhole camera: native sensor, resize and crop (SparseDrive's), pose in the ego frame.

    The output image is the native image resized by `resize` and cropped to `width` x `height` from
    (`crop_left`, `crop_top`) in resized pixels. Pixel centres lie at integer coordinates (OpenCV).
    """

    name: str = Field(min_length=1)
    x: Metres
    y: Metres
    z: Annotated[float, Field(gt=0.0, le=10.0)]
    yaw_deg: Annotated[float, Field(ge=-360.0, le=360.0)] = 0.0
    pitch_deg: Annotated[float, Field(ge=-89.0, le=89.0)] = 0.0
    fov_deg: Annotated[float, Field(gt=1.0, lt=179.0)]
    native_width: Annotated[int, Field(gt=0, le=8192)] = 1600
    native_height: Annotated[int, Field(gt=0, le=8192)] = 900
    resize: Annotated[float, Field(gt=0.0, le=4.0)] = 0.44
    crop_left: Annotated[int, Field(ge=0)] = 0
    crop_top: Annotated[int, Field(ge=0)] = 140
    width: Annotated[int, Field(gt=0, le=8192)] = 704
    height: Annotated[int, Field(gt=0, le=8192)] = 256

    @model_validator(mode="after")
    def _crop_fits(self) -> CameraSpec:
        resized_w = round(self.native_width * self.resize)
        resized_h = round(self.native_height * self.resize)
        if self.crop_left + self.width > resized_w or self.crop_top + self.height > resized_h:
            raise ValueError(
                f"crop {self.width}x{self.height} at ({self.crop_left}, {self.crop_top}) does not fit the "
                f"resized image {resized_w}x{resized_h}: need crop_left + width <= {resized_w} and "
                f"crop_top + height <= {resized_h}"
            )
        return self

    def intrinsics(self) -> np.ndarray:
        """(3, 3) camera matrix of the output image."""
        f = self.native_width / 2 / np.tan(np.radians(self.fov_deg) / 2) * self.resize
        cx = self.native_width / 2 * self.resize - self.crop_left
        cy = self.native_height / 2 * self.resize - self.crop_top
        return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])

    def cam2ego(self) -> np.ndarray:
        """(4, 4) transform from the OpenCV camera frame (x right, y down, z forward) to the ego frame."""
        yaw, pitch = np.radians(self.yaw_deg), np.radians(self.pitch_deg)
        forward = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), -np.sin(pitch)])
        left = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
        up = np.cross(forward, left)
        out = np.eye(4)
        out[:3, 0] = -left
        out[:3, 1] = -up
        out[:3, 2] = forward
        out[:3, 3] = (self.x, self.y, self.z)
        return out


class BeamSpec(_Model):
    """One radar scan: maximum range, half field of view, accuracies and resolution cells."""

    range_m: Annotated[float, Field(gt=0.0, le=1000.0)]
    half_fov_deg: Annotated[float, Field(gt=0.0, le=90.0)]
    range_std: Annotated[float, Field(ge=0.0, le=10.0)]
    azimuth_std_deg: Annotated[float, Field(ge=0.0, le=10.0)]
    velocity_std: Annotated[float, Field(ge=0.0, le=5.0)]
    range_cell: Annotated[float, Field(gt=0.0, le=20.0)]
    azimuth_cell_deg: Annotated[float, Field(gt=0.0, le=20.0)]
    velocity_cell: Annotated[float, Field(gt=0.0, le=5.0)]


class RadarSpec(_Model):
    """One Doppler radar: pose in the ego frame (z is the sensor height), beams and sweep rate."""

    name: str = Field(min_length=1)
    x: Metres
    y: Metres
    z: Annotated[float, Field(gt=0.0, le=5.0)]
    yaw_deg: Annotated[float, Field(ge=-360.0, le=360.0)] = 0.0
    beams: tuple[BeamSpec, ...] = Field(min_length=1, max_length=4)


class RadarModelSpec(_Model):
    """Detection model settings shared by all radars.

    snr_ref: SNR of a 10 m^2 target on boresight at a beam's maximum range; pfa: false alarm probability
    per cell in `Pd = pfa ** (1 / (1 + SNR))`; false_alarms: Poisson mean per sweep and radar;
    noise: multiplier on all measurement noise (0 gives exact measurements, for tests);
    multipath: mirror ghosts about road boundaries with probability `ghost_probability`.
    """

    rate_hz: Annotated[float, Field(gt=1.0, le=100.0)] = 13.0
    sweeps: Annotated[int, Field(ge=1, le=20)] = 6
    snr_ref: Annotated[float, Field(gt=0.0)] = 10.0
    pfa: Annotated[float, Field(gt=0.0, lt=1.0)] = 1e-4
    false_alarms: Annotated[float, Field(ge=0.0, le=100.0)] = 0.5
    clutter: bool = True
    clutter_spacing: Annotated[float, Field(gt=0.1, le=20.0)] = 1.5
    noise: Annotated[float, Field(ge=0.0, le=10.0)] = 1.0
    multipath: bool = True
    ghost_probability: Annotated[float, Field(ge=0.0, le=1.0)] = 0.05
    scatterer_density: Annotated[float, Field(gt=0.0, le=20.0)] = 1.2


class Rig(_Model):
    """Cameras, radars and the radar model. `cameras` and `radars` may be empty."""

    name: str = "rig"
    cameras: tuple[CameraSpec, ...] = ()
    radars: tuple[RadarSpec, ...] = ()
    radar_model: RadarModelSpec = RadarModelSpec()
    near_plane: Annotated[float, Field(gt=0.0, le=5.0)] = 0.1

    @model_validator(mode="after")
    def _unique_names(self) -> Rig:
        for kind, items in (("camera", self.cameras), ("radar", self.radars)):
            names = [item.name for item in items]
            if len(set(names)) != len(names):
                raise ValueError(f"{kind} names must be unique, got {names}")
        return self

    @staticmethod
    def default() -> Rig:
        """Bench2Drive's six cameras at SparseDrive's 256x704 crop and five radars (nuScenes placement)."""
        return load_rig(RIG_DIR / "default.toml")

    @staticmethod
    def small() -> Rig:
        """The default rig at 128x352 (the `small` agent config): half the resize, the same field of view."""
        return Rig.default().scaled(0.5, name="small")

    def scaled(self, factor: float, name: str | None = None) -> Rig:
        """The rig with every camera image scaled by `factor` (resize, crop and output size)."""
        cameras = tuple(
            cam.model_copy(
                update={
                    "resize": cam.resize * factor,
                    "crop_left": round(cam.crop_left * factor),
                    "crop_top": round(cam.crop_top * factor),
                    "width": round(cam.width * factor),
                    "height": round(cam.height * factor),
                }
            )
            for cam in self.cameras
        )
        return Rig.model_validate(
            {**self.model_dump(), "name": name or self.name, "cameras": [c.model_dump() for c in cameras]}
        )

    @cached_property
    def intrinsics(self) -> np.ndarray:
        """(C, 3, 3) camera matrices."""
        return np.array([cam.intrinsics() for cam in self.cameras]).reshape(-1, 3, 3)

    @cached_property
    def cam2ego(self) -> np.ndarray:
        """(C, 4, 4) camera-to-ego transforms."""
        return np.array([cam.cam2ego() for cam in self.cameras]).reshape(-1, 4, 4)

    @property
    def image_size(self) -> tuple[int, int]:
        """(height, width) shared by all cameras; raises when they differ."""
        sizes = {(cam.height, cam.width) for cam in self.cameras}
        if len(sizes) != 1:
            raise ValueError(f"cameras have different image sizes {sorted(sizes)}")
        return next(iter(sizes))


def load_rig(path: str | Path) -> Rig:
    """Load and validate a TOML rig file; raises RigError naming the file, field and allowed values."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise RigError(f"{path}: cannot read the rig file: {exc}") from exc
    try:
        return Rig.model_validate(data)
    except ValidationError as exc:
        # The first problem only: the message is one line.
        err = exc.errors()[0]
        field = ".".join(str(part) for part in err["loc"]) or "(top level)"
        allowed = err["msg"]
        ctx = err.get("ctx") or {}
        if "expected" in ctx:
            allowed += f" (allowed: {ctx['expected']})"
        more = f" (and {len(exc.errors()) - 1} more)" if len(exc.errors()) > 1 else ""
        raise RigError(f"{path}: field `{field}`: {allowed}; got {err.get('input')!r}{more}") from exc
