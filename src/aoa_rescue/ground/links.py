"""The ground's MAVLink links: one endpoint (with a ground-station heartbeat) and one mission client per
link, shared by every vehicle on it; each vehicle's telemetry is read from the link it is on."""

from __future__ import annotations

import contextlib

from aoa_rescue.ground.state import OperationState
from aoa_rescue.ground.vehicles import Telemetry
from aoa_rescue.link.mission import MissionClient
from aoa_rescue.link.policy import TransferPolicy
from aoa_rescue.link.transport import MavEndpoint

__all__ = ["open_links"]


async def open_links(
    state: OperationState,
    telemetry: Telemetry,
    endpoints: dict[str, MavEndpoint],
    stack: contextlib.AsyncExitStack,
    policy: TransferPolicy,
    signing_key: bytes | None,
) -> None:
    """Open the links of ``state.urls`` into ``endpoints`` (closed with ``stack``), their mission clients
    into ``state.clients``, and bind each vehicle to its link for the telemetry's requests."""
    for sysid, url in state.urls.items():
        if url not in endpoints:
            link = await stack.enter_async_context(MavEndpoint(url, heartbeat_s=1.0, signing_key=signing_key))
            link.add_handler(telemetry.handle)
            endpoints[url] = link
            state.clients[url] = MissionClient(link, policy)
        telemetry.links[sysid] = endpoints[url]
