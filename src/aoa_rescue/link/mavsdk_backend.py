"""Second backend: upload and verify a mission with MAVSDK 4 (native library, ``mavsdk.MissionRaw``).

The 4.x wheel runs MAVSDK in-process (no gRPC server). MissionRaw uploads items exactly as given, so for
ArduPilot we send our seq 0 = home ourselves. MAVSDK calls block in a worker thread; run this on a real-time
event loop, not a virtual clock.

MAVSDK's asyncio layer runs each blocking call in the event loop's default executor. A call MAVSDK never
answers (a transfer it gave up on, a vehicle gone) would then hold a pool thread for ever, and
``asyncio.run`` (which joins the pool) and the interpreter's exit would hang after the result was printed.
The backend therefore gives the loop a default executor of daemon threads for its lifetime.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import threading
from collections.abc import Callable, Sequence
from types import TracebackType
from typing import Any

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
from mavsdk.plugins.mission_raw import MissionItem as RawItem
from mavsdk.plugins.mission_raw import MissionRawError, MissionRawResult

from aoa_rescue.link.errors import LinkError
from aoa_rescue.link.fleet import UploadOutcome
from aoa_rescue.link.mission import check_download
from aoa_rescue.link.transport import parse_endpoint
from aoa_rescue.plan.missions.items import Mission, MissionItem

__all__ = ["MavsdkBackend", "mavsdk_upload_all"]


def _raw(seq: int, current: bool, it: MissionItem) -> RawItem:
    return RawItem(
        seq,
        int(it.frame),
        int(it.command),
        int(current),
        int(it.autocontinue),
        it.param1,
        it.param2,
        it.param3,
        it.param4,
        it.lat_e7,
        it.lon_e7,
        it.alt_m,
        0,
    )


def _ours(r: Any) -> MissionItem:
    return MissionItem(
        r.command, r.frame, r.param1, r.param2, r.param3, r.param4, r.x, r.y, r.z, bool(r.autocontinue)
    )


class DaemonExecutor(concurrent.futures.ThreadPoolExecutor):
    """One daemon thread per call: a call that never returns cannot keep the process alive (asyncio accepts
    only a ThreadPoolExecutor as the default executor, hence the base class; its pool is never used)."""

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> concurrent.futures.Future[Any]:
        """Run ``fn(*args, **kwargs)`` on a new daemon thread."""
        fut: concurrent.futures.Future[Any] = concurrent.futures.Future()

        def work() -> None:
            if not fut.set_running_or_notify_cancel():
                return
            try:
                fut.set_result(fn(*args, **kwargs))
            except BaseException as exc:
                fut.set_exception(exc)

        threading.Thread(target=work, daemon=True, name="mavsdk call").start()
        return fut

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        """Nothing to join: a stuck call dies with the process."""


class MavsdkBackend:
    """One MAVSDK instance (a ground station) with connections to the vehicles' links."""

    def __init__(self) -> None:
        self._mavsdk: Mavsdk | None = None

    async def __aenter__(self) -> MavsdkBackend:
        asyncio.get_running_loop().set_default_executor(DaemonExecutor())
        self._mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        return self

    async def __aexit__(
        self, t: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self._mavsdk is not None:
            self._mavsdk.destroy()
            self._mavsdk = None

    async def connect(self, url: str) -> None:
        """Add a link in MAVSDK's spelling: ``udpin://``, ``udpout://``, ``tcpout://`` (our ``tcp:``),
        ``tcpin://``, ``serial://DEVICE:BAUD``."""
        if self._mavsdk is None:
            raise LinkError("MAVSDK backend used outside its context")
        e = parse_endpoint(url)
        scheme = {"tcp": "tcpout"}.get(e.mode, e.mode)
        await self._mavsdk.add_any_connection(f"{scheme}://{e.host}:{e.port}")

    async def _system(self, sysid: int, timeout_s: float) -> Any:
        assert self._mavsdk is not None
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while loop.time() < deadline:
            for s in await self._mavsdk.get_systems():
                if await s.get_system_id() == sysid and await s.has_autopilot():
                    return s
            await asyncio.sleep(0.1)
        raise LinkError(f"MAVSDK: no autopilot with sysid {sysid} within {timeout_s:g} s")

    async def upload(self, mission: Mission, timeout_s: float = 10.0) -> None:
        """Upload with MissionRaw (retried while a just-booted ArduPilot says NO_SPACE)."""
        plugin = MissionRawAsync(await self._system(mission.sysid, timeout_s))
        raw = [_raw(w.seq, w.current, w.item) for w in mission.wire_items(int_frames=True)]
        try:
            for attempt in range(8):  # ArduPilot refuses uploads for ~2.4 s after boot
                try:
                    await plugin.upload_mission(raw)
                    return
                except MissionRawError as exc:
                    if attempt == 7 or exc.result != MissionRawResult.TOO_MANY_MISSION_ITEMS:  # NO_SPACE
                        raise
                    await asyncio.sleep(0.5)
        except MissionRawError as exc:
            raise self._error(mission, exc) from None

    @staticmethod
    def _error(mission: Mission, exc: MissionRawError) -> LinkError:
        return LinkError(
            f"MAVSDK mission transfer with sysid {mission.sysid}: {exc.result.name} in {exc.origin}"
        )

    async def upload_verified(self, mission: Mission, timeout_s: float = 10.0) -> list[MissionItem]:
        """Upload with MissionRaw, download it back and compare as our own client does."""
        await self.upload(mission, timeout_s)
        plugin = MissionRawAsync(await self._system(mission.sysid, timeout_s))
        try:
            got = [_ours(r) for r in await plugin.download_mission()]
        except MissionRawError as exc:
            raise self._error(mission, exc) from None
        check_download(mission, got)
        return got


async def mavsdk_upload_all(
    jobs: Sequence[tuple[Mission, str]], on_stage: Callable[[Mission, str], None] | None = None
) -> list[UploadOutcome]:
    """``upload_all`` with MAVSDK as the client: one MAVSDK instance, one connection per distinct link."""
    loop = asyncio.get_running_loop()
    async with MavsdkBackend() as b:
        for url in dict.fromkeys(u for _, u in jobs):
            await b.connect(url)

        async def one(m: Mission) -> UploadOutcome:
            t0 = loop.time()
            if on_stage is not None:
                on_stage(m, "upload")
            try:
                await b.upload_verified(m)
            except LinkError as exc:
                if on_stage is not None:
                    on_stage(m, "failed")
                return UploadOutcome(m, False, loop.time() - t0, str(exc))
            if on_stage is not None:
                on_stage(m, "done")
            return UploadOutcome(m, True, loop.time() - t0)

        return list(await asyncio.gather(*(one(m) for m, _ in jobs)))
