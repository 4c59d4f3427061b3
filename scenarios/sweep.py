"""Validated schema of sweep files (TOML): a base scenario, parameter axes, sampling, the agent.

```toml
name = "cut_in"
type = "StaticCutIn"            # the base scenario type
seed = 7
repetitions = 1
sampling = "grid"               # or "random" with `samples = N`
agent = "expert"
base = { road = { length = 120.0 } }   # ScenarioSpec fields every point shares

[[axes]]
name = "gap"
target = "params.trigger_distance"
range = { start = 3.0, stop = 30.0, step = 3.0 }

[[axes]]
target = "weather"
values = ["clear", { kind = "rain", intensity = 0.7 }]
```

An axis sets one field of the scenario: `params.<name>` (a parameter of the type), `road.<field>`,
`traffic.<field>`, `trigger_scale`, `weather` (names or weather tables) or `type` (scenario type
names). Its levels are a list (`values`), a range with a step (`range`, stop included), or, with
random sampling only, a distribution. Every error names the file, the field and what is allowed, in
one line (`ScenarioFileError`).
"""

from __future__ import annotations

import itertools
import math
import zlib
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np
from pydantic import (
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from scenarios.schema import (
    BackendName,
    RoadSpec,
    ScenarioFileError,
    ScenarioSpec,
    TrafficDensity,
    WeatherName,
    WeatherSpec,
    _read_toml,
    _Strict,
)

MAX_POINTS = 100_000
RANDOM_DIGITS = 4  # significant digits of values drawn from a distribution
NAME_PATTERN = r"^[A-Za-z][A-Za-z0-9_]*$"
# Columns of the sweep table that an axis name may not shadow.
RESERVED_NAMES = frozenset(
    {
        "index",
        "route_id",
        "point",
        "repetition",
        "scenario_type",
        "weather_id",
        "status",
        "success",
        "driving_score",
        "route_completion",
        "penalty",
        "infractions",
        "error",
        "duration_game",
        "duration_system",
    }
)
WEATHER_NAMES: tuple[str, ...] = get_args(WeatherName)
NUMERIC_TARGETS: dict[str, type[_Strict]] = {"road": RoadSpec, "traffic": TrafficDensity}


class Range(_Strict):
    """start, start + step, ... up to stop (included when it falls on a step)."""

    model_config = ConfigDict(allow_inf_nan=False)  # merged with _Strict's
    start: float
    stop: float
    step: float = Field(gt=0.0)

    @model_validator(mode="after")
    def _ordered(self) -> Range:
        if self.stop < self.start:
            raise ValueError(f"stop {self.stop} is below start {self.start}")
        if (self.stop - self.start) / self.step > MAX_POINTS:
            raise ValueError(f"more than {MAX_POINTS} steps")
        return self

    def values(self) -> list[float]:
        count = int(math.floor((self.stop - self.start) / self.step + 1e-9)) + 1
        return [round(self.start + k * self.step, 9) for k in range(count)]


class Distribution(_Strict):
    """uniform(low, high), or normal(mean, std) clipped to low..high when given."""

    model_config = ConfigDict(allow_inf_nan=False)  # merged with _Strict's
    kind: Literal["uniform", "normal"]
    low: float | None = None
    high: float | None = None
    mean: float | None = None
    std: float | None = Field(None, gt=0.0)

    @model_validator(mode="after")
    def _complete(self) -> Distribution:
        if self.kind == "uniform" and (self.low is None or self.high is None):
            raise ValueError("a uniform distribution needs low and high")
        if self.kind == "normal" and (self.mean is None or self.std is None):
            raise ValueError("a normal distribution needs mean and std")
        if self.low is not None and self.high is not None and self.high < self.low:
            raise ValueError(f"high {self.high} is below low {self.low}")
        return self

    def bounds(self) -> tuple[float, float]:
        low = -math.inf if self.low is None else self.low
        high = math.inf if self.high is None else self.high
        return low, high

    def draw(self, rng: np.random.Generator) -> float:
        if self.kind == "uniform":
            value = float(rng.uniform(self.low, self.high))
        else:
            value = float(np.clip(rng.normal(self.mean, self.std), *self.bounds()))
        return float(f"{value:.{RANDOM_DIGITS}g}")


AxisValue = float | str | WeatherSpec


class Axis(_Strict):
    """One swept field. name: the column and route-id label (default: the target's last part);
    offset: added to a numeric level before it is set, so an axis can be swept in the units a
    reader wants (a bumper gap) while the scenario takes another reference (rear axle to centre)."""

    target: str
    name: str | None = Field(None, pattern=NAME_PATTERN)
    values: list[AxisValue] | None = Field(None, min_length=1)
    range: Range | None = None
    distribution: Distribution | None = None
    offset: float = 0.0

    @field_validator("target")
    @classmethod
    def _known_target(cls, value: str) -> str:
        group, _, field = value.partition(".")
        if value in ("weather", "type", "trigger_scale") or group == "params" and field:
            return value
        if group in NUMERIC_TARGETS and field in NUMERIC_TARGETS[group].model_fields:
            return value
        fields = [f"{g}.{f}" for g, model in NUMERIC_TARGETS.items() for f in model.model_fields]
        allowed = ", ".join(["params.<name>", *fields, "trigger_scale", "weather", "type"])
        raise ValueError(f"unknown target {value!r}; allowed: {allowed}")

    @model_validator(mode="after")
    def _one_source(self) -> Axis:
        given = [k for k in ("values", "range", "distribution") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(
                f"give exactly one of values, range, distribution (got {', '.join(given) or 'none'})"
            )
        categorical = self.target in ("weather", "type")
        if categorical and self.values is None:
            raise ValueError(f"target {self.target} takes values, not a range or a distribution")
        if categorical and self.offset:
            raise ValueError(f"offset: target {self.target} is not numeric")
        for value in self.values or ():
            if self.target == "type" and not isinstance(value, str):
                raise ValueError(f"values: {value!r} is not a scenario type name")
            if self.target == "weather" and not isinstance(value, WeatherSpec):
                if value not in WEATHER_NAMES:
                    raise ValueError(
                        f"values: {value!r} is not a weather; allowed: {', '.join(WEATHER_NAMES)} or a table"
                    )
            if not categorical and not isinstance(value, float):
                raise ValueError(f"values: {value!r} is not a number (target {self.target})")
        if self.target == "weather":
            object.__setattr__(self, "values", [weather_of(v) for v in self.values or ()])
        if self.name is None:
            object.__setattr__(self, "name", self.target.rpartition(".")[2])
        if self.name in RESERVED_NAMES:
            raise ValueError(f"name {self.name!r} is a column of the sweep table; choose another")
        return self

    @property
    def numeric(self) -> bool:
        return self.target not in ("weather", "type")

    def levels(self) -> list[AxisValue]:
        """The finite levels of a list or range axis (a distribution has none)."""
        if self.range is not None:
            return list(self.range.values())
        return list(self.values or ())


@dataclass(frozen=True)
class SweepPoint:
    """One point of the sweep: its scenario and the value of each axis (numbers, weather ids or
    type names, by axis name)."""

    index: int
    spec: ScenarioSpec
    values: tuple[tuple[str, float | str], ...]


class SweepBase(_Strict):
    """The ScenarioSpec fields every point shares (the axes override them)."""

    town: str = "Synthetic"
    backend: BackendName = "highway"
    seed: int = Field(0, ge=0)
    weather: WeatherSpec = WeatherSpec()
    weather_id: str = "0"
    road: RoadSpec = RoadSpec()
    traffic: TrafficDensity = TrafficDensity()
    trigger_scale: float = Field(1.0, ge=0.3, le=3.0)
    params: dict[str, float] = Field(default_factory=dict)


class SweepSpec(_Strict):
    """A sweep: the base scenario, its axes, how points are sampled, and who drives."""

    name: str = Field(pattern=r"^[A-Za-z0-9_-]+$")
    type: str
    seed: int = Field(0, ge=0)
    repetitions: int = Field(1, ge=1, le=1000)
    sampling: Literal["grid", "random"] = "grid"
    samples: int | None = Field(None, ge=1, le=MAX_POINTS)
    agent: str = "expert"
    checkpoint: str | None = None
    wall_budget: float = Field(600.0, gt=0.0, description="s of wall clock per route")
    base: SweepBase = SweepBase()
    axes: list[Axis] = Field(min_length=1)
    _points: tuple[SweepPoint, ...] = PrivateAttr(default=())

    @field_validator("type")
    @classmethod
    def _known_type(cls, value: str) -> str:
        return _check_type(value)

    @field_validator("axes")
    @classmethod
    def _axes_fit(cls, axes: list[Axis], info: ValidationInfo) -> list[Axis]:
        names = [a.name for a in axes]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise ValueError(f"duplicate axis name {', '.join(str(d) for d in duplicates)}")
        targets = [a.target for a in axes]
        if len(set(targets)) != len(targets):
            raise ValueError("two axes set the same target")
        if info.data.get("sampling", "grid") == "grid":
            for axis in axes:
                if axis.distribution is not None:
                    raise ValueError(f'{axis.name}: a distribution needs sampling = "random"')
        base_type = info.data.get("type")
        if base_type is None:
            return axes
        types = [base_type]
        for axis in axes:
            if axis.target == "type":
                types = [_check_type(str(v), f"{axis.name}: ") for v in axis.levels()]
        for axis in axes:
            if axis.target.startswith("params."):
                _check_param(axis, types)
            if axis.target.startswith("road."):
                _check_road_field(axis, types)
        base = info.data.get("base")
        for key in base.params if base is not None else ():
            for type_name in types:
                allowed = _type_params(type_name)
                if key not in allowed:
                    names = ", ".join(sorted(allowed)) or "none"
                    raise ValueError(f"base.params.{key}: not a parameter of {type_name}; allowed: {names}")
        return axes

    @model_validator(mode="after")
    def _expand(self) -> SweepSpec:
        if self.sampling == "random" and self.samples is None:
            raise ValueError("samples: random sampling needs the number of samples")
        if self.sampling == "grid" and self.samples is not None:
            raise ValueError("samples: only random sampling takes samples (a grid has every combination)")
        count = self.samples or math.prod(len(a.levels()) for a in self.axes)
        if count * self.repetitions > MAX_POINTS:
            raise ValueError(
                f"axes: {count} points x {self.repetitions} repetitions exceed {MAX_POINTS} routes"
            )
        self._points = tuple(self._build_points())
        return self

    @property
    def points(self) -> tuple[SweepPoint, ...]:
        return self._points

    def _build_points(self) -> list[SweepPoint]:
        if self.sampling == "grid":
            combos = list(itertools.product(*(axis.levels() for axis in self.axes)))
            ids = [self._route_id(None, combo) for combo in combos]
        else:
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, zlib.crc32(self.name.encode())]))
            combos = [tuple(_draw(axis, rng) for axis in self.axes) for _ in range(self.samples or 0)]
            ids = [self._route_id(k, combo) for k, combo in enumerate(combos)]
        repeated = sorted(i for i, n in Counter(ids).items() if n > 1)
        if repeated:
            raise ValueError(
                f"axes: two points would share the route id {repeated[0]!r} (a repeated level, or levels"
                " that print alike at 6 significant digits); give distinct levels"
            )
        base = self.base.model_dump()
        points = []
        for index, (route_id, combo) in enumerate(zip(ids, combos, strict=True)):
            data = {**base, "route_id": route_id, "type": self.type, "params": dict(base["params"])}
            data["road"], data["traffic"] = dict(base["road"]), dict(base["traffic"])
            values = []
            for axis, value in zip(self.axes, combo, strict=True):
                values.append((str(axis.name), _apply(data, axis, value)))
            try:
                spec = ScenarioSpec.model_validate(data)
            except ValidationError as exc:
                raise ValueError(f"axes: point {route_id}: {_first_error(exc)}") from None
            points.append(SweepPoint(index, spec, tuple(values)))
        return points

    def _route_id(self, sample: int | None, combo: tuple[AxisValue, ...]) -> str:
        parts = [self.name] if sample is None else [self.name, f"s{sample:05d}"]
        parts += [f"{axis.name}-{_label(value)}" for axis, value in zip(self.axes, combo, strict=True)]
        return ".".join(parts)


def _check_type(value: str, prefix: str = "") -> str:
    from scenarios.library import SCENARIO_TYPES

    if value not in SCENARIO_TYPES:
        raise ValueError(
            f"{prefix}unknown scenario type {value!r}; allowed: {', '.join(sorted(SCENARIO_TYPES))}"
        )
    return value


def _type_params(type_name: str) -> dict[str, tuple[float, float, float]]:
    from scenarios.library import SCENARIO_TYPES

    return SCENARIO_TYPES[type_name].params


def _check_param(axis: Axis, types: list[str]) -> None:
    key = axis.target.partition(".")[2]
    for type_name in types:
        params = _type_params(type_name)
        if key not in params:
            names = ", ".join(sorted(params)) or "none"
            raise ValueError(f"{axis.name}: {key} is not a parameter of {type_name}; allowed: {names}")
        low, high, _ = params[key]
        if axis.distribution is not None:
            d_low, d_high = axis.distribution.bounds()
            if axis.distribution.kind == "normal" and (math.isinf(d_low) or math.isinf(d_high)):
                raise ValueError(
                    f"{axis.name}: a normal distribution of {key} needs low and high within {low:g}..{high:g}"
                )
            values = [d_low + axis.offset, d_high + axis.offset]
        else:
            values = [float(v) + axis.offset for v in axis.levels()]
        outside = [v for v in values if not low <= v <= high]
        if outside:
            shifted = f" (level + offset {axis.offset:g})" if axis.offset else ""
            raise ValueError(
                f"{axis.name}: {key} = {outside[0]:g}{shifted} is outside {low:g}..{high:g} for {type_name}"
            )


def _check_road_field(axis: Axis, types: list[str]) -> None:
    """A road field the type's builder never reads would give identical points."""
    from scenarios.library import SCENARIO_TYPES

    key = axis.target.partition(".")[2]
    for type_name in types:
        unused = SCENARIO_TYPES[type_name].unused_road
        if key in unused:
            used = ", ".join(f"road.{f}" for f in RoadSpec.model_fields if f not in unused)
            raise ValueError(
                f"{axis.name}: {type_name} does not use road.{key} (its layout is fixed there), so its "
                f"points would all be the same; it uses {used}"
            )


def _draw(axis: Axis, rng: np.random.Generator) -> AxisValue:
    if axis.distribution is not None:
        return axis.distribution.draw(rng)
    levels = axis.levels()
    return levels[int(rng.integers(len(levels)))]


def weather_of(value: AxisValue) -> WeatherSpec:
    """A weather level: a table, or a name at full intensity ('clear' has none)."""
    if isinstance(value, WeatherSpec):
        return value
    return WeatherSpec(kind=value, intensity=0.0 if value == "clear" else 1.0)  # type: ignore[arg-type]


def weather_label(weather: WeatherSpec) -> str:
    """The weather id of a weather level, as the shipped suites name them: clear, rain70, ..."""
    label = weather.kind if weather.kind == "clear" else f"{weather.kind}{round(weather.intensity * 100)}"
    if weather.secondary:
        label += f"_{weather.secondary}{round(weather.secondary_intensity * 100)}"
    return label


def _label(value: AxisValue) -> str:
    if isinstance(value, WeatherSpec):
        return weather_label(value)
    if isinstance(value, float):
        return f"{value:g}"
    return value


def _apply(data: dict[str, Any], axis: Axis, value: AxisValue) -> float | str:
    """Set the axis's target in the ScenarioSpec data; return the table value of the level."""
    target = axis.target
    if target == "weather":
        weather = weather_of(value)
        data["weather"] = weather.model_dump()
        data["weather_id"] = weather_label(weather)
        return data["weather_id"]
    if target == "type":
        data["type"] = value
        return str(value)
    number = float(value)  # type: ignore[arg-type]
    group, _, field = target.partition(".")
    if field:
        data[group][field] = number + axis.offset
    else:
        data[group] = number + axis.offset
    return number


def _first_error(exc: ValidationError) -> str:
    """`loc: message` of the first error (just the message for a whole-model check)."""
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err["loc"])
    msg = "unknown field" if err["type"] == "extra_forbidden" else err["msg"].removeprefix("Value error, ")
    more = f" (and {len(exc.errors()) - 1} more)" if len(exc.errors()) > 1 else ""
    return f"{loc}: {msg}{more}" if loc else f"{msg}{more}"


def load_sweep(path: str | Path) -> SweepSpec:
    """A sweep file, validated; its points are expanded (and checked) on load."""
    path = Path(path)
    data = _read_toml(path)
    try:
        return SweepSpec.model_validate(data)
    except ValidationError as exc:
        raise ScenarioFileError(f"{path}: {_first_error(exc)}") from None
