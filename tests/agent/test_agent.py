"""The SparcAdAgent behind the Agent protocol: registration, rig, temporal state and driving a route."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from sparcad_helpers import synthetic_observation, tiny_config

from agent.base import Agent, RouteInfo
from agent.sparcad import SparcAdAgent, make_agent
from agent.sparcad.checkpoint import CheckpointError, Provenance, save_checkpoint
from agent.sparcad.model import SparcAdModel

ROUTE = RouteInfo(route_id="r", route_waypoints=np.zeros((2, 2)), seed=0)


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """Untrained tiny checkpoints, radar on and off, at the rig's quarter resolution (64 x 176)."""
    folder = tmp_path_factory.mktemp("ckpt")
    paths = {}
    for radar in (True, False):
        torch.manual_seed(0)
        paths[radar] = folder / f"tiny-{radar}.safetensors"
        save_checkpoint(SparcAdModel(tiny_config(radar)), paths[radar], Provenance("none", "test", 0, 0, 0.0))
    return paths


def test_registered_names(checkpoints):
    agent = make_agent("sparcad", str(checkpoints[True]))
    assert isinstance(agent, Agent) and agent.radar and not agent.privileged and agent.uses_sensors
    assert agent.image_size == (64, 176) and agent.radar_sweeps == 3
    camera = make_agent("camera-only", str(checkpoints[False]))
    assert not camera.radar and camera.radar_sweeps == 0
    with pytest.raises(CheckpointError, match="config.radar"):
        make_agent("camera-only", str(checkpoints[True]))
    with pytest.raises(ValueError, match="unknown SpaRC-AD agent"):
        make_agent("sparc", None)


def test_rig_matches_the_config(checkpoints):
    rig = SparcAdAgent(checkpoints[True]).rig()
    assert rig.image_size == (64, 176) and len(rig.cameras) == 6
    assert len(rig.radars) == 5 and rig.radar_model.sweeps == 3
    assert SparcAdAgent(checkpoints[False]).rig().radars == ()


def test_untrained_agent_is_the_small_config_seeded_apart_from_the_caller():
    torch.manual_seed(123)
    callers_next = torch.rand(1)
    torch.manual_seed(123)
    agent = SparcAdAgent(None, radar=False)
    assert torch.rand(1).equal(callers_next)  # the caller's random stream is left where it was
    assert agent.config.name == "small" and agent.image_size == (128, 352) and not agent.radar
    other = SparcAdAgent(None, radar=False)
    assert all(a.equal(b) for a, b in zip(agent.model.parameters(), other.model.parameters(), strict=True))
    torch.manual_seed(1)
    reseeded = SparcAdModel(agent.config)  # so the weights compared above are drawn, not constants
    assert not all(a.equal(b) for a, b in zip(agent.model.parameters(), reseeded.parameters(), strict=True))


def test_act_plans_and_keeps_temporal_state_per_route(checkpoints):
    agent = SparcAdAgent(checkpoints[True])
    cfg = agent.config
    agent.reset(ROUTE)
    plans = [agent.act(synthetic_observation(cfg, seed=i, timestamp=0.1 * i)) for i in range(4)]
    for plan in plans:
        assert plan.waypoints.shape == (6, 2) and np.isfinite(plan.waypoints).all()
        assert set(plan.detections) >= {"xyz", "lwh", "yaw", "velocity", "score", "kind"}
        assert plan.forecasts.shape[1:] == (cfg.forecast_modes, cfg.forecast_steps, 2)
        assert plan.map_polylines["points"].shape[1:] == (cfg.map_points, 2)
    assert len(agent.model.det_head.bank.queue.frames) == 3
    agent.reset(ROUTE)
    assert agent.model.det_head.bank.queue.frames == []
    again = agent.act(synthetic_observation(cfg, seed=0, timestamp=0.0))
    np.testing.assert_allclose(again.waypoints, plans[0].waypoints, atol=1e-6)


def test_a_time_gap_drops_the_history(checkpoints):
    agent = SparcAdAgent(checkpoints[True])
    cfg = agent.config
    agent.reset(ROUTE)
    agent.act(synthetic_observation(cfg, seed=0, timestamp=0.0))
    gap = agent.act(synthetic_observation(cfg, seed=1, timestamp=10.0))
    agent.reset(ROUTE)
    fresh = agent.act(synthetic_observation(cfg, seed=1, timestamp=10.0))
    np.testing.assert_allclose(gap.waypoints, fresh.waypoints, atol=1e-6)


@pytest.mark.parametrize("radar", [True, False])
def test_untrained_agent_drives_the_start_of_a_smoke_route(checkpoints, radar):
    from eval.cli import resolve_suite
    from eval.runner import ObservationBuilder
    from scenarios.library import build
    from sim.closed_loop import ClosedLoop

    spec = resolve_suite("smoke").routes[0]
    scene = build(spec)
    loop = ClosedLoop(scene, lambda world: False)
    world = loop.reset()
    agent = make_agent("sparcad" if radar else "camera-only", str(checkpoints[radar]))
    agent.reset(RouteInfo(spec.route_id, scene.route.waypoints, 0))
    observer = ObservationBuilder(agent, scene, np.random.SeedSequence(0))
    try:
        for _ in range(10):
            obs = observer.observe(world)
            assert obs.images.shape == (6, 64, 176, 3)
            assert (obs.radar_points is not None and len(obs.radar_points) > 0) == radar
            world = loop.advance(agent.act(obs))
    finally:
        loop.close()
    assert world.time == pytest.approx(1.0)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["sparcad", "camera-only"])
def test_shipped_small_agent_drives_the_smoke_suite(tmp_path, name):
    import json

    from eval.cli import main

    code = main(["drive", "--agent", name, "--suite", "smoke", "--out", str(tmp_path)])
    assert code == 0
    records = json.loads((tmp_path / "results.json").read_text())["_checkpoint"]["records"]
    assert len(records) == 2 and not [r for r in records if "crashed" in r["status"]]


@pytest.mark.slow
@pytest.mark.parametrize("radar", [True, False])
def test_untrained_small_agent_drives_a_smoke_route(tmp_path, radar):
    import functools

    from eval.cli import resolve_suite
    from eval.runner import RouteJob, run_route

    suite = resolve_suite("smoke")
    job = RouteJob(
        index=0,
        spec=suite.routes[0],
        suite_seed=suite.seed,
        repetition=0,
        run_dir=tmp_path,
        agent_factory=functools.partial(SparcAdAgent, None, radar=radar),
    )
    outcome = run_route(job)
    assert outcome.record is not None and "crashed" not in outcome.record["status"]
