"""Agents by name: built-ins, the SpaRC-AD checkpoints, and users' own `module:Class`."""

from __future__ import annotations

import hashlib
import importlib
import inspect
from pathlib import Path

from agent.base import Agent

BUILTIN = ("expert", "stop", "constant-velocity", "sparcad", "camera-only")


class AgentError(ValueError):
    """An agent that cannot be created: `option` ('agent' or 'checkpoint') is the setting at fault,
    `value` what it was given (None where `problem` names it) and `problem` what is wrong; the message,
    `--option value: problem`, is one line."""

    def __init__(self, option: str, value: str | None, problem: str) -> None:
        super().__init__(option, value, problem)
        self.option, self.value, self.problem = option, value, problem

    @property
    def detail(self) -> str:
        """What is wrong without the option: `value: problem`."""
        return self.problem if self.value is None else f"{self.value}: {self.problem}"

    def __str__(self) -> str:
        return f"--{self.option}: {self.problem}" if self.value is None else f"--{self.option} {self.detail}"


def checkpoint_sha256(name: str, checkpoint: str | None) -> str | None:
    """The sha256 of the checkpoint file agent `name` loads (for `sparcad` and `camera-only` without
    one, the shipped file), or None where it loads none: with the name, what decides how an agent drives."""
    if checkpoint is None and name in ("sparcad", "camera-only"):
        from agent.sparcad.agent import SHIPPED_CHECKPOINTS

        checkpoint = str(SHIPPED_CHECKPOINTS[name])
    if checkpoint is None:
        return None
    try:
        return hashlib.sha256(Path(checkpoint).read_bytes()).hexdigest()
    except OSError as exc:
        raise AgentError("checkpoint", checkpoint, f"cannot be read ({exc.strerror})") from None


def make_agent(name: str, checkpoint: str | None = None, threads: int | None = None) -> Agent:
    """The agent called `name`, or a class given as `module:Class` (constructed without arguments,
    or with `checkpoint=` when a checkpoint is given). `threads` sets torch's CPU threads in this process
    (the worker that will run the agent); None leaves torch's default (all cores)."""
    if threads is not None:
        import torch

        torch.set_num_threads(threads)
    if name == "expert":
        from agent.expert import ExpertAgent

        return ExpertAgent()
    if name == "stop":
        from agent.baselines import StopAgent

        return StopAgent()
    if name == "constant-velocity":
        from agent.baselines import ConstantVelocityAgent

        return ConstantVelocityAgent()
    if name in ("sparcad", "camera-only"):
        from agent.sparcad import make_agent as make_sparcad
        from agent.sparcad.checkpoint import CheckpointError

        try:
            return make_sparcad(name, checkpoint)
        except CheckpointError as exc:
            raise AgentError("checkpoint", None, str(exc)) from None
    if ":" in name:
        module_name, _, class_name = name.partition(":")
        if not module_name or not class_name:
            raise AgentError("agent", name, "give module:Class, both parts non-empty")
        try:
            module = importlib.import_module(module_name)
        except Exception as exc:  # a user's module may fail to import in any way
            raise AgentError("agent", name, f"cannot import module {module_name!r} ({exc})") from None
        cls = getattr(module, class_name, None)
        if not callable(cls):
            raise AgentError("agent", name, f"module {module_name!r} has no class {class_name!r}")
        arguments = {"checkpoint": checkpoint} if checkpoint else {}
        try:
            inspect.signature(cls).bind(**arguments)
        except (TypeError, ValueError) as exc:
            taking = "with checkpoint=" if checkpoint else "without arguments"
            raise AgentError("agent", name, f"{class_name} cannot be made {taking} ({exc})") from None
        agent = cls(**arguments)
        missing = [m for m in ("reset", "act") if not callable(getattr(agent, m, None))]
        if missing:
            raise AgentError("agent", name, f"{class_name} lacks {', '.join(missing)} of the Agent protocol")
        return agent
    raise AgentError("agent", name, f"unknown agent; allowed: {', '.join(BUILTIN)} or module:Class")
