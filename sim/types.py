"""Types shared by every package: world state, ego state, controls, plans and observations.

Frames (DESIGN.md): world x east, y north, z up; ego frame origin at the rear axle centre on the
ground, x forward, y left, z up. Units are SI and angles radians throughout.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from sim.roads import MapData

SIM_HZ = 20
AGENT_HZ = 10
DT = 1.0 / SIM_HZ
PLAN_STEPS = 6
PLAN_DT = 0.5


class ActorKind(enum.IntEnum):
    CAR = 0
    TRUCK = 1
    BUS = 2
    BICYCLE = 3
    MOTORCYCLE = 4
    PEDESTRIAN = 5
    EMERGENCY = 6
    STATIC = 7
    CONE = 8
    BARRIER = 9

    @property
    def carla_type(self) -> str:
        """The CARLA blueprint family Bench2Drive's collision messages name."""
        if self is ActorKind.PEDESTRIAN:
            return "walker.pedestrian"
        if self in (ActorKind.STATIC, ActorKind.CONE, ActorKind.BARRIER):
            return "static.prop"
        return "vehicle." + self.name.lower()

    @property
    def is_vehicle(self) -> bool:
        return self not in (
            ActorKind.PEDESTRIAN,
            ActorKind.STATIC,
            ActorKind.CONE,
            ActorKind.BARRIER,
        )


# Typical sizes (length, width, height) in metres, CARLA-like blueprints.
ACTOR_SIZE: dict[ActorKind, tuple[float, float, float]] = {
    ActorKind.CAR: (4.6, 1.9, 1.5),
    ActorKind.TRUCK: (8.0, 2.5, 3.2),
    ActorKind.BUS: (11.0, 2.6, 3.2),
    ActorKind.BICYCLE: (1.8, 0.6, 1.7),
    ActorKind.MOTORCYCLE: (2.2, 0.8, 1.5),
    ActorKind.PEDESTRIAN: (0.5, 0.5, 1.8),
    ActorKind.EMERGENCY: (5.2, 2.1, 2.2),
    ActorKind.STATIC: (4.6, 1.9, 1.5),
    ActorKind.CONE: (0.4, 0.4, 0.7),
    ActorKind.BARRIER: (0.4, 1.8, 1.0),
}


def _frozen(array: np.ndarray) -> np.ndarray:
    array = np.ascontiguousarray(array)
    array.flags.writeable = False
    return array


@dataclass(frozen=True)
class ActorArray:
    """All non-ego actors of one tick as a struct of arrays.

    id: (N,) int64 stable across ticks; kind: (N,) int8 ActorKind; xyz: (N, 3) box centre in the
    world frame; yaw: (N,); lwh: (N, 3) length, width, height; velocity: (N, 2) world frame;
    valid: (N,) bool; light_on: (N,) bool, emergency light bar or hazard lights.
    """

    id: np.ndarray
    kind: np.ndarray
    xyz: np.ndarray
    yaw: np.ndarray
    lwh: np.ndarray
    velocity: np.ndarray
    valid: np.ndarray
    light_on: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.id)
        shapes = {
            "kind": (n,),
            "xyz": (n, 3),
            "yaw": (n,),
            "lwh": (n, 3),
            "velocity": (n, 2),
            "valid": (n,),
            "light_on": (n,),
        }
        for name, shape in shapes.items():
            value = getattr(self, name)
            if value.shape != shape:
                raise ValueError(f"ActorArray.{name} has shape {value.shape}, expected {shape}")
        for name in ("id", *shapes):
            object.__setattr__(self, name, _frozen(getattr(self, name)))

    def __len__(self) -> int:
        return len(self.id)

    @property
    def speed(self) -> np.ndarray:
        """(N,) ground speed."""
        return np.hypot(self.velocity[:, 0], self.velocity[:, 1])

    @staticmethod
    def empty() -> ActorArray:
        return ActorArray.from_rows([])

    @staticmethod
    def from_rows(rows: list[ActorRow]) -> ActorArray:
        return ActorArray(
            id=np.array([r.id for r in rows], dtype=np.int64),
            kind=np.array([int(r.kind) for r in rows], dtype=np.int8),
            xyz=np.array([r.xyz for r in rows], dtype=np.float64).reshape(-1, 3),
            yaw=np.array([r.yaw for r in rows], dtype=np.float64),
            lwh=np.array([r.lwh for r in rows], dtype=np.float64).reshape(-1, 3),
            velocity=np.array([r.velocity for r in rows], dtype=np.float64).reshape(-1, 2),
            valid=np.ones(len(rows), dtype=bool),
            light_on=np.array([r.light_on for r in rows], dtype=bool),
        )


@dataclass(frozen=True)
class ActorRow:
    """One actor, used only to assemble an ActorArray."""

    id: int
    kind: ActorKind
    xyz: tuple[float, float, float]
    yaw: float
    lwh: tuple[float, float, float]
    velocity: tuple[float, float]
    light_on: bool = False


# Ego vehicle: CARLA's Lincoln MKZ 2020, the Bench2Drive ego.
EGO_LWH = (4.90, 2.12, 1.52)
EGO_WHEELBASE = 2.87
# Distance from the rear axle (ego frame origin) forward to the box centre.
EGO_REAR_AXLE_TO_CENTRE = 1.40


@dataclass(frozen=True)
class EgoState:
    """Ego pose at the rear axle centre in the world frame and its motion.

    speed: signed forward speed (m/s); accel: longitudinal acceleration (m/s^2); lat_accel: lateral
    (m/s^2, left positive); yaw_rate: rad/s; steer: front wheel angle (rad); time: simulation time (s).
    """

    x: float
    y: float
    yaw: float
    speed: float
    accel: float = 0.0
    lat_accel: float = 0.0
    yaw_rate: float = 0.0
    steer: float = 0.0
    time: float = 0.0

    @property
    def xy(self) -> np.ndarray:
        return np.array([self.x, self.y])

    @property
    def velocity(self) -> np.ndarray:
        """(2,) world-frame velocity."""
        return self.speed * np.array([np.cos(self.yaw), np.sin(self.yaw)])

    @property
    def box_centre(self) -> np.ndarray:
        """(2,) world-frame centre of the ego's bounding box."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.array([self.x + EGO_REAR_AXLE_TO_CENTRE * c, self.y + EGO_REAR_AXLE_TO_CENTRE * s])

    def ego2world(self) -> np.ndarray:
        """(4, 4) homogeneous transform from the ego frame to the world frame."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.array(
            [[c, -s, 0.0, self.x], [s, c, 0.0, self.y], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
        )


class WeatherKind(enum.Enum):
    CLEAR = "clear"
    CLOUDY = "cloudy"
    RAIN = "rain"
    FOG = "fog"
    NIGHT = "night"


@dataclass(frozen=True)
class Weather:
    """Scene weather for the sensors. intensity in 0..1 (rain rate, fog density, darkness).

    `secondary` adds a second condition, e.g. night with rain (Bench2Drive's night storm).
    """

    kind: WeatherKind = WeatherKind.CLEAR
    intensity: float = 0.0
    secondary: WeatherKind | None = None
    secondary_intensity: float = 0.0


@dataclass(frozen=True)
class ScenarioEvent:
    """An infraction a scripted behaviour detected itself (Bench2Drive criteria owned by scenarios).

    key: a record key such as `scenario_timeouts` or `yield_emergency_vehicle_infractions`.
    """

    key: str
    message: str
    location: tuple[float, float]


class LightState(enum.IntEnum):
    GREEN = 0
    YELLOW = 1
    RED = 2
    OFF = 3


@dataclass(frozen=True)
class WorldState:
    """Everything true about the world at one simulation tick. Built fresh each tick.

    lights: (S,) int8 LightState per stop line of `map.stop_lines`; weather: the scene's weather;
    wrong_lane_allowed: a behaviour lets the ego use the opposite lane now (overtaking through
    oncoming traffic, as CARLA's SwitchWrongDirectionTest); events: infractions the behaviours
    raised this tick; scripted_ids: ids of actors a behaviour controls.
    """

    time: float
    tick: int
    ego: EgoState
    actors: ActorArray
    lights: np.ndarray
    map: MapData
    weather: Weather = Weather()
    wrong_lane_allowed: bool = False
    events: tuple[ScenarioEvent, ...] = ()
    scripted_ids: tuple[int, ...] = ()


@dataclass(frozen=True)
class Control:
    """Vehicle command. steer in -1..1 (left positive), throttle and brake in 0..1."""

    steer: float = 0.0
    throttle: float = 0.0
    brake: float = 0.0

    def __post_init__(self) -> None:
        for name, low in (("steer", -1.0), ("throttle", 0.0), ("brake", 0.0)):
            value = getattr(self, name)
            if not np.isfinite(value):
                raise ValueError(f"Control.{name} is {value}: it must be finite")
            object.__setattr__(self, name, float(np.clip(value, low, 1.0)))


class Command(enum.IntEnum):
    """Bench2Drive's high-level route commands (CARLA RoadOption values)."""

    LEFT = 1
    RIGHT = 2
    STRAIGHT = 3
    LANE_FOLLOW = 4
    CHANGE_LANE_LEFT = 5
    CHANGE_LANE_RIGHT = 6


@dataclass(frozen=True)
class Plan:
    """An agent's output at one agent tick.

    waypoints: (6, 2) ego-frame positions at 0.5 s spacing; control: bypasses the tracker when set;
    route_target: (2,) the Observation's route target point, for agents that let the tracker steer
    at it as Bench2Drive's PID does (`PIDTracker.track`); detections/map_polylines/forecasts:
    optional perception outputs for recordings and metrics.
    """

    waypoints: np.ndarray
    control: Control | None = None
    detections: dict[str, np.ndarray] | None = None
    map_polylines: dict[str, np.ndarray] | None = None
    forecasts: np.ndarray | None = None
    route_target: np.ndarray | None = None

    def __post_init__(self) -> None:
        waypoints = np.asarray(self.waypoints, dtype=np.float64)
        if waypoints.shape != (PLAN_STEPS, 2):
            raise ValueError(f"Plan.waypoints has shape {waypoints.shape}, expected (6, 2)")
        if not np.all(np.isfinite(waypoints)):
            raise ValueError("Plan.waypoints contains NaN or infinity")
        object.__setattr__(self, "waypoints", _frozen(waypoints))
        if self.route_target is not None:
            target = np.asarray(self.route_target, dtype=np.float64)
            if target.shape != (2,) or not np.all(np.isfinite(target)):
                raise ValueError(f"Plan.route_target must be 2 finite numbers, got {target!r}")
            object.__setattr__(self, "route_target", _frozen(target))


@dataclass(frozen=True)
class Observation:
    """What an agent receives at each agent tick (10 Hz).

    images: (6, H, W, 3) uint8 or None when the rig has no cameras; cam_intrinsics (6, 3, 3);
    cam2ego (6, 4, 4); radar_points (P, F) with column names `radar_fields` (nuScenes fields plus
    `time_offset`); speed (m/s); imu: (accel_x, accel_y, yaw_rate); command: Command;
    target_point: (2,) next route target in the ego frame; privileged: the WorldState, only for
    agents that declare themselves privileged.
    """

    timestamp: float
    speed: float
    imu: np.ndarray
    command: Command
    target_point: np.ndarray
    images: np.ndarray | None = None
    cam_intrinsics: np.ndarray | None = None
    cam2ego: np.ndarray | None = None
    radar_points: np.ndarray | None = None
    radar_fields: tuple[str, ...] = ()
    privileged: WorldState | None = None
    extras: dict[str, Any] = field(default_factory=dict)
