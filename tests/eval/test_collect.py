"""Expert data collection: logs rebuild the world exactly, runs are deterministic and resumable."""

import numpy as np
import pytest

from agent.data import EpisodeLog
from eval.cli import main
from eval.collect import CollectError, collect, collect_episode
from scenarios.library import build
from scenarios.randomize import TRAIN_SEED_BASE, random_variant


def test_training_variants_are_disjoint_from_evaluation_seeds_and_cover_types():
    specs = [random_variant(k) for k in range(24)]
    assert all(s.seed >= TRAIN_SEED_BASE for s in specs)
    assert len({s.type for s in specs}) == 12
    assert len({s.weather.kind for s in specs}) == 5


def test_episode_log_round_trip_rebuilds_the_world(tmp_path):
    spec = random_variant(10).model_copy(
        update={"road": random_variant(10).road.model_copy(update={"length": 100.0})}
    )
    path = tmp_path / "e.npz"
    outcome = collect_episode(spec, path)
    log = EpisodeLog.load(path)
    assert len(log) == -(-outcome["ticks"] // 2)  # one row per agent tick (every second tick)
    scene = build(spec)
    assert len(log.map.lanes) == len(scene.map.lanes)
    for a, b in zip(log.map.polylines, scene.map.polylines, strict=True):
        assert a.kind == b.kind and np.array_equal(a.points, b.points)
    world = log.world(len(log) // 2)
    assert world.ego.x == log.ego[len(log) // 2, 0]
    assert len(world.actors) == int(log.actor_valid[len(log) // 2].sum())
    assert log.plan.shape == (len(log), 6, 2) and np.isfinite(log.plan).all()
    assert log.perturbed.any(), "perturbations happen during an episode"
    # The label is the expert's plan: forward progress in its ego frame.
    assert (log.plan[:, -1, 0] >= -0.5).all()


def test_collection_is_deterministic_and_resumes(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    collect(a, 2)
    collect(b, 1)
    manifest = collect(b, 2)
    assert [e["id"] for e in manifest["episodes"]] == [random_variant(k).route_id for k in range(2)]
    for k in range(2):
        la = EpisodeLog.load(a / "episodes" / f"{random_variant(k).route_id}.npz")
        lb = EpisodeLog.load(b / "episodes" / f"{random_variant(k).route_id}.npz")
        assert np.array_equal(la.ego, lb.ego) and np.array_equal(la.plan, lb.plan)
        # The manifest counts agent ticks (log rows at 10 Hz), not the 20 Hz simulation ticks.
        assert manifest["episodes"][k]["ticks"] == len(lb)
        assert manifest["episodes"][k]["simulation_ticks"] == lb.info["outcome"]["ticks"]


def test_resuming_into_another_collection_s_folder_is_refused(tmp_path, capsys):
    collect(tmp_path, 1)
    path = tmp_path / "episodes" / f"{random_variant(0).route_id}.npz"
    with pytest.raises(CollectError, match=r"spec field '\w+' is .*this collection \(--seed 5\)"):
        collect(tmp_path, 1, seed=5)
    with pytest.raises(CollectError, match="collected with perturbation on"):
        collect(tmp_path, 1, perturb=False)
    code = main(["collect", "--episodes", "1", "--no-perturb", "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and str(path) in err
    assert collect(tmp_path, 1)["episodes"][0]["id"] == random_variant(0).route_id  # the same one resumes


def test_corrupt_episode_is_named(tmp_path):
    path = tmp_path / "bad.npz"
    path.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="bad.npz"):
        EpisodeLog.load(path)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--episodes", "0"], "--episodes must be at least 1"),
        (["--seed", "-3"], "--seed is -3: must be at least 0"),
    ],
)
def test_bad_collect_arguments_are_one_line_errors_and_write_nothing(tmp_path, capsys, args, message):
    out = tmp_path / "data"
    assert main(["collect", "--suite", "train", "--episodes", "1", "--out", str(out), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err
    assert not out.exists()
