"""`sparc-sim replay`: bird's-eye animations (GIF or MP4) of a run's routes, and a PNG of the final
frame of each failed route, drawn with Pillow from the records, the ego logs and the recordings.

The ego log (metric/<save_name>/metric_info.json, CARLA frame, turned into ours with y = -CARLA y)
gives the ego box and its trail at every frame; the record's located infractions are marked from the
first tick the ego comes within a few metres of them. One frame per `step` simulation ticks. Where the
route's rerun recording (`drive --record DIR`: DIR/<route id>.rrd) holds camera images, the front
camera's latest image is inset in the top-right corner of each frame; without one there is no inset.
"""

from __future__ import annotations

import io
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from PIL import Image, ImageDraw

from eval.report import ReportError, driven_path, infraction_points, read_record, read_records
from eval.results import atomic_path, atomic_write_bytes, load_metric_info, record_path
from eval.scoring import is_success
from sim.types import EGO_LWH

if TYPE_CHECKING:
    from eval.recording import CameraFrames

logger = logging.getLogger(__name__)

DT = 0.05  # s per simulation tick
SIZE = (480, 360)  # both even, as H.264's yuv420p needs
MARGIN = 15.0  # m around the driven path
MARK_RADIUS = 3.0  # m from an infraction at which its marker appears
INSET_BOX = (160, 100)  # px: the largest front camera inset
INSET_PAD = 6  # px from the frame's edges
SUFFIXES = (".gif", ".mp4")
REPLAYS_DIR = "replays"


@dataclass(frozen=True)
class Replay:
    """A written animation: its file, its number of frames and whether it has the camera inset."""

    path: Path
    frames: int
    inset: bool


def route_record(run_dir: Path, route_id: str) -> dict[str, Any]:
    """A route's record by its route id, with or without the `RouteScenario_` prefix and `_rep0`."""
    for candidate in (route_id, f"RouteScenario_{route_id}", f"RouteScenario_{route_id}_rep0"):
        path = record_path(run_dir, candidate)
        if path.exists():
            return read_record(path)
    raise ReportError(f"{run_dir}: no record for route {route_id}")


def _yaws(metric_info: Mapping[str, Mapping[str, Sequence[float]]]) -> np.ndarray:
    ticks = sorted(metric_info, key=int)
    return np.array([-math.radians(metric_info[t]["rotation"][2]) for t in ticks])


class _Camera:
    """The front camera inset: recorded JPEGs decoded on first use and scaled into INSET_BOX."""

    def __init__(self, frames: CameraFrames) -> None:
        self.frames = frames
        self._decoded: dict[int, Image.Image] = {}

    def at(self, metric_index: int) -> Image.Image | None:
        i = self.frames.index_at(metric_index)
        if i is None:
            return None
        if i not in self._decoded:
            with Image.open(io.BytesIO(self.frames.jpegs[i])) as jpeg:
                image = jpeg.convert("RGB")
            scale = min(INSET_BOX[0] / image.width, INSET_BOX[1] / image.height)
            size = (max(1, round(image.width * scale)), max(1, round(image.height * scale)))
            self._decoded = {i: image.resize(size, Image.Resampling.BILINEAR)}  # frames only go forward
        return self._decoded[i]


class _Scene:
    """Draws the bird's-eye frame of any tick of a driven `path` (T, 2) with headings `yaws` (T,)."""

    def __init__(
        self, path: np.ndarray, yaws: np.ndarray, record: Mapping[str, Any], camera: _Camera | None
    ) -> None:
        self.path, self.yaws, self.record, self.camera = path, yaws, record, camera
        lo, hi = path.min(axis=0) - MARGIN, path.max(axis=0) + MARGIN
        self.scale = min(SIZE[0] / (hi[0] - lo[0]), SIZE[1] / (hi[1] - lo[1]))
        self.centre = (lo + hi) / 2
        self.marks = infraction_points(record)
        # the first tick the ego came within MARK_RADIUS of each infraction (len(path): never)
        self.seen = []
        for _, x, y in self.marks:
            near = np.flatnonzero(np.hypot(*(path - (x, y)).T) < MARK_RADIUS)
            self.seen.append(int(near[0]) if len(near) else len(path))

    def px(self, xy: np.ndarray) -> list[tuple[float, float]]:
        xy = np.atleast_2d(xy)
        return [
            (
                float(SIZE[0] / 2 + (x - self.centre[0]) * self.scale),
                float(SIZE[1] / 2 - (y - self.centre[1]) * self.scale),
            )
            for x, y in xy
        ]

    def frame(self, t: int) -> Image.Image:
        """The frame at tick `t` (metric log entry `t`)."""
        path, record = self.path, self.record
        image = Image.new("RGB", SIZE, (245, 245, 245))
        draw = ImageDraw.Draw(image)
        if t > 0:
            draw.line(self.px(path[: t + 1]), fill=(40, 110, 220), width=2)
        half = np.array(EGO_LWH[:2]) / 2
        corners = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * half
        c, s = math.cos(self.yaws[t]), math.sin(self.yaws[t])
        box = corners @ np.array([[c, s], [-s, c]]) + path[t]
        draw.polygon(self.px(box), fill=(40, 200, 80), outline=(0, 90, 30))
        for (key, x, y), seen in zip(self.marks, self.seen, strict=True):
            if seen <= t:
                (mx, my) = self.px(np.array([x, y]))[0]
                draw.line([(mx - 6, my - 6), (mx + 6, my + 6)], fill=(220, 30, 30), width=3)
                draw.line([(mx - 6, my + 6), (mx + 6, my - 6)], fill=(220, 30, 30), width=3)
                draw.text((mx + 8, my - 6), key, fill=(150, 0, 0))
        draw.text((6, 6), f"{record['route_id']}  t={t * DT:5.2f} s", fill=(0, 0, 0))
        draw.text(
            (6, SIZE[1] - 16),
            f"{record['status']}  DS {record['scores']['score_composed']:.1f}",
            fill=(0, 0, 0),
        )
        inset = self.camera.at(t) if self.camera is not None else None
        if inset is not None:
            left, top = SIZE[0] - INSET_PAD - inset.width, INSET_PAD
            image.paste(inset, (left, top))
            draw.rectangle([left - 1, top - 1, left + inset.width, top + inset.height], outline=(0, 0, 0))
            draw.text((left + 3, top + inset.height - 13), self.camera.frames.name, fill=(255, 255, 255))
        return image


def _recorded_camera(record_dir: Path, route_id: str) -> CameraFrames | None:
    """The front camera of the route's recording in `record_dir`; None, with a logged note, where
    there is no recording or it holds no camera images."""
    try:
        from eval.recording import read_front_camera, rrd_path
    except ImportError as error:
        logger.info("route %s: no camera inset without rerun-sdk (the viz extra): %s", route_id, error)
        return None
    path = rrd_path(record_dir, route_id)
    if not path.exists():
        logger.info("route %s: no recording at %s, so no camera inset", route_id, path)
        return None
    try:
        camera = read_front_camera(path)
    except (OSError, ValueError) as error:
        logger.warning("route %s: cannot read %s, so no camera inset: %s", route_id, path, error)
        return None
    if camera is None:
        logger.info("route %s: %s holds no camera images, so no camera inset", route_id, path)
    return camera


def _scene(run_dir: Path, record: Mapping[str, Any], record_dir: Path | None) -> _Scene:
    try:
        info = load_metric_info(run_dir, record["save_name"])
    except (OSError, ValueError) as error:
        raise ReportError(f"route {record['route_id']}: no usable metric log: {error}") from error
    path = driven_path(info)
    if not len(path):
        raise ReportError(f"route {record['route_id']}: the metric log is empty")
    frames = _recorded_camera(run_dir if record_dir is None else record_dir, record["route_id"])
    return _Scene(path, _yaws(info), record, _Camera(frames) if frames is not None else None)


def _write_mp4(out: Path, frames: Sequence[Image.Image], fps: float) -> None:
    try:
        import imageio_ffmpeg
    except ImportError as error:
        raise ReportError(f"--out {out}: writing .mp4 needs imageio-ffmpeg (the viz extra)") from error
    with atomic_path(out) as tmp:
        writer = imageio_ffmpeg.write_frames(
            str(tmp),
            SIZE,
            fps=fps,
            codec="libx264",
            pix_fmt_out="yuv420p",
            macro_block_size=2,
            quality=7,
            output_params=["-f", "mp4"],  # the temporary file's name does not say it
        )
        writer.send(None)
        try:
            for frame in frames:
                writer.send(np.ascontiguousarray(np.asarray(frame.convert("RGB"), dtype=np.uint8)))
        finally:
            writer.close()


def write_replay(
    run_dir: Path, route_id: str, out: Path, step: int = 2, record_dir: Path | None = None
) -> Replay:
    """Write the route's animation to `out`, a .gif or .mp4 (one frame per `step` ticks, played at
    real time), with the front camera inset where `record_dir` (default: the run directory) holds the
    route's recording."""
    out = Path(out)
    if out.suffix.lower() not in SUFFIXES:
        raise ReportError(f"--out {out}: a replay is written as {' or '.join(SUFFIXES)}")
    run_dir = Path(run_dir)
    scene = _scene(run_dir, route_record(run_dir, route_id), record_dir)
    frames = [scene.frame(t) for t in range(0, len(scene.path), step)]
    if out.suffix.lower() == ".mp4":
        _write_mp4(out, frames, 1.0 / (step * DT))
    else:
        buffer = io.BytesIO()
        frames[0].save(
            buffer,
            format="GIF",
            save_all=True,
            append_images=frames[1:],
            duration=round(1000 * step * DT),
            loop=0,
            optimize=False,
        )
        atomic_write_bytes(out, buffer.getvalue())
    return Replay(out, len(frames), scene.camera is not None)


def write_failed_finals(run_dir: Path, record_dir: Path | None = None) -> list[Path]:
    """Write RUN_DIR/replays/<route id>_final.png, the frame of the last tick, for every route whose
    record is not a success (Bench2Drive's: Completed or Perfect with no infraction but min speed);
    the files written, in route order. A failed route without a usable ego log is skipped with a
    warning."""
    run_dir = Path(run_dir)
    written = []
    for record in read_records(run_dir):
        if is_success(record):
            continue
        try:
            scene = _scene(run_dir, record, record_dir)
        except ReportError as error:
            logger.warning("no final frame: %s", error)
            continue
        out = run_dir / REPLAYS_DIR / f"{record['route_id']}_final.png"
        buffer = io.BytesIO()
        scene.frame(len(scene.path) - 1).save(buffer, format="PNG")
        atomic_write_bytes(out, buffer.getvalue())
        written.append(out)
    return written
