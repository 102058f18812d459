"""Upload every vehicle's mission concurrently, each over its scenario link, and report one outcome each.

Vehicles that share a link URL share one endpoint (and one mission client: transfers are keyed per
system id, so they run side by side). A failure of one vehicle never stops the others.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

from aoa_rescue.link.errors import LinkError
from aoa_rescue.link.mission import MissionClient
from aoa_rescue.link.policy import DEFAULT_POLICY, TransferPolicy
from aoa_rescue.link.transport import MavEndpoint
from aoa_rescue.plan.missions.items import Mission

__all__ = ["UploadOutcome", "upload_all", "upload_with"]


@dataclass(frozen=True)
class UploadOutcome:
    """One vehicle's result: verified, or the one-line reason it failed."""

    mission: Mission
    ok: bool
    seconds: float
    error: str | None = None

    def line(self) -> str:
        """``alpha/er1 (sysid 2): uploaded and verified, 7 items in 0.4 s`` or the error."""
        if self.ok:
            return f"{self.mission.label}: uploaded and verified, {len(self.mission.wire_items())} items in {self.seconds:.1f} s"
        return f"{self.mission.label}: FAILED: {self.error}"


def _ignore(_mission: Mission, _stage: str) -> None:
    return None


async def upload_all(
    jobs: Sequence[tuple[Mission, str]],
    *,
    policy: TransferPolicy = DEFAULT_POLICY,
    signing_key: bytes | None = None,
    on_stage: Callable[[Mission, str], None] | None = None,
) -> list[UploadOutcome]:
    """Upload and verify each ``(mission, link_url)``; ``on_stage(mission, "upload"|"verify"|"done"|"failed")``."""
    stage = on_stage or _ignore
    async with contextlib.AsyncExitStack() as stack:
        clients: dict[str, MissionClient | LinkError] = {}
        for _, url in jobs:
            if url in clients:
                continue
            try:
                link = await stack.enter_async_context(
                    MavEndpoint(url, signing_key=signing_key, heartbeat_s=1.0)
                )
                clients[url] = MissionClient(link, policy)
            except LinkError as exc:
                clients[url] = exc

        return await upload_with(clients, jobs, on_stage=stage)


async def upload_with(
    clients: Mapping[str, MissionClient | LinkError],
    jobs: Sequence[tuple[Mission, str]],
    *,
    on_stage: Callable[[Mission, str], None] | None = None,
) -> list[UploadOutcome]:
    """Upload and verify each job with already-open clients (keyed by link URL), concurrently."""
    stage = on_stage or _ignore
    loop = asyncio.get_running_loop()

    async def one(mission: Mission, url: str) -> UploadOutcome:
        t0 = loop.time()
        client = clients[url]
        try:
            if isinstance(client, LinkError):
                raise client
            stage(mission, "upload")
            await client.upload(mission.sysid, mission.wire_items())
            stage(mission, "verify")
            await client.verify(mission)
        except LinkError as exc:
            stage(mission, "failed")
            return UploadOutcome(mission, False, loop.time() - t0, str(exc))
        stage(mission, "done")
        return UploadOutcome(mission, True, loop.time() - t0)

    return list(await asyncio.gather(*(one(m, u) for m, u in jobs)))
