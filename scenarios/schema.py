"""Validated schema of scenario and suite files (TOML).

Every error names the file, the field and what is allowed, in one line.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import tomllib
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from sim.types import Weather, WeatherKind

WeatherName = Literal["clear", "cloudy", "rain", "fog", "night"]
BackendName = Literal["highway", "sumo"]


class ScenarioFileError(ValueError):
    """A scenario, suite or sweep file that cannot be used. The message is one line."""


ROUTE_ID_PATTERN = r"^[A-Za-z0-9_.-]+$"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class WeatherSpec(_Strict):
    kind: WeatherName = "clear"
    intensity: float = Field(0.0, ge=0.0, le=1.0)
    secondary: WeatherName | None = None
    secondary_intensity: float = Field(0.0, ge=0.0, le=1.0)

    def to_weather(self) -> Weather:
        return Weather(
            WeatherKind(self.kind),
            self.intensity,
            WeatherKind(self.secondary) if self.secondary else None,
            self.secondary_intensity,
        )


class RoadSpec(_Strict):
    """Road parameters; each scenario type has defaults for what is not given."""

    lanes: int | None = Field(None, ge=1, le=5)
    lane_width: float = Field(3.5, ge=2.8, le=4.5)
    speed_limit: float | None = Field(None, ge=5.0, le=36.0, description="m/s")
    curve_radius: float | None = Field(None, ge=40.0, le=2000.0, description="m; none: straight")
    length: float | None = Field(None, ge=100.0, le=400.0, description="route length, m")


class TrafficDensity(_Strict):
    density: float = Field(0.3, ge=0.0, le=1.0, description="share of the jam density, 0..1")
    speed_factor: float = Field(0.9, ge=0.3, le=1.3, description="target speed / speed limit")


class ScenarioSpec(_Strict):
    """One route with one scenario."""

    route_id: str = Field(min_length=1, pattern=ROUTE_ID_PATTERN)
    type: str
    name: str | None = None
    town: str = "Synthetic"
    backend: BackendName = "highway"
    seed: int = Field(0, ge=0)
    weather: WeatherSpec = WeatherSpec()
    weather_id: str = "0"
    road: RoadSpec = RoadSpec()
    traffic: TrafficDensity = TrafficDensity()
    trigger_scale: float = Field(1.0, ge=0.3, le=3.0, description="multiplies the type's trigger distances")
    params: dict[str, float] = Field(default_factory=dict)

    @field_validator("type")
    @classmethod
    def _known_type(cls, value: str) -> str:
        from scenarios.library import SCENARIO_TYPES

        if value not in SCENARIO_TYPES:
            allowed = ", ".join(sorted(SCENARIO_TYPES))
            raise ValueError(f"unknown scenario type {value!r}; allowed: {allowed}")
        return value

    @model_validator(mode="after")
    def _check_params(self) -> ScenarioSpec:
        from scenarios.library import SCENARIO_TYPES

        needs = SCENARIO_TYPES[self.type].backend
        if needs != "highway" and self.backend != needs:
            raise ValueError(f'backend: {self.type} needs backend = "{needs}"')
        allowed = SCENARIO_TYPES[self.type].params
        for key, value in self.params.items():
            if key not in allowed:
                names = ", ".join(sorted(allowed)) or "none"
                raise ValueError(f"params.{key}: not a parameter of {self.type}; allowed: {names}")
            low, high, _ = allowed[key]
            if not low <= value <= high:
                raise ValueError(f"params.{key}: {value} is outside {low}..{high}")
        for key, (low, high) in SCENARIO_TYPES[self.type].road.items():
            value = getattr(self.road, key)
            if value is not None and not low <= value <= high:
                raise ValueError(f"road.{key}: {value:g} is outside {low:g}..{high:g} for {self.type}")
        return self

    @property
    def scenario_name(self) -> str:
        return self.name or f"{self.type}_1"

    def param(self, key: str) -> float:
        from scenarios.library import SCENARIO_TYPES

        return float(self.params.get(key, SCENARIO_TYPES[self.type].params[key][2]))


class Variant(_Strict):
    """One variant of a suite matrix: overrides applied to every type."""

    suffix: str = Field(pattern=r"^[A-Za-z0-9_]+$")
    road: RoadSpec = RoadSpec()
    traffic: TrafficDensity = TrafficDensity()
    trigger_scale: float = Field(1.0, ge=0.3, le=3.0)
    weather: WeatherSpec = WeatherSpec()
    weather_id: str = "0"


class SuiteSpec(_Strict):
    """A list of routes, given explicitly and/or as every type x every variant."""

    name: str
    seed: int = Field(0, ge=0)
    routes: list[ScenarioSpec] = Field(default_factory=list)
    types: list[str] | Literal["all"] = Field(default_factory=list)
    variants: list[Variant] = Field(default_factory=list)

    @model_validator(mode="after")
    def _expand(self) -> SuiteSpec:
        from scenarios.library import SCENARIO_TYPES

        types = (
            sorted(t for t, spec in SCENARIO_TYPES.items() if spec.backend == "highway")
            if self.types == "all"
            else self.types
        )
        for n, t in enumerate(types):
            if t not in SCENARIO_TYPES:
                allowed = ", ".join(sorted(SCENARIO_TYPES))
                raise ValueError(f"types.{n}: unknown scenario type {t!r}; allowed: {allowed}")
        if types and self.variants and not re.fullmatch(ROUTE_ID_PATTERN, f"{self.name}_x"):
            raise ValueError(
                f"name: {self.name!r} starts every generated route id; use letters, digits, '_', '.' and '-'"
            )
        routes = list(self.routes)
        for n, t in enumerate(types):
            for k, v in enumerate(self.variants):
                # A generated route's problem is the variant's (or the type's), not a field of the file.
                try:
                    spec = ScenarioSpec(
                        route_id=f"{self.name}_{t}_{v.suffix}",
                        type=t,
                        backend=SCENARIO_TYPES[t].backend,
                        seed=self.seed + 1000 * n + k,
                        road=v.road,
                        traffic=v.traffic,
                        trigger_scale=v.trigger_scale,
                        weather=v.weather,
                        weather_id=v.weather_id,
                    )
                except ValidationError as exc:
                    err = exc.errors()[0]
                    raise ValueError(f"variants.{k} ({v.suffix}) with type {t}: {_located(err)}") from None
                routes.append(spec)
        if not routes:
            raise ValueError("routes: a suite needs at least one route (routes, or types with variants)")
        ids = [r.route_id for r in routes]
        duplicates = sorted({i for i in ids if ids.count(i) > 1})
        if duplicates:
            raise ValueError(f"routes: duplicate route_id {', '.join(duplicates)}")
        object.__setattr__(self, "routes", routes)
        object.__setattr__(self, "types", [])
        object.__setattr__(self, "variants", [])
        return self


def _format_error(path: Path, exc: ValidationError) -> str:
    err = exc.errors()[0]
    more = f" (and {len(exc.errors()) - 1} more)" if len(exc.errors()) > 1 else ""
    return f"{path}: {_located(err)}{more}"


def _located(err: Mapping[str, Any]) -> str:
    """'field.path: message' of one pydantic error. A model-wide check has no location: its message
    starts with the field it is about."""
    loc = ".".join(str(part) for part in err["loc"])
    msg = "unknown field" if err["type"] == "extra_forbidden" else err["msg"].removeprefix("Value error, ")
    return f"{loc}: {msg}" if loc else msg


def _read_toml(path: Path) -> dict:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ScenarioFileError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ScenarioFileError(f"{path}: is a directory; give a scenario .toml file") from None
    except OSError as exc:
        raise ScenarioFileError(f"{path}: cannot be read ({exc.strerror})") from None
    except UnicodeDecodeError as exc:
        raise ScenarioFileError(
            f"{path}: not valid TOML: not UTF-8 text ({exc.reason} at byte {exc.start})"
        ) from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioFileError(f"{path}: not valid TOML: {exc}") from None


def load_scenario(path: str | Path) -> ScenarioSpec:
    path = Path(path)
    try:
        return ScenarioSpec.model_validate(_read_toml(path))
    except ValidationError as exc:
        raise ScenarioFileError(_format_error(path, exc)) from None


def load_suite(path: str | Path) -> SuiteSpec:
    """A suite file, or a single scenario file seen as a suite of one route."""
    path = Path(path)
    data = _read_toml(path)
    try:
        if "route_id" in data:
            spec = ScenarioSpec.model_validate(data)
            return SuiteSpec(name=path.stem, routes=[spec])
        return SuiteSpec.model_validate(data)
    except ValidationError as exc:
        raise ScenarioFileError(_format_error(path, exc)) from None
