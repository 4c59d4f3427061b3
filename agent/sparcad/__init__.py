"""SpaRC-AD: a plain-PyTorch radar-camera end-to-end driving model and its camera-only twin.

See docs/model.md.
"""

from agent.sparcad.agent import SparcAdAgent, make_agent

__all__ = ["SparcAdAgent", "make_agent"]
