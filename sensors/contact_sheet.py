"""Contact sheet of the sensors: `python -m sensors.contact_sheet [--out docs/sensors.png]`.

One demonstration scene (`sensors.scenes`) in clear, rain, fog and night: the six cameras (front row:
front-left, front, front-right; back row: back-left, back, back-right) and a bird's-eye radar plot of
the accumulated sweeps, points coloured by compensated radial velocity, label boxes drawn.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image, ImageDraw  # noqa: E402

from sensors.observation import Labels, SensorSuite  # noqa: E402
from sensors.radar import RADAR_FIELDS  # noqa: E402
from sensors.rig import Rig  # noqa: E402
from sensors.scenes import demo_map, demo_world  # noqa: E402
from sim.geometry import box_corners  # noqa: E402
from sim.types import Command, Observation, Weather, WeatherKind  # noqa: E402

logger = logging.getLogger(__name__)

WEATHERS = (
    ("clear", Weather()),
    ("rain", Weather(WeatherKind.RAIN, 0.8)),
    ("fog", Weather(WeatherKind.FOG, 0.6)),
    ("night", Weather(WeatherKind.NIGHT, 1.0)),
)
LAYOUT = ((2, 0, 1), (4, 3, 5))  # camera indices of the default rig per sheet row


def _bev(obs: Observation, labels: Labels, size_px: int, title: str) -> Image.Image:
    f = {n: i for i, n in enumerate(RADAR_FIELDS)}
    pts = obs.radar_points
    fig = plt.figure(figsize=(size_px / 100, size_px / 100), dpi=100)
    ax = fig.add_axes([0.08, 0.06, 0.84, 0.86])
    speed = np.hypot(pts[:, f["vx_comp"]], pts[:, f["vy_comp"]]) * np.sign(
        pts[:, f["vx_comp"]] * pts[:, 0] + pts[:, f["vy_comp"]] * pts[:, 1]
    )
    sc = ax.scatter(-pts[:, 1], pts[:, 0], c=speed, cmap="coolwarm", vmin=-12, vmax=12, s=6)
    for centre, size, yaw in zip(labels.centres, labels.sizes, labels.yaw, strict=True):
        corners = box_corners(centre[None, :2], np.array([yaw]), size[None, 0], size[None, 1])[0]
        loop = np.vstack([corners, corners[:1]])
        ax.plot(-loop[:, 1], loop[:, 0], color="k", lw=0.8)
    ax.add_patch(plt.Rectangle((-1.06, -1.05), 2.12, 4.9, color="g", alpha=0.6))
    ax.set_xlim(-30, 30)
    ax.set_ylim(-20, 70)
    ax.set_aspect("equal")
    ax.set_title(f"{title}: radar, 6 sweeps ({len(pts)} points)", fontsize=8)
    ax.tick_params(labelsize=6)
    cb = fig.colorbar(sc, ax=ax, fraction=0.04, pad=0.01)
    cb.ax.tick_params(labelsize=6)
    cb.set_label("compensated radial velocity (m/s)", fontsize=6)
    fig.canvas.draw()
    image = Image.fromarray(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    plt.close(fig)
    return image


def contact_sheet(out: Path, seed: int = 0) -> None:
    """Render the sheet into `out` (PNG)."""
    rig = Rig.default()
    h, w = rig.image_size
    rows = []
    for name, weather in WEATHERS:
        world = demo_world(demo_map(), 50, seed=seed, weather=weather)
        suite = SensorSuite(rig, seed=seed)
        obs = suite.observe(world, np.zeros(2), Command.LANE_FOLLOW, np.random.default_rng(seed))
        labels = suite.labels(world)
        cams = np.concatenate(
            [np.concatenate([obs.images[i] for i in row], axis=1) for row in LAYOUT], axis=0
        )
        panel = Image.fromarray(cams)
        draw = ImageDraw.Draw(panel)
        for r, row in enumerate(LAYOUT):
            for k, cam in enumerate(row):
                draw.text((k * w + 6, r * h + 4), f"{name}  {rig.cameras[cam].name}", fill=(255, 255, 0))
        bev = _bev(obs, labels, 2 * h, name)
        sheet_row = Image.new("RGB", (3 * w + 2 * h, 2 * h), (255, 255, 255))
        sheet_row.paste(panel, (0, 0))
        sheet_row.paste(bev, (3 * w, 0))
        rows.append(sheet_row)
    sheet = Image.new("RGB", (rows[0].width, sum(r.height for r in rows)))
    y = 0
    for r in rows:
        sheet.paste(r, (0, y))
        y += r.height
    out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(out, optimize=True)
    logger.info("wrote %s (%dx%d)", out, sheet.width, sheet.height)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, default=Path("docs/sensors.png"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    contact_sheet(args.out, args.seed)


if __name__ == "__main__":
    main()
