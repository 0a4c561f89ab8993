"""One local agent's view of its host's bus: the `NeighbourBus` seam (agents/ports.py) an
`AgentRuntime` talks to, over the `ZenohHost` that runs it and its host-mates."""

from __future__ import annotations

import collections
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from agents.intake import MAX_PER_STEP, FleetCommand, Refusal
from agents.wire import StateBeacon, ack_key, status_key

if TYPE_CHECKING:
    from agents.bus.zenoh_bus import ZenohHost


class AgentPort:
    """One local agent's view of the host's bus (the `NeighbourBus` seam)."""

    def __init__(self, host: ZenohHost, agent_id: int):
        self.host, self.agent_id = host, agent_id
        self.stats = host.stats
        self.commands: collections.deque[FleetCommand | Refusal] = collections.deque()

    def publish_state(self, beacon: StateBeacon) -> None:
        self.host.publish_state(beacon)

    def publish_status(self, status: dict[str, Any]) -> None:
        self.host.publish_json(status_key(self.host.fleet, self.agent_id), status)

    def publish_ack(self, ack: dict[str, Any]) -> None:
        self.host.publish_json(ack_key(self.host.fleet, self.agent_id), ack)

    def latest(self) -> Mapping[int, tuple[StateBeacon, float]]:
        return self.host.latest()

    def snapshot(self):
        return self.host.snapshot()

    def flush(self) -> None:
        self.host.flush()

    def publish_anchor(self, msg: dict[str, Any]) -> None:
        self.host.publish_anchor(self.agent_id, msg)

    def anchors(self) -> dict[int, Any]:
        return self.host.anchors()

    def take_commands(self, limit: int = MAX_PER_STEP) -> list[FleetCommand | Refusal]:
        """The oldest `limit` commands waiting (the rest wait for the next periods)."""
        with self.host.lock:
            return [self.commands.popleft() for _ in range(min(limit, len(self.commands)))]

    def close(self) -> None:
        self.host.release(self.agent_id)
