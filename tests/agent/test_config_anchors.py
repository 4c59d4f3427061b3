"""Configs (sizes, validation, JSON round trip) and anchor tables (defaults, k-means from label files)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from agent.data import EpisodeRecorder
from agent.sparcad.anchors import default_anchors, frame_labels, kmeans_anchors, load_anchors, main
from agent.sparcad.config import ConfigError, ModelConfig, get_config, paper, small
from agent.sparcad.map_head import MAP_CLASSES
from agent.sparcad.model import SparcAdModel
from sim.roads import Section, corridor
from sim.types import ActorArray, ActorKind, ActorRow, Command, EgoState, Plan, Weather, WorldState


def test_named_configs_have_the_issue_sizes():
    s, p = small(), paper()
    assert (s.backbone_depth, s.image_size, s.embed_dims, s.decoder_layers, s.radar_sweeps) == (
        18,
        (128, 352),
        128,
        3,
        3,
    )
    assert (s.num_det_anchors, s.num_map_anchors, s.map_points) == (200, 30, 20)
    assert (p.backbone_depth, p.image_size, p.embed_dims, p.decoder_layers, p.radar_sweeps) == (
        50,
        (256, 704),
        256,
        6,
        6,
    )
    assert (p.num_det_anchors, p.num_map_anchors, p.map_points, p.backbone_width) == (900, 100, 20, 64)
    assert (p.forecast_steps, p.forecast_modes, p.plan_steps, p.plan_modes) == (12, 6, 6, 6)
    assert get_config("paper", radar=False).radar is False


def test_config_round_trips_through_json():
    cfg = dataclasses.replace(paper(radar=False), lead_head=True)
    assert ModelConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_a_header_from_before_the_lead_head_reads_as_without_it():
    data = dataclasses.replace(small(), lead_head=True).to_dict()
    del data["lead_head"]
    assert ModelConfig.from_dict(data) == small()


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"backbone_depth": 34}, "backbone_depth"),
        ({"embed_dims": 100}, "embed_dims"),
        ({"num_det_temporal": 300}, "num_det_temporal"),
        ({"det_ops": (("radar", "ffn"),) * 3}, "det_ops"),
        ({"radar_orders": ("peano",)}, "radar_orders"),
        ({"image_size": (16, 64)}, "image_size"),
        ({"radar_blocks": -3}, "radar_blocks"),
        ({"det_learned_keypoints": -2}, "det_learned_keypoints"),
        ({"num_heads": True}, "num_heads"),
        ({"confidence_decay": 1.5}, "confidence_decay"),
        ({"score_threshold": -0.1}, "score_threshold"),
        ({"max_time_gap": 0.0}, "max_time_gap"),
        ({"motion_agents": 500}, "motion_agents"),
        ({"motion_map": 31}, "motion_map"),
    ],
)
def test_bad_configs_name_the_field(change, field):
    with pytest.raises(ConfigError, match=f"'{field}'"):
        dataclasses.replace(small(), **change)


def test_from_dict_rejects_unknown_and_wrongly_typed_fields():
    data = small().to_dict()
    with pytest.raises(ConfigError, match="'colour' is not a model setting"):
        ModelConfig.from_dict({**data, "colour": "red"})
    with pytest.raises(ConfigError, match="'radar'"):
        ModelConfig.from_dict({**data, "radar": "yes"})
    weights = dict(data["loss_weights"])
    del weights["depth"]
    with pytest.raises(ConfigError, match="'loss_weights' .* needs exactly the keys"):
        ModelConfig.from_dict({**data, "loss_weights": weights})
    with pytest.raises(ConfigError, match="'loss_weights' .* expected LossWeights"):
        ModelConfig.from_dict({**data, "loss_weights": {**data["loss_weights"], "depth": "0.2"}})
    assert (
        ModelConfig.from_dict(
            {**data, "loss_weights": {**data["loss_weights"], "depth": 1}}
        ).loss_weights.depth
        == 1.0
    )


def test_map_classes_follow_the_sensor_labels():
    from sensors.observation import MapClass

    assert MAP_CLASSES == tuple(c.name.lower() for c in MapClass)


def test_default_anchors_fit_the_configs():
    for cfg in (small(), paper()):
        tables = default_anchors(cfg)
        tables.check(cfg)
        assert np.hypot(tables.det[:, 0], tables.det[:, 1]).max() <= cfg.perception_range
        assert np.isfinite(tables.plan).all()
        assert tables.plan[1, :, -1, 1].min() > 0 > tables.plan[0, :, -1, 1].max()  # left turns left


def _episode(ticks: int = 40):
    """An expert-like episode on a straight two-lane road: four cars ahead, all at 3 m/s."""
    map_data = corridor("straight", (Section(200.0),), lanes_forward=2).map_data()
    recorder = EpisodeRecorder("e0", {}, map_data, Weather(), np.zeros((2, 2)))
    for t in range(ticks):
        time = t * 0.1
        ego = EgoState(x=10 + 5 * time, y=-1.75, yaw=0.0, speed=5.0, time=time)
        rows = [
            ActorRow(
                i + 1,
                ActorKind.CAR,
                (20 + 8 * i + 3 * time, -1.75 - 3.5 * (i % 2), 0.75),
                0.0,
                (4.6, 1.9, 1.5),
                (3.0, 0.0),
            )
            for i in range(4)
        ]
        world = WorldState(time, 2 * t, ego, ActorArray.from_rows(rows), np.zeros(0, np.int8), map_data)
        plan = Plan(np.column_stack([np.arange(1, 7) * 2.5, np.zeros(6)]))
        recorder.add(world, plan, Command.LANE_FOLLOW, np.array([10.0, 0.0]), False)
    return recorder.finish({})


def test_frame_labels_are_in_the_ego_frame():
    cfg = small()
    log = _episode()
    labels = frame_labels(log, 0, cfg)
    np.testing.assert_allclose(labels.boxes[:, 0], [10.0, 18.0, 26.0, 34.0])
    np.testing.assert_allclose(labels.boxes[:, 1], [0.0, -3.5, 0.0, -3.5])
    # each car gains 1.5 m per 0.5 s on the ground; the log holds 4 s, so 7 of the 12 future steps
    np.testing.assert_allclose(labels.agent_future[:, :7, 0], np.tile(np.arange(1, 8) * 1.5, (4, 1)))
    assert labels.agent_future_mask[:, :7].all() and not labels.agent_future_mask[:, 7:].any()
    assert len(labels.map_points) and set(labels.map_classes) <= {1, 2}
    assert np.abs(labels.map_points[..., 0]).max() <= 30.0 and np.abs(labels.map_points[..., 1]).max() <= 15.0
    assert labels.command == 2 and labels.ego_future.shape == (6, 2)


def test_kmeans_anchors_come_from_episodes():
    cfg = small()
    tables = kmeans_anchors([_episode()], cfg, stride=2)
    tables.check(cfg)
    assert tables.source.startswith("kmeans over 20 ticks of 1 episodes")
    assert np.abs(tables.det[:40, 1] + 1.75).max() <= 1.75 + 1e-9  # the labelled cars sit on the two lanes
    np.testing.assert_allclose(tables.plan[2, 0], np.column_stack([np.arange(1, 7) * 2.5, np.zeros(6)]))
    assert SparcAdModel(cfg, tables).anchor_tables().source == tables.source


def test_anchor_script_writes_tables_a_model_can_use(tmp_path):
    _episode().save(tmp_path / "episodes" / "e0.npz")
    out = tmp_path / "anchors.safetensors"
    main([str(tmp_path), "--config", "small", "--out", str(out)])
    tables = load_anchors(out)
    tables.check(small())
    assert tables.source.startswith("kmeans over 8 ticks")
    SparcAdModel(small(), tables)
