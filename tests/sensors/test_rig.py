from __future__ import annotations

import re

import numpy as np
import pytest

from sensors.camera import project_points
from sensors.rig import RIG_DIR, Rig, RigError, load_rig


def test_default_rig_matches_bench2drive_and_sparsedrive_crop():
    rig = Rig.default()
    assert [c.name for c in rig.cameras] == [
        "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT",
    ]  # fmt: skip
    assert len(rig.radars) == 5 and rig.image_size == (256, 704)
    fx = 0.44 * 800 / np.tan(np.radians(35))
    np.testing.assert_allclose(rig.intrinsics[0], [[fx, 0, 352], [0, fx, 0.44 * 450 - 140], [0, 0, 1]])
    fx_back = 0.44 * 800 / np.tan(np.radians(55))
    np.testing.assert_allclose(rig.intrinsics[3, 0, 0], fx_back)
    # CARLA front camera at x = 0.80 from the box centre, 1.40 m ahead of the rear axle
    np.testing.assert_allclose(rig.cam2ego[0, :3, 3], [2.20, 0.0, 1.60])
    # CARLA's front-left camera (y = -0.55, yaw -55) is on our left, looking left
    np.testing.assert_allclose(rig.cam2ego[2, :3, 3], [1.67, 0.55, 1.60])
    assert rig.cam2ego[2, 1, 2] > 0.8
    small = Rig.small()
    assert small.image_size == (128, 352)
    np.testing.assert_allclose(small.intrinsics[0, 0, 0], fx / 2)


@pytest.mark.parametrize("cam", range(6))
def test_known_point_projects_to_analytic_pixel(cam):
    rig = Rig.default()
    spec = rig.cameras[cam]
    yaw = np.radians(spec.yaw_deg)
    forward = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    left = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    point = np.array([spec.x, spec.y, spec.z]) + 10.0 * forward + 2.0 * left + 1.0 * np.array([0, 0, 1.0])
    k = spec.intrinsics()
    uv, depth = project_points(point[None], rig.intrinsics, rig.cam2ego)
    np.testing.assert_allclose(uv[cam, 0], [k[0, 2] - k[0, 0] * 2.0 / 10.0, k[1, 2] - k[1, 1] * 1.0 / 10.0])
    np.testing.assert_allclose(depth[cam, 0], 10.0)


def test_shipped_rig_file_loads():
    assert load_rig(RIG_DIR / "default.toml") == Rig.default()


@pytest.mark.parametrize(
    ("snippet", "field", "allowed"),
    [
        ("fov_deg = 200.0", "cameras.0.fov_deg", "less than 179"),
        ("width = 'wide'", "cameras.0.width", "integer"),
        ("zoom = 2.0", "cameras.0.zoom", "Extra inputs"),
        ("width = 2000", "cameras.0", "crop_left + width <= 704"),
    ],
)
def test_malformed_rig_file_names_file_field_and_allowed(tmp_path, snippet, field, allowed):
    text = (RIG_DIR / "default.toml").read_text()
    head, rest = text.split("[[cameras]]", 1)
    key = snippet.split("=")[0].strip()
    lines = [ln for ln in rest.splitlines() if not ln.startswith(key + " ")]
    bad = tmp_path / "bad_rig.toml"
    bad.write_text(head + "[[cameras]]\n" + snippet + "\n" + "\n".join(lines))
    with pytest.raises(RigError) as err:
        load_rig(bad)
    message = str(err.value)
    assert str(bad) in message and field in message and allowed in message and "\n" not in message


def test_two_bad_fields_give_one_line_naming_the_first(tmp_path):
    text = (RIG_DIR / "default.toml").read_text()
    head, rest = text.split("[[cameras]]", 1)
    lines = [ln for ln in rest.splitlines() if not ln.startswith(("fov_deg ", "width "))]
    bad = tmp_path / "bad_rig.toml"
    bad.write_text(head + "[[cameras]]\nfov_deg = 200.0\nwidth = 'wide'\n" + "\n".join(lines))
    with pytest.raises(RigError) as err:
        load_rig(bad)
    message = str(err.value)
    # The other cameras lose their width too, so more than one more problem is counted.
    assert "\n" not in message and "cameras.0.fov_deg" in message and re.search(r"\(and \d+ more\)$", message)


def test_unreadable_rig_file(tmp_path):
    with pytest.raises(RigError, match="missing.toml"):
        load_rig(tmp_path / "missing.toml")
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe\x00 not utf-8")
    with pytest.raises(RigError, match="binary.toml: cannot read the rig file"):
        load_rig(binary)
