from __future__ import annotations

import numpy as np
import pytest
from sensor_helpers import car, make_world

from sensors.observation import MapClass, SensorSuite
from sensors.radar import RADAR_FIELDS
from sim.types import ActorKind, Command, EgoState, Weather, WeatherKind


def scene(road, weather=Weather()):
    rows = [
        car(1, 75.0, -1.75),
        car(2, 90.0, -1.75, kind=ActorKind.TRUCK),  # partly behind car 1
        car(3, 70.0, -9.0, kind=ActorKind.PEDESTRIAN),
        car(4, 140.0, -1.75),  # beyond 50 m: no label
    ]
    return make_world(road, rows, EgoState(50.0, -1.75, 0.0, 8.0, accel=0.5, yaw_rate=0.01), weather)


def test_observation_is_complete(small_rig, road):
    suite = SensorSuite(small_rig, seed=0)
    obs = suite.observe(scene(road), np.array([10.0, 0.0]), Command.LANE_FOLLOW, np.random.default_rng(0))
    assert obs.images.shape == (6, 128, 352, 3) and obs.images.dtype == np.uint8
    assert obs.cam_intrinsics.shape == (6, 3, 3) and obs.cam2ego.shape == (6, 4, 4)
    assert obs.radar_fields == RADAR_FIELDS and len(RADAR_FIELDS) == 19
    assert obs.radar_points.shape[1] == 19 and len(obs.radar_points) > 10
    assert obs.speed == 8.0 and np.allclose(obs.imu, [0.5, 0.0, 0.01])
    np.testing.assert_array_equal(obs.target_point, [10.0, 0.0])
    assert obs.extras["radar_sensor"].shape == (len(obs.radar_points),)


def test_labels(small_rig, road):
    suite = SensorSuite(small_rig, seed=0)
    world = scene(road)
    with pytest.raises(ValueError, match="observe"):
        suite.labels(world)
    obs = suite.observe(world, np.zeros(2), Command.LANE_FOLLOW, np.random.default_rng(0))
    labels = suite.labels(world)
    assert list(labels.ids) == [1, 2, 3]
    np.testing.assert_allclose(labels.centres[0], [25.0, 0.0, 0.75])
    np.testing.assert_allclose(labels.velocity[0], [0.0, 0.0])
    assert labels.classes[2] == ActorKind.PEDESTRIAN
    assert np.all((labels.visibility >= 0) & (labels.visibility <= 1))
    assert labels.visibility[0] > 0.95 and labels.visibility[1] < labels.visibility[0]
    assert labels.visible_pixels[0, 0] > 100  # the car is in the front camera
    assert labels.radar_hits[0] > 0 and labels.radar_hits.sum() <= len(obs.radar_points)
    assert labels.polylines.shape[1:] == (20, 2) and len(labels.polylines) == len(labels.map_classes)
    assert {MapClass.DIVIDER, MapClass.BOUNDARY} <= set(labels.map_classes.tolist())
    assert np.all(np.abs(labels.polylines[..., 0]) <= 30.0) and np.all(
        np.abs(labels.polylines[..., 1]) <= 15.0
    )
    # dividers lie on the map's lines: y = 0 (yellow centre) or +-3.5 in the ego frame (ego at y = -1.75)
    dividers = labels.polylines[labels.map_classes == MapClass.DIVIDER]
    assert np.allclose(np.sort(np.unique(np.round(dividers[..., 1], 3))), [-1.75, 1.75, 5.25])
    assert labels.depth.shape == (6, 128, 352) and labels.depth.dtype == np.float32
    assert labels.depth.min() == 0.0 and labels.depth.max() > 50.0


def test_weather_changes_images_and_leaves_radar_geometry_alone(small_rig, road):
    results = {}
    for kind in WeatherKind:
        suite = SensorSuite(small_rig, seed=0)
        weather = Weather(kind, 1.0)
        results[kind] = suite.observe(
            scene(road, weather), np.zeros(2), Command.LANE_FOLLOW, np.random.default_rng(4)
        )
    clear = results[WeatherKind.CLEAR]
    for kind, obs in results.items():
        if kind is not WeatherKind.CLEAR:
            diff = np.abs(obs.images.astype(int) - clear.images.astype(int)).mean()
            assert diff > 5.0, (kind, diff)
    for kind in (WeatherKind.CLOUDY, WeatherKind.FOG, WeatherKind.NIGHT):
        assert results[kind].radar_points.tobytes() == clear.radar_points.tobytes()
    # heavy rain: at most a small range loss
    assert len(results[WeatherKind.RAIN].radar_points) >= 0.8 * len(clear.radar_points)
    assert results[WeatherKind.NIGHT].images.mean() < 0.5 * clear.images.mean()
    # fog: far pixels fade towards the fog colour (less contrast in the top rows of the front camera)
    fog = results[WeatherKind.FOG].images[0, 25:40].astype(float)
    assert fog.std() < 0.5 * clear.images[0, 25:40].astype(float).std()


def test_observe_is_deterministic_and_reset_restarts_the_route(small_rig, road):
    world = scene(road, Weather(WeatherKind.RAIN, 0.7))
    a = SensorSuite(small_rig, seed=5)
    first = a.observe(world, np.zeros(2), Command.LANE_FOLLOW, np.random.default_rng(9))
    b = SensorSuite(small_rig, seed=5)
    second = b.observe(world, np.zeros(2), Command.LANE_FOLLOW, np.random.default_rng(9))
    assert first.images.tobytes() == second.images.tobytes()
    assert first.radar_points.tobytes() == second.radar_points.tobytes()
    a.reset()
    again = a.observe(world, np.zeros(2), Command.LANE_FOLLOW, np.random.default_rng(9))
    assert again.radar_points.tobytes() == first.radar_points.tobytes()
