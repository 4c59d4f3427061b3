"""`sparc-sim replay`: a bird's-eye GIF of one route of a run, drawn with Pillow from its records.

The ego log (metric/<save_name>/metric_info.json, CARLA frame, turned into ours with y = -CARLA y)
gives the ego box and its trail at every frame; the record's located infractions are marked from the
first frame the ego comes within a few metres of them. One frame per `step` simulation ticks.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw

from eval.report import ReportError, driven_path, infraction_points
from eval.results import load_metric_info, record_path
from sim.types import EGO_LWH

DT = 0.05  # s per simulation tick
SIZE = (480, 360)
MARGIN = 15.0  # m around the driven path
MARK_RADIUS = 3.0  # m from an infraction at which its marker appears


def route_record(run_dir: Path, route_id: str) -> dict[str, Any]:
    """A route's record by its route id, with or without the `RouteScenario_` prefix and `_rep0`."""
    for candidate in (route_id, f"RouteScenario_{route_id}", f"RouteScenario_{route_id}_rep0"):
        path = record_path(run_dir, candidate)
        if path.exists():
            return json.loads(path.read_text(encoding="utf-8"))
    raise ReportError(f"{run_dir}: no record for route {route_id}")


def _yaws(metric_info: Mapping[str, Mapping[str, Sequence[float]]]) -> np.ndarray:
    ticks = sorted(metric_info, key=int)
    return np.array([-math.radians(metric_info[t]["rotation"][2]) for t in ticks])


def render_frames(
    path: np.ndarray, yaws: np.ndarray, record: Mapping[str, Any], step: int = 2
) -> list[Image.Image]:
    """One bird's-eye frame per `step` ticks of the driven `path` (T, 2) with headings `yaws` (T,)."""
    lo, hi = path.min(axis=0) - MARGIN, path.max(axis=0) + MARGIN
    scale = min(SIZE[0] / (hi[0] - lo[0]), SIZE[1] / (hi[1] - lo[1]))
    centre = (lo + hi) / 2

    def px(xy: np.ndarray) -> list[tuple[float, float]]:
        xy = np.atleast_2d(xy)
        return [
            (float(SIZE[0] / 2 + (x - centre[0]) * scale), float(SIZE[1] / 2 - (y - centre[1]) * scale))
            for x, y in xy
        ]

    marks = infraction_points(record)
    seen = [None] * len(marks)
    half = np.array(EGO_LWH[:2]) / 2
    corners = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * half
    frames = []
    for t in range(0, len(path), step):
        image = Image.new("RGB", SIZE, (245, 245, 245))
        draw = ImageDraw.Draw(image)
        if t > 0:
            draw.line(px(path[: t + 1]), fill=(40, 110, 220), width=2)
        c, s = math.cos(yaws[t]), math.sin(yaws[t])
        box = corners @ np.array([[c, s], [-s, c]]) + path[t]
        draw.polygon(px(box), fill=(40, 200, 80), outline=(0, 90, 30))
        for i, (key, x, y) in enumerate(marks):
            if seen[i] is None and np.hypot(*(path[t] - (x, y))) < MARK_RADIUS:
                seen[i] = t
            if seen[i] is not None:
                (mx, my) = px(np.array([x, y]))[0]
                draw.line([(mx - 6, my - 6), (mx + 6, my + 6)], fill=(220, 30, 30), width=3)
                draw.line([(mx - 6, my + 6), (mx + 6, my - 6)], fill=(220, 30, 30), width=3)
                draw.text((mx + 8, my - 6), key, fill=(150, 0, 0))
        draw.text((6, 6), f"{record['route_id']}  t={t * DT:5.2f} s", fill=(0, 0, 0))
        draw.text(
            (6, SIZE[1] - 16),
            f"{record['status']}  DS {record['scores']['score_composed']:.1f}",
            fill=(0, 0, 0),
        )
        frames.append(image)
    return frames


def write_replay(run_dir: Path, route_id: str, out: Path, step: int = 2) -> int:
    """Write the route's GIF to `out` (one frame per `step` ticks, played at real time); the number
    of frames."""
    if Path(out).suffix.lower() != ".gif":
        raise ReportError(f"--out {out}: only .gif is written")
    record = route_record(Path(run_dir), route_id)
    try:
        info = load_metric_info(Path(run_dir), record["save_name"])
    except (OSError, ValueError) as error:
        raise ReportError(f"route {record['route_id']}: no usable metric log: {error}") from error
    path = driven_path(info)
    if not len(path):
        raise ReportError(f"route {record['route_id']}: the metric log is empty")
    frames = render_frames(path, _yaws(info), record, step)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(
        out, save_all=True, append_images=frames[1:], duration=round(1000 * step * DT), loop=0, optimize=False
    )
    return len(frames)
