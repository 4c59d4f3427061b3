"""Training end to end on a tiny collected dataset: the stages, validation metrics, agent checkpoint,
exact resume, and the errors for bad settings."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from safetensors import safe_open
from safetensors.torch import save_file
from sparcad_helpers import tiny_config

from agent.data import EpisodeLog
from agent.sparcad import config as config_module
from agent.sparcad.anchors import default_anchors, load_anchors, save_anchors
from agent.sparcad.checkpoint import load_checkpoint
from agent.sparcad.dataset import (
    PLAN_TICKS,
    DataError,
    SequenceSampler,
    braking_ticks,
    episode_files,
    future_boxes,
    relative_pose,
    standing_ticks,
    validation_rank,
)
from agent.sparcad.model import SparcAdModel
from agent.sparcad.train import TrainConfig, TrainError, ego_status_shown, train
from eval.cli import main
from eval.collect import collect


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("data")
    collect(out, 2)
    return out


@pytest.fixture
def tiny_registered(monkeypatch):
    monkeypatch.setitem(config_module.CONFIGS, "tiny", tiny_config)


def _settings(data, **overrides) -> TrainConfig:
    ranks = sorted(validation_rank(f.stem) for f in episode_files(data))
    values = dict(
        data=str(data),
        config="tiny",
        sequence_length=2,
        stage1_steps=2,
        stage2_steps=2,
        epoch_steps=0,
        validation_sequences=1,
        validation_fraction=(ranks[0] + ranks[1]) / 2,  # one episode held out, one trained on
        anchor_stride=20,
    )
    values.update(overrides)
    return TrainConfig(**values)


def _rows(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_collect_and_train_end_to_end(tiny_data, tiny_registered, tmp_path):
    run = tmp_path / "run"
    checkpoint = train(_settings(tiny_data, epoch_steps=2), run, command="test")
    model, info = load_checkpoint(checkpoint)
    assert info.config == tiny_config(True) and info.provenance.steps == 4
    assert info.provenance.data == str(tiny_data) and info.provenance.command == "test"
    assert info.anchor_source.startswith("kmeans over")
    with safe_open(str(checkpoint), framework="pt") as f:
        assert {f.get_slice(k).get_dtype() for k in f.keys()} <= {"F16", "I64"}

    losses = _rows(run / "losses.jsonl")
    assert [r["step"] for r in losses] == [1, 2, 3, 4]
    assert [r["stage"] for r in losses] == [1, 1, 2, 2]
    # Stage 1 is perception only; stage 2 adds motion and planning.
    assert "plan_reg" not in losses[1] and {"depth", "det_cls", "map_cls"} <= set(losses[1])
    assert "plan_reg" in losses[2] and "motion_reg" in losses[2]
    assert all(math.isfinite(r["total"]) for r in losses)

    metrics = _rows(run / "metrics.jsonl")
    assert [r["step"] for r in metrics] == [2, 4]
    final = metrics[-1]
    for key in ("det_mAP", "map_mAP", "plan_L2_1s", "plan_L2_3s", "plan_collision_2s", "plan_TPC_3s"):
        assert key in final
    assert 0.0 <= final["map_mAP"] <= 1.0 and final["plan_L2_3s"] >= final["plan_L2_1s"] >= 0.0
    assert "plan_L2_1s" not in metrics[0], "no planning metrics before the planner trains"
    assert final["frames"] == 6


def _state(run):
    with safe_open(str(run / "state.safetensors"), framework="pt") as f:
        return {k: f.get_tensor(k) for k in f.keys()}, f.metadata()


def test_resume_reproduces_the_uninterrupted_run(tiny_data, tiny_registered, tmp_path):
    cfg = _settings(tiny_data, stage1_steps=4, stage2_steps=4, stage3_steps=4)
    straight, interrupted = tmp_path / "straight", tmp_path / "interrupted"
    train(cfg, straight)
    train(cfg, interrupted, stop_at_step=2)
    assert _state(interrupted)[1]["step"] == "2"
    # Across each stage boundary (a fresh optimiser; from stage 3 on, over the motion head alone), and
    # from a state saved exactly at one, which holds the ending stage's optimiser.
    train(cfg, interrupted, resume=True, stop_at_step=6)
    train(cfg, interrupted, resume=True, stop_at_step=8)
    train(cfg, interrupted, resume=True, stop_at_step=10)
    with (interrupted / "losses.jsonl").open("a") as f:
        f.write('{"step": 11, "total')  # a row cut short by the kill
    train(cfg, interrupted, resume=True)
    a, meta_a = _state(straight)
    b, meta_b = _state(interrupted)
    assert set(a) == set(b) and meta_a["optim_steps"] == meta_b["optim_steps"]
    for name in a:
        assert torch.equal(a[name], b[name]), name
    strip = [{k: v for k, v in r.items() if k != "elapsed_s"} for r in _rows(straight / "losses.jsonl")]
    assert strip == [
        {k: v for k, v in r.items() if k != "elapsed_s"} for r in _rows(interrupted / "losses.jsonl")
    ]


def test_stage_three_trains_the_motion_head_alone(tiny_data, tiny_registered, tmp_path):
    cfg = _settings(tiny_data, stage3_steps=4, epoch_steps=2)  # a validation inside stage 3 too
    before, after = tmp_path / "before", tmp_path / "after"
    train(cfg, before, stop_at_step=4)  # the state at the end of stage 2
    train(cfg, after)
    a, b = _state(before)[0], _state(after)[0]
    weights = [k for k in a if k.startswith("model.")]
    planner = [k for k in weights if k.startswith("model.motion_head.")]
    assert planner and len(planner) < len(weights)
    for name in weights:
        if name in planner:
            continue
        # BatchNorm's running statistics included: the frozen parts run in inference mode.
        assert torch.equal(a[name], b[name]), name
    assert any(not torch.equal(a[k], b[k]) for k in planner)
    losses = _rows(after / "losses.jsonl")
    assert [r["stage"] for r in losses] == [1, 1, 2, 2, 3, 3, 3, 3]
    assert all("depth" not in r and "plan_reg" in r for r in losses[4:])
    assert [r["lr"] for r in losses[4:]] == [cfg.learning_rate(s) for s in range(4, 8)]
    assert losses[4]["lr"] == pytest.approx(cfg.lr / cfg.warmup_steps)  # a fresh warm-up
    metrics = _rows(after / "metrics.jsonl")
    assert [r["step"] for r in metrics] == [2, 4, 6, 8]
    assert metrics[3]["plan_L2_3s"] != metrics[1]["plan_L2_3s"]


def test_ego_status_dropout_hides_the_drawn_sequences_and_resumes_exactly(
    tiny_data, tiny_registered, tmp_path, monkeypatch
):
    cfg = _settings(tiny_data, stage1_steps=2, stage2_steps=4, ego_status_dropout=0.5)
    masks: list = []
    forward = SparcAdModel.forward

    def recording_forward(self, inputs, *args, ego_status_known=None, **kwargs):
        if self.training:
            masks.append(None if ego_status_known is None else ego_status_known.tolist())
        return forward(self, inputs, *args, ego_status_known=ego_status_known, **kwargs)

    monkeypatch.setattr(SparcAdModel, "forward", recording_forward)
    # Sequence k of a batch of 2 holds streams 2k and 2k + 1, the numbers its status draws are made for.
    expected = [[ego_status_shown(cfg.seed, n, 0.5) for n in (2 * k, 2 * k + 1)] for k in (0, 0, 1, 1, 2, 2)]
    assert any(map(any, expected[2:])) and not all(map(all, expected[2:]))
    straight, interrupted, recipe = tmp_path / "straight", tmp_path / "interrupted", tmp_path / "recipe"
    train(cfg, straight)
    assert masks == expected
    masks.clear()
    train(cfg, interrupted, stop_at_step=4)
    train(cfg, interrupted, resume=True)
    assert masks == expected
    train(dataclasses.replace(cfg, ego_status_dropout=0.0), recipe)
    a, b = _state(straight)[0], _state(interrupted)[0]
    assert all(torch.equal(a[name], b[name]) for name in a)
    dropped, kept = _rows(straight / "losses.jsonl"), _rows(recipe / "losses.jsonl")
    # The perception stage has no planner to hide anything from; the planning losses see the difference.
    assert [r["total"] for r in dropped[:2]] == [r["total"] for r in kept[:2]]
    assert [r["plan_cls"] for r in dropped[2:]] != [r["plan_cls"] for r in kept[2:]]


def test_ego_status_is_hidden_from_the_share_asked_for():
    draws = 20000
    for p in (0.25, 0.5):
        hidden = sum(not ego_status_shown(3, n, p) for n in range(draws))
        assert abs(hidden / draws - p) < 4 * np.sqrt(p * (1 - p) / draws)
    assert all(ego_status_shown(3, n, 0.0) for n in range(1000))
    # Pinned, so a change to the draw that would hide other sequences from a resumed run is seen.
    assert [ego_status_shown(0, n, 0.5) for n in range(8)] == [
        False,
        True,
        True,
        False,
        True,
        False,
        True,
        False,
    ]


def test_runs_refuse_to_overwrite_or_resume_with_other_settings(tiny_data, tiny_registered, tmp_path):
    run = tmp_path / "run"
    train(_settings(tiny_data), run, stop_at_step=2)
    with pytest.raises(TrainError, match="holds a run already"):
        train(_settings(tiny_data), run)
    with pytest.raises(TrainError, match="train setting 'lr' was 0.0003, now 0.001"):
        train(_settings(tiny_data, lr=1e-3), run, resume=True)
    with pytest.raises(TrainError, match="nothing to resume"):
        train(_settings(tiny_data), tmp_path / "empty", resume=True)


def test_a_damaged_state_or_leftover_anchors_give_one_line_errors(tiny_data, tiny_registered, tmp_path):
    run = tmp_path / "run"
    train(_settings(tiny_data), run, stop_at_step=2)
    state = run / "state.safetensors"
    with safe_open(str(state), framework="pt") as f:
        meta, tensors = f.metadata(), {k: f.get_tensor(k) for k in f.keys() if k != "rng.torch"}
    damaged = tmp_path / "damaged"
    damaged.mkdir()
    (damaged / "anchors.safetensors").write_bytes((run / "anchors.safetensors").read_bytes())
    save_file(tensors, str(damaged / "state.safetensors"), metadata=meta)
    with pytest.raises(TrainError, match="tensor 'rng.torch' missing"):
        train(_settings(tiny_data), damaged, resume=True)
    name = next(k for k in tensors if k.startswith("model."))
    without = {k: v for k, v in tensors.items() if k != name}
    save_file(without, str(damaged / "state.safetensors"), metadata=meta)
    with pytest.raises(TrainError, match=f"tensor '{name}' missing; this run's model needs it"):
        train(_settings(tiny_data), damaged, resume=True)
    moment = next(k for k in tensors if k.startswith("optim.") and k.endswith(".exp_avg"))
    reshaped = {**tensors, moment: tensors[moment].flatten()[:1]}
    save_file(reshaped, str(damaged / "state.safetensors"), metadata=meta)
    with pytest.raises(TrainError, match=f"tensor '{moment}' has shape \\[1\\]"):
        train(_settings(tiny_data), damaged, resume=True)
    save_file(tensors, str(damaged / "state.safetensors"), metadata={**meta, "step": "two"})
    with pytest.raises(TrainError, match="metadata step, elapsed_s or optim_steps is not a number"):
        train(_settings(tiny_data), damaged, resume=True)
    # Tables of another config left in the folder: a resumed run refuses them, naming the file ...
    save_anchors(default_anchors(config_module.small()), run / "anchors.safetensors")
    with pytest.raises(TrainError, match=r"anchors.safetensors: anchor table 'det' has shape \(200, 11\)"):
        train(_settings(tiny_data), run, resume=True)
    # ... and a fresh run computes its own in their place.
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    save_anchors(default_anchors(config_module.small()), fresh / "anchors.safetensors")
    train(_settings(tiny_data), fresh, stop_at_step=2)
    load_anchors(fresh / "anchors.safetensors").check(tiny_config(True))
    (fresh / "anchors.safetensors").write_bytes(b"not tables")
    with pytest.raises(TrainError, match="anchor tables .*anchors.safetensors: not a readable safetensors"):
        train(_settings(tiny_data), fresh, resume=True)


def test_bad_settings_are_one_line_errors(tmp_path, capsys):
    with pytest.raises(TrainError, match="--stage1-steps is 3: must be a non-negative multiple of"):
        TrainConfig(data="x", stage1_steps=3, sequence_length=2)
    with pytest.raises(TrainError, match="--stage3-steps is 6: must be a non-negative multiple of"):
        TrainConfig(data="x", stage3_steps=6, sequence_length=4)
    with pytest.raises(TrainError, match="--validation-fraction"):
        TrainConfig(data="x", validation_fraction=1.0)
    with pytest.raises(TrainError, match="--lr is -0.001: allowed finite lr > 0"):
        TrainConfig(data="x", lr=-1e-3)
    with pytest.raises(TrainError, match="--lr is nan: allowed finite lr > 0"):
        TrainConfig(data="x", lr=float("nan"))
    with pytest.raises(TrainError, match="--seed is -1: must be at least 0"):
        TrainConfig(data="x", seed=-1)
    with pytest.raises(TrainError, match="--braking-weight is 0.5: allowed finite w >= 1"):
        TrainConfig(data="x", braking_weight=0.5)
    with pytest.raises(TrainError, match="--ego-status-dropout is 1.0: allowed 0 <= p < 1"):
        TrainConfig(data="x", ego_status_dropout=1.0)
    with pytest.raises(TrainError, match="cannot go with --no-ego-status"):
        TrainConfig(data="x", ego_status=False, ego_status_dropout=0.5)
    (tmp_path / "empty").mkdir()
    code = main(["train", "--data", str(tmp_path / "empty"), "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "no episode logs" in err and "empty" in err
    code = main(["train", "--config", "huge", "--data", str(tmp_path), "--out", str(tmp_path / "run")])
    assert code == 2 and "unknown model config 'huge'" in capsys.readouterr().err
    code = main(["train", "--braking-weight", "0.5", "--data", str(tmp_path), "--out", str(tmp_path / "run")])
    assert code == 2 and "--braking-weight is 0.5: allowed finite w >= 1" in capsys.readouterr().err
    code = main(
        ["train", "--ego-status-dropout", "-0.1", "--data", str(tmp_path), "--out", str(tmp_path / "r")]
    )
    assert code == 2 and "--ego-status-dropout is -0.1: allowed 0 <= p < 1" in capsys.readouterr().err


def test_relative_pose_maps_world_points_between_ego_frames():
    prev, cur = np.array([0.0, 0.0, 0.0]), np.array([1.0, 0.0, np.pi / 2])
    # World (1, 1): (1, 1) in the previous frame; one metre straight ahead of the current ego.
    assert relative_pose(prev, cur) @ np.array([1.0, 1.0, 0.0, 1.0]) == pytest.approx([1.0, 0.0, 0.0, 1.0])


@settings(max_examples=50, deadline=None)
@given(
    st.lists(st.floats(-50, 50), min_size=3, max_size=3),
    st.lists(st.floats(-50, 50), min_size=3, max_size=3),
)
def test_relative_poses_compose_to_identity(a, b):
    a, b = np.array(a), np.array(b)
    assert relative_pose(a, b) @ relative_pose(b, a) == pytest.approx(np.eye(4), abs=1e-9)


@settings(max_examples=50, deadline=None)
@given(
    st.lists(st.lists(st.booleans(), max_size=60), min_size=1, max_size=6),
    st.integers(1, 8),
    st.sampled_from([0.0, 0.1, 1.0]),
    st.integers(0, 10**6),
)
def test_sequences_fit_their_episode_and_depend_only_on_seed_and_number(standing, span, weight, number):
    standing = [np.array(s, dtype=bool) for s in standing]
    starts = [(e, t) for e, s in enumerate(standing) for t in range(len(s)) if t + span < len(s)]
    if not starts or (weight == 0.0 and all(standing[e][t] for e, t in starts)):
        with pytest.raises(DataError):
            SequenceSampler(standing, span, weight)
        return
    sampler = SequenceSampler(standing, span, weight)
    ref = sampler.ref(3, number)
    assert ref == SequenceSampler(standing, span, weight).ref(3, number)
    assert (ref.episode, ref.start) in starts
    if weight == 0.0:
        assert not standing[ref.episode][ref.start]


def test_standing_starts_are_drawn_in_proportion_to_their_weight():
    # 30 standing and 70 moving start ticks at weight 0.2: P(standing) = 6 / (6 + 70).
    standing = [np.r_[np.ones(30, bool), np.zeros(70, bool), np.zeros(4, bool)]]
    sampler = SequenceSampler(standing, 4, 0.2)
    draws = 20000
    hits = sum(standing[0][sampler.ref(0, k).start] for k in range(draws))
    p = 6 / 76
    assert abs(hits / draws - p) < 4 * np.sqrt(p * (1 - p) / draws)


def test_braking_starts_are_drawn_in_proportion_to_their_weight():
    # 20 standing ticks at weight 0.5, 10 braking at 4 and 70 others: P(braking) = 40 / (10 + 40 + 70).
    standing = [np.r_[np.ones(20, bool), np.zeros(80, bool), np.zeros(4, bool)]]
    braking = [np.r_[np.zeros(20, bool), np.ones(10, bool), np.zeros(74, bool)]]
    sampler = SequenceSampler(standing, 4, 0.5, braking, 4.0)
    draws = 20000
    hits = sum(braking[0][sampler.ref(0, k).start] for k in range(draws))
    p = 40 / 120
    assert abs(hits / draws - p) < 4 * np.sqrt(p * (1 - p) / draws)
    for bad in (0.5, float("nan"), float("inf")):
        with pytest.raises(DataError, match="braking weight"):
            SequenceSampler(standing, 4, 0.5, braking, bad)
    with pytest.raises(DataError, match="differ in episode count or length"):
        SequenceSampler(standing, 4, 0.5, [braking[0][:-1]], 4.0)
    # Weight 1 is the sampler without braking marks, draw for draw (the shipped recipe).
    plain, marked = SequenceSampler(standing, 4, 0.5), SequenceSampler(standing, 4, 0.5, braking, 1.0)
    assert np.array_equal(plain.cumulative, marked.cumulative)


def test_braking_ticks_against_constant_deceleration_plans():
    # Over the plan's 3 s at 10 m/s: a constant speed reaches 30 m, 1 m/s^2 reaches 30 - 4.5 = 25.5 m.
    def straight(reach):
        return np.stack([np.linspace(reach / 6, reach, 6), np.zeros(6)], axis=-1)

    # At 2 m/s the bound is 6 - 4.5 = 1.5 m; below 1.5 m/s it is negative and nothing brakes.
    speed = np.array([10.0, 10.0, 10.0, 10.0, 0.5, 2.0, 2.0, 1.4])
    reaches = [30.0, 25.6, 25.4, 0.0, 0.0, 1.4, 1.6, 0.0]
    plans = np.stack([straight(r) for r in reaches])
    assert braking_ticks(speed, plans).tolist() == [False, False, True, True, False, True, False, False]
    # The reach is the distance to the plan's end, not its forward coordinate.
    bent = np.stack([straight(20.0)[:, 0], np.linspace(3.0, 18.0, 6)], axis=-1)
    assert braking_ticks(np.array([10.0]), bent[None]).tolist() == [False]


def test_standing_ticks_need_both_a_standstill_and_a_plan_that_stays():
    plan_stay = np.zeros((6, 2))
    plan_go = np.stack([np.linspace(0.5, 3.0, 6), np.zeros(6)], axis=-1)
    speed = np.array([0.0, 0.0, 5.0, 0.99])
    plans = np.stack([plan_stay, plan_go, plan_stay, plan_stay])
    assert standing_ticks(speed, plans).tolist() == [True, False, False, True]


def test_future_boxes_of_actors_that_leave_the_log_are_masked(tiny_data):
    log = EpisodeLog.load(episode_files(tiny_data)[0])
    t = len(log) // 3
    valid = log.actor_valid.copy()
    valid[t + 1 :] = False
    future = future_boxes(dataclasses.replace(log, actor_valid=valid), t, 6, 50.0)
    assert len(future.centres) > 0 and not future.mask.any()


def test_future_boxes_follow_the_logged_actors(tiny_data):
    log = EpisodeLog.load(episode_files(tiny_data)[0])
    t = len(log) // 3
    future = future_boxes(log, t, 6, 50.0)
    ego = log.ego[t]
    c, s = np.cos(ego[2]), np.sin(ego[2])
    rows = np.flatnonzero(log.actor_valid[t])
    near = [i for i in rows if np.hypot(*(log.actor_xyz[t, i, :2] - ego[:2])) <= 50.0]
    assert len(near) == len(future.centres) > 0
    for n, i in enumerate(near):
        actor = log.actor_id[t, i]
        for k in range(6):
            later = t + (k + 1) * PLAN_TICKS
            match = [j for j in np.flatnonzero(log.actor_valid[later]) if log.actor_id[later, j] == actor]
            assert future.mask[n, k] == bool(match)
            if match:
                dx, dy = log.actor_xyz[later, match[0], :2] - ego[:2]
                assert future.centres[n, k] == pytest.approx([c * dx + s * dy, -s * dx + c * dy])
