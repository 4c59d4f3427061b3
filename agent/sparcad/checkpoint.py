"""SpaRC-AD checkpoints: safetensors files whose header carries everything needed to rebuild the model.

Header metadata (all strings, JSON where structured): `format` ("sparc-sim/sparcad"), `format_version`,
`config` (the full ModelConfig), `provenance` (data, command, seed, steps, wall time, creation time),
`anchors` (which tensors hold the anchor tables and where the tables came from) and `sha256` of the tensor
data. Loading never unpickles: the header is parsed and checked here first, then safetensors decodes the
tensors from the bytes already read. Every problem raises `CheckpointError`, one line naming the file,
the field and what is wrong: a missing file, a truncated file, a header that is not a checkpoint's, a
config that does not validate or does not match what was asked, a missing, extra or wrongly shaped tensor,
or tensor bytes that do not match the checksum.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import struct
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load as load_bytes
from safetensors.torch import save as save_bytes

from agent.sparcad.config import ConfigError, ModelConfig
from agent.sparcad.model import DET_ANCHORS, MAP_ANCHORS, MOTION_ANCHORS, PLAN_ANCHORS, SparcAdModel
from eval.results import atomic_write_bytes

FORMAT = "sparc-sim/sparcad"
FORMAT_VERSION = 1
DTYPES = {torch.float32: "F32", torch.float16: "F16", torch.bfloat16: "BF16", torch.int64: "I64"}
# float32 weights may be stored as float16 (`save_checkpoint(half=True)`).
STORED_AS = {"F32": ("F32", "F16")}
ITEM_SIZE = {"F32": 4, "F16": 2, "BF16": 2, "I64": 8, "F64": 8, "I32": 4, "U8": 1, "BOOL": 1}


class CheckpointError(ValueError):
    """A checkpoint that cannot be used. `path` and `field` say where; the message is one line."""

    def __init__(self, path: str | Path, field: str, problem: str) -> None:
        self.path, self.field = str(path), field
        super().__init__(f"checkpoint {path}: {field}: {problem}")


@dataclass(frozen=True)
class Provenance:
    """How a checkpoint was made: training data, command line, seed, optimiser steps, wall time (s)."""

    data: str
    command: str
    seed: int
    steps: int
    wall_time_s: float
    created: str = ""


PROVENANCE_TYPES = {
    "data": (str,),
    "command": (str,),
    "seed": (int,),
    "steps": (int,),
    "wall_time_s": (float, int),
    "created": (str,),
}


@dataclass(frozen=True)
class CheckpointInfo:
    path: Path
    config: ModelConfig
    provenance: Provenance
    anchor_source: str
    format_version: int


def _data_offset(blob: bytes) -> int:
    return 8 + struct.unpack("<Q", blob[:8])[0]


def save_checkpoint(
    model: SparcAdModel, path: str | Path, provenance: Provenance, half: bool = False
) -> None:
    """Write the model's weights and header atomically (temporary file, then rename). `half` stores the
    float32 tensors as float16 (half the size; loading casts them back)."""
    path = Path(path)
    tensors = {name: t.detach().cpu().contiguous() for name, t in model.state_dict().items()}
    if half:
        tensors = {n: t.half() if t.dtype == torch.float32 else t for n, t in tensors.items()}
    if not provenance.created:
        provenance = dataclasses.replace(provenance, created=time.strftime("%Y-%m-%dT%H:%M:%S%z"))
    metadata = {
        "format": FORMAT,
        "format_version": str(FORMAT_VERSION),
        "config": json.dumps(model.cfg.to_dict()),
        "provenance": json.dumps(dataclasses.asdict(provenance)),
        "anchors": json.dumps(
            {
                "det": DET_ANCHORS,
                "map": MAP_ANCHORS,
                "motion": MOTION_ANCHORS,
                "plan": PLAN_ANCHORS,
                "source": model.anchor_source,
            }
        ),
    }
    draft = save_bytes(tensors, metadata=metadata)
    metadata["sha256"] = hashlib.sha256(draft[_data_offset(draft) :]).hexdigest()
    blob = save_bytes(tensors, metadata=metadata)
    atomic_write_bytes(path, blob)


def _read(path: Path) -> tuple[bytes, dict[str, Any]]:
    """The file's bytes and its parsed safetensors header, with sizes checked."""
    if path.is_dir():
        raise CheckpointError(path, "file", "is a directory; give the .safetensors file in it")
    if not path.is_file():
        raise CheckpointError(path, "file", "not found")
    try:
        blob = path.read_bytes()
    except OSError as exc:
        raise CheckpointError(path, "file", f"cannot be read ({exc.strerror})") from None
    if len(blob) < 8:
        raise CheckpointError(
            path, "file", f"truncated: {len(blob)} bytes, not even the 8-byte header length"
        )
    if blob[8:9] != b"{":  # a safetensors header is a JSON object: a pickle or other format fails here
        raise CheckpointError(
            path, "header", "not a safetensors file (no JSON header after the 8-byte length)"
        )
    header_len = struct.unpack("<Q", blob[:8])[0]
    if 8 + header_len > len(blob):
        raise CheckpointError(
            path, "header", f"truncated: it declares {header_len} bytes but the file holds {len(blob) - 8}"
        )
    try:
        header = json.loads(blob[8 : 8 + header_len])
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(path, "header", f"not valid JSON, not a safetensors file ({exc})") from exc
    if not isinstance(header, dict):
        raise CheckpointError(path, "header", "not a JSON object, not a safetensors file")
    data_len = len(blob) - 8 - header_len
    spans = []
    for name, entry in header.items():
        if name == "__metadata__":
            continue
        try:
            start, end = entry["data_offsets"]
            if not all(type(x) is int for x in (start, end)) or not 0 <= start <= end:
                raise ValueError("data_offsets must be two integers 0 <= start <= end")
            count = 1
            for s in entry["shape"]:
                count *= int(s)
            expected = count * ITEM_SIZE[entry["dtype"]]
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(path, f"tensor '{name}'", f"malformed header entry {entry!r}") from exc
        spans.append((start, end, name))
        if end > data_len:
            raise CheckpointError(
                path, f"tensor '{name}'", f"file truncated: its data ends at byte {end} of {data_len} stored"
            )
        if end - start != expected:
            raise CheckpointError(
                path, f"tensor '{name}'", f"spans {end - start} bytes, its shape needs {expected}"
            )
    # safetensors stores the tensors back to back: a gap or an overlap means the header was altered.
    reached = 0
    for start, end, name in sorted(spans):
        if start != reached:
            raise CheckpointError(
                path, f"tensor '{name}'", f"data starts at byte {start}, the tensors before end at {reached}"
            )
        reached = end
    if reached != data_len:
        raise CheckpointError(path, "header", f"the tensors end at byte {reached} of {data_len} stored")
    return blob, header


def _metadata(path: Path, header: dict[str, Any], key: str) -> str:
    meta = header.get("__metadata__") or {}
    if key not in meta:
        raise CheckpointError(path, key, "missing from the header")
    return meta[key]


def _json(path: Path, header: dict[str, Any], key: str) -> Any:
    try:
        return json.loads(_metadata(path, header, key))
    except json.JSONDecodeError as exc:
        raise CheckpointError(path, key, f"not valid JSON ({exc})") from exc


def tensor_mismatch(
    stored: Mapping[str, Sequence[int]], expected: Mapping[str, Sequence[int]]
) -> tuple[str, str] | None:
    """The first tensor, by shape, that does not fit a model: (name, 'missing' | 'shape') in the
    model's order, then (name, 'extra') for the first stored tensor the model lacks; None if all fit."""
    for name, shape in expected.items():
        if name not in stored:
            return name, "missing"
        if list(stored[name]) != list(shape):
            return name, "shape"
    extra = sorted(set(stored) - set(expected))
    return (extra[0], "extra") if extra else None


def read_info(path: str | Path, radar: bool | None = None) -> tuple[bytes, dict[str, Any], CheckpointInfo]:
    """Parse and check the header; `radar` (when given) must match the checkpoint's config."""
    path = Path(path)
    blob, header = _read(path)
    fmt = _metadata(path, header, "format")
    if fmt != FORMAT:
        raise CheckpointError(path, "format", f"is {fmt!r}, expected {FORMAT!r}")
    version = _metadata(path, header, "format_version")
    if version != str(FORMAT_VERSION):
        raise CheckpointError(
            path, "format_version", f"is {version}, this code reads version {FORMAT_VERSION}"
        )
    config_data = _json(path, header, "config")
    if not isinstance(config_data, dict):
        raise CheckpointError(path, "config", "is not a JSON object")
    try:
        cfg = ModelConfig.from_dict(config_data)
    except ConfigError as exc:
        raise CheckpointError(path, "config", str(exc)) from exc
    if radar is not None and cfg.radar != radar:
        raise CheckpointError(
            path,
            "config.radar",
            f"the checkpoint's model has radar={cfg.radar}, the agent was asked for radar={radar}",
        )
    prov_data = _json(path, header, "provenance")
    try:
        provenance = Provenance(**prov_data)
    except TypeError as exc:
        raise CheckpointError(path, "provenance", f"does not hold the provenance fields ({exc})") from exc
    for field, kinds in PROVENANCE_TYPES.items():
        value = getattr(provenance, field)
        if type(value) not in kinds:
            allowed = " or ".join(kind.__name__ for kind in kinds)
            raise CheckpointError(path, f"provenance.{field}", f"is {value!r}, allowed: {allowed}")
    anchors = _json(path, header, "anchors")
    if not isinstance(anchors, dict) or "source" not in anchors:
        raise CheckpointError(path, "anchors", "does not name the anchor tables and their source")
    return blob, header, CheckpointInfo(path, cfg, provenance, str(anchors["source"]), FORMAT_VERSION)


def load_checkpoint(
    path: str | Path, radar: bool | None = None, device: str | torch.device = "cpu"
) -> tuple[SparcAdModel, CheckpointInfo]:
    """Rebuild the model from a checkpoint, in eval mode on `device`."""
    blob, header, info = read_info(path, radar)
    path = info.path
    model = SparcAdModel(info.config)
    expected = model.state_dict()
    stored = {name: entry for name, entry in header.items() if name != "__metadata__"}
    config_name = info.config.name
    mismatch = tensor_mismatch(
        {k: e["shape"] for k, e in stored.items()}, {k: t.shape for k, t in expected.items()}
    )
    if mismatch is not None:
        tensor, kind = mismatch
        if kind == "missing":
            problem = f"missing; the '{config_name}' model needs it"
        elif kind == "extra":
            problem = f"is not part of the '{config_name}' model"
        else:
            shape, wanted = list(stored[tensor]["shape"]), list(expected[tensor].shape)
            problem = f"has shape {shape}, the '{config_name}' config expects {wanted}"
        raise CheckpointError(path, f"tensor '{tensor}'", problem)
    for tensor, value in expected.items():
        allowed = STORED_AS.get(DTYPES.get(value.dtype), (DTYPES.get(value.dtype),))
        if stored[tensor]["dtype"] not in allowed:
            raise CheckpointError(
                path,
                f"tensor '{tensor}'",
                f"has dtype {stored[tensor]['dtype']}, expected {' or '.join(allowed)}",
            )
    digest = hashlib.sha256(blob[_data_offset(blob) :]).hexdigest()
    if digest != _metadata(path, header, "sha256"):
        raise CheckpointError(
            path, "sha256", "the tensor data does not match the header's checksum (corrupted)"
        )
    model.load_state_dict(load_bytes(blob))
    model.anchor_source = info.anchor_source
    return model.to(device).eval(), info
