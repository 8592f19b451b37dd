"""The policy server and its client: a trained run served to a robot's control loop (WebSocket + msgpack)."""

from kdil_studio.deploy.client import PolicyClient

__all__ = ["PolicyClient"]
