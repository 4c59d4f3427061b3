"""Fixtures of the SpaRC-AD tests (synthetic data lives in sparcad_helpers.py)."""

from __future__ import annotations

import pytest
import torch
from sparcad_helpers import tiny_config

from agent.sparcad.config import ModelConfig


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


@pytest.fixture
def cfg() -> ModelConfig:
    return tiny_config(True)
