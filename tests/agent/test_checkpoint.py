"""Checkpoints: exact round trip, and each kind of bad file gives its own one-line error."""

from __future__ import annotations

import json
import pickle
import struct
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file
from sparcad_helpers import synthetic_inputs, tiny_config

from agent.sparcad.checkpoint import CheckpointError, Provenance, load_checkpoint, read_info, save_checkpoint
from agent.sparcad.model import SparcAdModel

REPO = Path(__file__).resolve().parents[2]

PROVENANCE = Provenance(
    data="runs/collect-smoke", command="train --steps 3", seed=7, steps=3, wall_time_s=1.5
)


@pytest.fixture
def saved(tmp_path, cfg):
    torch.manual_seed(0)
    model = SparcAdModel(cfg).eval()
    path = tmp_path / "model.safetensors"
    save_checkpoint(model, path, PROVENANCE)
    return model, path


def _header(path):
    blob = path.read_bytes()
    n = struct.unpack("<Q", blob[:8])[0]
    return json.loads(blob[8 : 8 + n]), blob[8 + n :]


def _rewrite_metadata(path, out, **changes):
    header, data = _header(path)
    header["__metadata__"].update(changes)
    text = json.dumps(header).encode()
    out.write_bytes(struct.pack("<Q", len(text)) + text + data)
    return out


def _error(path, **kwargs) -> str:
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path, **kwargs)
    message = str(info.value)
    assert "\n" not in message and str(path) in message
    return message


def test_round_trip_is_exact(saved, cfg):
    model, path = saved
    loaded, info = load_checkpoint(path)
    assert info.config == cfg and info.provenance.seed == 7 and info.provenance.created
    assert info.anchor_source == "default"
    for name, tensor in model.state_dict().items():
        assert torch.equal(tensor, loaded.state_dict()[name]), name
    inputs = synthetic_inputs(cfg)
    with torch.no_grad():
        a, b = model(inputs), loaded(inputs)
    assert torch.equal(a.motion.plan_reg, b.motion.plan_reg)
    torch.testing.assert_close(loaded.anchor_tables().det, model.anchor_tables().det)


def test_header_carries_config_provenance_anchors_and_version(saved):
    _, path = saved
    meta = _header(path)[0]["__metadata__"]
    assert meta["format"] == "sparc-sim/sparcad" and meta["format_version"] == "1"
    assert json.loads(meta["config"])["name"] == "tiny"
    assert json.loads(meta["provenance"])["command"] == "train --steps 3"
    assert json.loads(meta["anchors"])["det"] == "det_head.bank.anchor"


def test_missing_file_or_a_directory(tmp_path):
    assert "file: not found" in _error(tmp_path / "nope.safetensors")
    assert "file: is a directory" in _error(tmp_path)


@pytest.mark.parametrize("keep", [0, 5, 100, -200])
def test_truncated_file(saved, tmp_path, keep):
    _, path = saved
    blob = path.read_bytes()
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(blob[: keep if keep >= 0 else len(blob) + keep])
    assert "truncated" in _error(cut)


def test_not_a_safetensors_file(tmp_path):
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(struct.pack("<Q", 10) + b"{not json}" + b"\0" * 20)
    assert "header: not valid JSON" in _error(junk)
    pickled = tmp_path / "pickled.safetensors"
    pickled.write_bytes(pickle.dumps({"weight": [1.0, 2.0]}))
    assert "header: not a safetensors file" in _error(pickled)


def test_wrong_shape(saved, tmp_path):
    _, path = saved
    tensors = load_file(path)
    tensors["det_head.bank.anchor"] = torch.zeros(5, 11)
    bad = tmp_path / "shape.safetensors"
    save_file(tensors, bad, metadata=_header(path)[0]["__metadata__"])
    message = _error(bad)
    assert "tensor 'det_head.bank.anchor'" in message and "[5, 11]" in message and "[24, 11]" in message


def test_missing_and_extra_tensors(saved, tmp_path):
    _, path = saved
    meta = _header(path)[0]["__metadata__"]
    tensors = load_file(path)
    del tensors["map_head.bank.anchor"]
    save_file(tensors, tmp_path / "missing.safetensors", metadata=meta)
    assert "tensor 'map_head.bank.anchor': missing" in _error(tmp_path / "missing.safetensors")
    tensors = load_file(path)
    tensors["extra.weight"] = torch.zeros(2)
    save_file(tensors, tmp_path / "extra.safetensors", metadata=meta)
    assert "tensor 'extra.weight': is not part of" in _error(tmp_path / "extra.safetensors")


def test_config_that_does_not_match(saved, tmp_path):
    _, path = saved
    assert "config.radar" in _error(path, radar=False)
    header = _header(path)[0]["__metadata__"]
    config = json.loads(header["config"])
    config["embed_dims"] = 48
    changed = _rewrite_metadata(path, tmp_path / "dims.safetensors", config=json.dumps(config))
    assert "the 'tiny' config expects" in _error(changed)
    config["embed_dims"] = "wide"
    wrong_type = _rewrite_metadata(path, tmp_path / "type.safetensors", config=json.dumps(config))
    assert "config: config field 'embed_dims'" in _error(wrong_type)
    del config["embed_dims"]
    missing = _rewrite_metadata(path, tmp_path / "gone.safetensors", config=json.dumps(config))
    assert "config field 'embed_dims' is missing" in _error(missing)


def test_camera_only_checkpoint_refuses_radar(tmp_path):
    model = SparcAdModel(tiny_config(False))
    path = tmp_path / "camera.safetensors"
    save_checkpoint(model, path, PROVENANCE)
    assert "radar=False" in _error(path, radar=True)
    assert read_info(path)[2].config.radar is False


def test_wrong_format_version_and_format(saved, tmp_path):
    _, path = saved
    assert "format_version: is 9" in _error(
        _rewrite_metadata(path, tmp_path / "v9.safetensors", format_version="9")
    )
    assert "format: is 'other'" in _error(_rewrite_metadata(path, tmp_path / "f.safetensors", format="other"))


def _rewrite_entry(path, out, name, **changes):
    header, data = _header(path)
    header[name] = {**header[name], **changes}
    text = json.dumps(header).encode()
    out.write_bytes(struct.pack("<Q", len(text)) + text + data)
    return out


def test_altered_data_offsets(saved, tmp_path):
    # The checksum covers the tensor bytes only, so an altered header must be caught on its own.
    _, path = saved
    header, data = _header(path)
    spans = sorted((entry["data_offsets"], name) for name, entry in header.items() if name != "__metadata__")
    (_, first_end), first = spans[0]
    (second_start, second_end), second = spans[1]
    shifted = _rewrite_entry(
        path, tmp_path / "overlap.safetensors", second, data_offsets=[second_start - 4, second_end - 4]
    )
    assert f"tensor '{second}': data starts at byte {second_start - 4}" in _error(shifted)
    assert f"the tensors before end at {first_end}" in _error(shifted)
    text = _rewrite_entry(path, tmp_path / "text.safetensors", first, data_offsets=["0", str(first_end)])
    assert f"tensor '{first}': malformed header entry" in _error(text)
    backwards = _rewrite_entry(path, tmp_path / "back.safetensors", first, data_offsets=[first_end, 0])
    assert f"tensor '{first}': malformed header entry" in _error(backwards)
    trailing = tmp_path / "trailing.safetensors"
    trailing.write_bytes(path.read_bytes() + bytes(8))
    assert f"header: the tensors end at byte {len(data)} of {len(data) + 8} stored" in _error(trailing)


def test_provenance_of_the_wrong_type(saved, tmp_path):
    _, path = saved
    provenance = json.loads(_header(path)[0]["__metadata__"]["provenance"])
    bad = _rewrite_metadata(
        path, tmp_path / "steps.safetensors", provenance=json.dumps({**provenance, "steps": "many"})
    )
    assert "provenance.steps: is 'many', allowed: int" in _error(bad)
    bad = _rewrite_metadata(
        path, tmp_path / "seed.safetensors", provenance=json.dumps({**provenance, "seed": True})
    )
    assert "provenance.seed: is True, allowed: int" in _error(bad)


def test_corrupted_tensor_data(saved, tmp_path):
    _, path = saved
    blob = bytearray(path.read_bytes())
    blob[-3] ^= 0xFF
    bad = tmp_path / "flipped.safetensors"
    bad.write_bytes(bytes(blob))
    assert "sha256" in _error(bad)


def test_loading_never_unpickles(saved, monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("unpickling")

    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(torch, "load", refuse)
    load_checkpoint(saved[1])


@pytest.mark.parametrize(("name", "radar"), [("sparcad_small", True), ("camera_only_small", False)])
def test_shipped_checkpoints_load_as_trained(name, radar):
    # Their headers predate later config fields; they must read as the models they were trained as.
    _, info = load_checkpoint(REPO / "checkpoints" / f"{name}.safetensors", radar=radar)
    assert not info.config.lead_head
