"""Model configurations: `small` (trains on a laptop CPU) and `paper` (SpaRC-AD's published setting).

A config is a frozen dataclass; checkpoints store it as JSON in their header and `ModelConfig.from_dict`
validates it back, naming the field that is wrong. `radar=False` in either config drops every radar part
(encoder, frustum fusion, radar attention) and gives the camera-only SparseDrive-style baseline.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

DET_OPS = ("radar", "temporal", "self", "deformable", "ffn", "norm", "refine")
MOTION_OPS = ("temporal", "agent_agent", "agent_map", "ego_cross", "ego_radar", "ffn", "norm")
# SparseDrive's motion-planning layer (temp_gnn, gnn, norm, cross_gnn, norm, ffn, norm) plus the ego's
# cross-attention to the image features.
MOTION_LAYER = ("temporal", "agent_agent", "norm", "agent_map", "norm", "ego_cross", "norm", "ffn", "norm")
# Ours (`sparc-sim train --ego-radar`): the ego query also aggregates the radar points around the ego
# (range-adaptive, as the detection queries do; post-norm), after its image cross-attention.
_AFTER_EGO_CROSS = MOTION_LAYER.index("ego_cross") + 2
EGO_RADAR_LAYER = (*MOTION_LAYER[:_AFTER_EGO_CROSS], "ego_radar", *MOTION_LAYER[_AFTER_EGO_CROSS:])
RADAR_OPS = ("radar", "ego_radar")
SERIAL_ORDERS = ("z", "z-trans", "hilbert", "hilbert-trans")


class ConfigError(ValueError):
    """A model config that cannot be used; the message names the field."""


def _layers(count: int, radar_first: bool = True) -> tuple[tuple[str, ...], ...]:
    """Sparse4D's layer layout: a single-frame first layer, then temporal layers, radar aggregation first."""
    radar = ("radar",) if radar_first else ()
    first = (*radar, "deformable", "ffn", "norm", "refine")
    rest = (*radar, "temporal", "self", "norm", "deformable", "ffn", "norm", "refine")
    return (first,) + (rest,) * (count - 1)


@dataclass(frozen=True)
class LossWeights:
    """SparseDrive's weight of each training loss."""

    det_cls: float = 2.0
    det_box: float = 0.25
    map_cls: float = 1.0
    map_pts: float = 0.2
    motion_cls: float = 0.2
    motion_reg: float = 0.2
    plan_cls: float = 0.5
    plan_reg: float = 1.0
    depth: float = 0.2


# Fields added after checkpoint format 1 was fixed, with the value that gives the model as it was before they
# existed; a checkpoint header without them is read with these.
ADDED_SINCE_VERSION_1: dict[str, Any] = {"lead_head": False}


@dataclass(frozen=True)
class ModelConfig:
    """Every size and switch of the model. Lengths in metres, times in seconds.

    image_size is (height, width) of the camera images the model consumes; radar_sweeps is how many radar
    sweeps the sensor rig accumulates; det_ops / map_ops list, per decoder layer, the operations in order;
    motion_ops the operations of each motion-planning layer.
    """

    name: str = "small"
    radar: bool = True
    # cameras and image encoder
    num_cams: int = 6
    front_camera: int = 0
    image_size: tuple[int, int] = (128, 352)
    backbone_depth: int = 18
    backbone_width: int = 16
    fpn_separable: bool = True
    embed_dims: int = 128
    num_heads: int = 8
    depth_levels: int = 3
    max_depth: float = 60.0
    # radar
    radar_sweeps: int = 3
    radar_max_points: int = 768
    radar_blocks: int = 2
    radar_window: int = 64
    radar_voxel: float = 0.5
    radar_orders: tuple[str, ...] = SERIAL_ORDERS
    radar_det_range: float = 5.0
    radar_map_range: float = 3.0
    # detection
    num_classes: int = 10
    num_det_anchors: int = 200
    num_det_temporal: int = 100
    det_learned_keypoints: int = 6
    det_ops: tuple[tuple[str, ...], ...] = _layers(3)
    # map
    num_map_classes: int = 3
    num_map_anchors: int = 30
    map_points: int = 20
    num_map_temporal: int = 15
    map_ops: tuple[tuple[str, ...], ...] = _layers(3)
    # shared decoder settings
    weight_groups: int = 8
    ffn_ratio: int = 2
    queue_length: int = 3
    max_time_gap: float = 2.0
    confidence_decay: float = 0.6
    perception_range: float = 50.0
    # motion and planning
    motion_agents: int = 32
    motion_map: int = 10
    motion_layers: int = 3
    motion_ops: tuple[str, ...] = MOTION_LAYER
    forecast_steps: int = 12
    forecast_modes: int = 6
    plan_steps: int = 6
    plan_modes: int = 6
    num_commands: int = 3
    score_threshold: float = 0.3
    # Ego status (speed, longitudinal and lateral acceleration, yaw rate) added to the ego query, as
    # Bench2Drive's UniAD and VAD feed the CAN bus to their planners.
    ego_status: bool = True
    # Our addition, off in the paper's and the shipped configs: a head on the ego query that regresses the
    # gap to the nearest actor ahead in the ego's lane and that actor's speed (planning supervision that
    # asks the ego query for what radar measures directly; docs/model.md).
    lead_head: bool = False
    loss_weights: LossWeights = field(default_factory=LossWeights)

    def __post_init__(self) -> None:
        self._validate()

    def _fail(self, name: str, message: str) -> None:
        raise ConfigError(f"config field '{name}' is {getattr(self, name)!r}: {message}")

    def _validate(self) -> None:
        if self.backbone_depth not in (18, 50):
            self._fail("backbone_depth", "allowed: 18 or 50")
        positive = (
            "num_cams backbone_width embed_dims num_heads radar_sweeps radar_max_points radar_window "
            "num_classes num_det_anchors num_det_temporal num_map_classes num_map_anchors map_points "
            "num_map_temporal weight_groups ffn_ratio queue_length motion_agents motion_map motion_layers "
            "forecast_steps forecast_modes plan_steps plan_modes"
        ).split()
        for name in positive:
            if type(getattr(self, name)) is not int or getattr(self, name) <= 0:
                self._fail(name, "must be a positive integer")
        for name in ("radar_blocks", "det_learned_keypoints"):
            if type(getattr(self, name)) is not int or getattr(self, name) < 0:
                self._fail(name, "must be a non-negative integer")
        for name in (
            "radar_voxel radar_det_range radar_map_range max_depth perception_range max_time_gap"
        ).split():
            if not getattr(self, name) > 0:
                self._fail(name, "must be positive")
        for name in ("confidence_decay", "score_threshold"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                self._fail(name, "allowed: 0 to 1")
        if len(self.image_size) != 2 or any(not isinstance(s, int) or s < 32 for s in self.image_size):
            self._fail("image_size", "must be (height, width), integers of at least 32 pixels")
        if self.embed_dims % self.num_heads or self.embed_dims % self.weight_groups:
            self._fail("embed_dims", "must be divisible by num_heads and weight_groups")
        if not 0 <= self.front_camera < self.num_cams:
            self._fail("front_camera", f"must index one of the {self.num_cams} cameras")
        if not 1 <= self.depth_levels <= 4:
            self._fail("depth_levels", "allowed: 1 to 4 FPN levels")
        if self.num_det_temporal >= self.num_det_anchors:
            self._fail("num_det_temporal", "must be smaller than num_det_anchors")
        if self.num_map_temporal >= self.num_map_anchors:
            self._fail("num_map_temporal", "must be smaller than num_map_anchors")
        if self.map_points < 2:
            self._fail("map_points", "a polyline needs at least 2 points")
        if self.motion_agents > self.num_det_anchors:
            self._fail("motion_agents", f"must not exceed num_det_anchors ({self.num_det_anchors})")
        if self.motion_map > self.num_map_anchors:
            self._fail("motion_map", f"must not exceed num_map_anchors ({self.num_map_anchors})")
        if self.num_commands != 3:
            self._fail("num_commands", "the planner has exactly 3 commands (right, left, straight)")
        if not self.radar_orders or any(o not in SERIAL_ORDERS for o in self.radar_orders):
            self._fail("radar_orders", f"allowed orders: {', '.join(SERIAL_ORDERS)}")
        for name in ("det_ops", "map_ops"):
            layers = getattr(self, name)
            if len(layers) != len(self.det_ops):
                self._fail(name, "det_ops and map_ops must have the same number of layers")
            for ops in layers:
                if not ops or ops[-1] != "refine" or any(op not in DET_OPS for op in ops):
                    self._fail(name, f"each layer uses operations from {DET_OPS} and ends with 'refine'")
        if not self.motion_ops or any(op not in MOTION_OPS for op in self.motion_ops):
            self._fail("motion_ops", f"allowed operations: {MOTION_OPS}")

    @property
    def decoder_layers(self) -> int:
        return len(self.det_ops)

    def _built(self, ops: tuple[str, ...]) -> tuple[str, ...]:
        """ops as built: radar operations dropped with radar off."""
        return ops if self.radar else tuple(op for op in ops if op not in RADAR_OPS)

    def layer_ops(self, kind: str) -> tuple[tuple[str, ...], ...]:
        """The decoder operations of `kind` ('det' or 'map'); radar operations dropped with radar off."""
        return tuple(self._built(ops) for ops in (self.det_ops if kind == "det" else self.map_ops))

    @property
    def motion_layer_ops(self) -> tuple[str, ...]:
        """The operations of each motion-planning layer; radar operations dropped with radar off."""
        return self._built(self.motion_ops)

    def with_radar(self, radar: bool) -> ModelConfig:
        return dataclasses.replace(self, radar=radar)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(data: dict[str, Any]) -> ModelConfig:
        """Validate a dict (a checkpoint header's config) into a ModelConfig; ConfigError names the field."""
        fields = ModelConfig.__dataclass_fields__
        unknown = sorted(set(data) - set(fields))
        if unknown:
            raise ConfigError(f"config field '{unknown[0]}' is not a model setting")
        data = {**ADDED_SINCE_VERSION_1, **data}
        missing = sorted(set(fields) - set(data))
        if missing:
            raise ConfigError(f"config field '{missing[0]}' is missing")
        values: dict[str, Any] = {}
        defaults = ModelConfig()
        for name, value in data.items():
            expected = getattr(defaults, name)
            values[name] = _coerce(name, value, expected)
        return ModelConfig(**values)


def _coerce(name: str, value: Any, expected: Any) -> Any:
    """Turn JSON values back into the type of the default (lists into tuples), checking the type."""
    if isinstance(expected, bool):
        ok = isinstance(value, bool)
    elif isinstance(expected, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(expected, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif isinstance(expected, str):
        ok = isinstance(value, str)
    elif isinstance(expected, LossWeights):
        keys = [f.name for f in dataclasses.fields(LossWeights)]
        if not (isinstance(value, dict) and sorted(value) == sorted(keys)):
            raise ConfigError(f"config field '{name}' is {value!r}: needs exactly the keys {sorted(keys)}")
        ok = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value.values())
        value = LossWeights(**{k: float(v) for k, v in value.items()}) if ok else value
    else:
        ok = isinstance(value, (list, tuple))
        if ok:
            value = tuple(tuple(v) if isinstance(v, (list, tuple)) else v for v in value)
    if not ok:
        raise ConfigError(f"config field '{name}' is {value!r}: expected {type(expected).__name__}")
    return value


def small(radar: bool = True) -> ModelConfig:
    """Trains on a CPU: ResNet-18 at quarter width, 128x352, 128 dims, 200 anchors, 30 polylines, 3 layers."""
    return ModelConfig(radar=radar)


def paper(radar: bool = True) -> ModelConfig:
    """SpaRC-AD / SparseDrive: ResNet-50, 256x704, 256 dims, 900 anchors (600 temporal), 100 x 20 polylines,
    6 layers, 6 radar sweeps."""
    return ModelConfig(
        name="paper",
        radar=radar,
        image_size=(256, 704),
        backbone_depth=50,
        backbone_width=64,
        fpn_separable=False,
        embed_dims=256,
        num_heads=8,
        radar_sweeps=6,
        radar_max_points=2048,
        radar_blocks=4,
        radar_window=128,
        num_det_anchors=900,
        num_det_temporal=600,
        det_ops=_layers(6),
        num_map_anchors=100,
        num_map_temporal=33,
        map_ops=_layers(6),
        ffn_ratio=4,
        motion_agents=50,
    )


CONFIGS = {"small": small, "paper": paper}


def get_config(name: str, radar: bool = True) -> ModelConfig:
    if name not in CONFIGS:
        raise ConfigError(f"unknown model config {name!r}: allowed {sorted(CONFIGS)}")
    return CONFIGS[name](radar)
