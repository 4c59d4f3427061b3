"""Episode logs: compact world states per agent tick, the expert's plan as the label, the map once.

Images and radar are not stored: training renders them from these states with the same sensor code
as closed loop, so a dataset stays small and never goes stale when the sensors improve.
The format (one compressed `.npz` per episode, no pickles) is documented in docs/data.md.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sim.mapio import map_from_arrays, map_to_arrays
from sim.roads import MapData
from sim.types import (
    ActorArray,
    Command,
    EgoState,
    Plan,
    Weather,
    WeatherKind,
    WorldState,
)

FORMAT = "sparc-sim-episode-1"
EGO_FIELDS = ("x", "y", "yaw", "speed", "accel", "lat_accel", "yaw_rate", "steer")


@dataclass(frozen=True)
class EpisodeLog:
    """One expert episode at the agent rate (10 Hz).

    time: (T,); ego: (T, 8) EGO_FIELDS; actor_*: (T, N, ...) padded, actor_valid (T, N);
    lights: (T, S); plan: (T, 6, 2) expert waypoints in the ego frame (the label); command: (T,);
    target_point: (T, 2) ego frame; perturbed: (T,) the executed control was pushed off the expert's;
    route: (K, 2) world-frame route waypoints; info: scenario spec, seeds, outcome (JSON).
    """

    episode_id: str
    info: dict[str, Any]
    map: MapData
    weather: Weather
    route: np.ndarray
    time: np.ndarray
    ego: np.ndarray
    actor_id: np.ndarray
    actor_kind: np.ndarray
    actor_xyz: np.ndarray
    actor_yaw: np.ndarray
    actor_lwh: np.ndarray
    actor_velocity: np.ndarray
    actor_light: np.ndarray
    actor_valid: np.ndarray
    lights: np.ndarray
    plan: np.ndarray
    command: np.ndarray
    target_point: np.ndarray
    perturbed: np.ndarray

    def __len__(self) -> int:
        return len(self.time)

    def world(self, t: int) -> WorldState:
        """The WorldState of agent tick t, rebuilt exactly as it was logged."""
        e = self.ego[t]
        ego = EgoState(*(float(v) for v in e), time=float(self.time[t]))
        v = self.actor_valid[t]
        actors = ActorArray(
            id=self.actor_id[t][v],
            kind=self.actor_kind[t][v],
            xyz=self.actor_xyz[t][v],
            yaw=self.actor_yaw[t][v],
            lwh=self.actor_lwh[t][v],
            velocity=self.actor_velocity[t][v],
            valid=np.ones(int(v.sum()), dtype=bool),
            light_on=self.actor_light[t][v],
        )
        return WorldState(
            time=float(self.time[t]),
            tick=int(round(self.time[t] * 20)),
            ego=ego,
            actors=actors,
            lights=self.lights[t],
            map=self.map,
            weather=self.weather,
        )

    def save(self, path: Path) -> None:
        """Write atomically (temp file, then rename)."""
        arrays = {name: getattr(self, name) for name in _ARRAY_FIELDS}
        header = {
            "format": FORMAT,
            "episode_id": self.episode_id,
            "info": self.info,
            "weather": [
                self.weather.kind.value,
                self.weather.intensity,
                self.weather.secondary.value if self.weather.secondary else None,
                self.weather.secondary_intensity,
            ],
        }
        arrays["header"] = np.frombuffer(json.dumps(header, sort_keys=True).encode(), dtype=np.uint8)
        arrays.update(map_to_arrays(self.map))
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez_compressed(f, **arrays)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    @staticmethod
    def load(path: Path) -> EpisodeLog:
        """Read an episode; a file that is not one gets a ValueError naming it."""
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (OSError, ValueError) as exc:
            raise ValueError(f"{path}: not a readable episode log ({exc})") from None
        if "header" not in arrays:
            raise ValueError(f"{path}: not an episode log (no header)")
        header = json.loads(bytes(arrays["header"]).decode())
        if header.get("format") != FORMAT:
            raise ValueError(f"{path}: format {header.get('format')!r}, expected {FORMAT!r}")
        kind, intensity, secondary, secondary_intensity = header["weather"]
        weather = Weather(
            WeatherKind(kind), intensity, WeatherKind(secondary) if secondary else None, secondary_intensity
        )
        return EpisodeLog(
            episode_id=header["episode_id"],
            info=header["info"],
            map=map_from_arrays(arrays),
            weather=weather,
            **{name: arrays[name] for name in _ARRAY_FIELDS},
        )


_ARRAY_FIELDS = (
    "route",
    "time",
    "ego",
    "actor_id",
    "actor_kind",
    "actor_xyz",
    "actor_yaw",
    "actor_lwh",
    "actor_velocity",
    "actor_light",
    "actor_valid",
    "lights",
    "plan",
    "command",
    "target_point",
    "perturbed",
)


class EpisodeRecorder:
    """Accumulates agent ticks, then packs them into an EpisodeLog with padded actor arrays."""

    def __init__(
        self, episode_id: str, info: dict[str, Any], map_data: MapData, weather: Weather, route: np.ndarray
    ) -> None:
        self.episode_id = episode_id
        self.info = info
        self.map = map_data
        self.weather = weather
        self.route = route
        self._rows: list[tuple[WorldState, Plan, Command, np.ndarray, bool]] = []

    def add(
        self, world: WorldState, plan: Plan, command: Command, target_point: np.ndarray, perturbed: bool
    ) -> None:
        self._rows.append((world, plan, command, np.asarray(target_point, dtype=np.float64), perturbed))

    def finish(self, outcome: dict[str, Any]) -> EpisodeLog:
        rows = self._rows
        t_len = len(rows)
        n = max([len(w.actors) for w, *_ in rows] + [1])
        s = max([len(w.lights) for w, *_ in rows] + [0])

        def pad(shape: tuple[int, ...], dtype: type) -> np.ndarray:
            return np.zeros((t_len, n, *shape), dtype=dtype)

        out = {
            "actor_id": pad((), np.int64),
            "actor_kind": pad((), np.int8),
            "actor_xyz": pad((3,), np.float64),
            "actor_yaw": pad((), np.float64),
            "actor_lwh": pad((3,), np.float64),
            "actor_velocity": pad((2,), np.float64),
            "actor_light": pad((), bool),
            "actor_valid": pad((), bool),
        }
        lights = np.zeros((t_len, s), dtype=np.int8)
        for t, (world, *_rest) in enumerate(rows):
            a = world.actors
            k = len(a)
            out["actor_id"][t, :k] = a.id
            out["actor_kind"][t, :k] = a.kind
            out["actor_xyz"][t, :k] = a.xyz
            out["actor_yaw"][t, :k] = a.yaw
            out["actor_lwh"][t, :k] = a.lwh
            out["actor_velocity"][t, :k] = a.velocity
            out["actor_light"][t, :k] = a.light_on
            out["actor_valid"][t, :k] = True
            lights[t, : len(world.lights)] = world.lights
        return EpisodeLog(
            episode_id=self.episode_id,
            info={**self.info, "outcome": outcome},
            map=self.map,
            weather=self.weather,
            route=self.route,
            time=np.array([w.time for w, *_ in rows]),
            ego=np.array([[getattr(w.ego, f) for f in EGO_FIELDS] for w, *_ in rows]).reshape(
                t_len, len(EGO_FIELDS)
            ),
            lights=lights,
            plan=np.array([p.waypoints for _, p, *_ in rows]).reshape(t_len, 6, 2),
            command=np.array([int(c) for _, _, c, *_ in rows], dtype=np.int8),
            target_point=np.array([tp for *_, tp, _ in rows]).reshape(t_len, 2),
            perturbed=np.array([flag for *_, flag in rows], dtype=bool),
            **out,
        )
