"""MISSION_ITEM(_INT) ↔ :class:`MissionItem`, in one place for the client and the fake vehicle's server."""

from __future__ import annotations

from typing import Any

import numpy as np

from aoa_rescue.link.transport import Message
from aoa_rescue.plan.missions.items import MissionItem

__all__ = ["encode_item", "encode_legacy_item", "item_of"]


def item_of(msg: Message) -> MissionItem:
    """The item a MISSION_ITEM_INT (integer 1e-7°) or legacy MISSION_ITEM (float degrees) carries."""
    x, y = msg.x, msg.y
    if msg.get_type() == "MISSION_ITEM":
        x, y = round(x * 1e7), round(y * 1e7)
    return MissionItem(
        msg.command,
        msg.frame,
        msg.param1,
        msg.param2,
        msg.param3,
        msg.param4,
        int(x),
        int(y),
        float(msg.z),
        bool(msg.autocontinue),
    )


def encode_item(
    mav: Any, target: tuple[int, int], seq: int, current: bool, item: MissionItem, mission_type: int = 0
) -> Message:
    """A MISSION_ITEM_INT for ``item`` at ``seq``, addressed to ``target`` (sysid, compid)."""
    return mav.mission_item_int_encode(
        target[0],
        target[1],
        seq,
        int(item.frame),
        int(item.command),
        int(current),
        int(item.autocontinue),
        item.param1,
        item.param2,
        item.param3,
        item.param4,
        item.lat_e7,
        item.lon_e7,
        item.alt_m,
        mission_type,
    )


def _deg_f32(v_e7: int) -> float:
    """ArduPilot's ``x * 1.0e-7f`` in float32 (``convert_MISSION_ITEM_INT_to_MISSION_ITEM``): 465191922
    → 46.519195556640625, as recorded."""
    return float(np.float32(v_e7) * np.float32(1e-7))


def encode_legacy_item(
    mav: Any, target: tuple[int, int], seq: int, current: bool, item: MissionItem
) -> Message:
    """A legacy MISSION_ITEM (float32 degrees) for ``item`` at ``seq``: ArduPilot's answer to a legacy
    MISSION_REQUEST."""
    return mav.mission_item_encode(
        target[0],
        target[1],
        seq,
        int(item.frame),
        int(item.command),
        int(current),
        int(item.autocontinue),
        item.param1,
        item.param2,
        item.param3,
        item.param4,
        _deg_f32(item.lat_e7),
        _deg_f32(item.lon_e7),
        item.alt_m,
        0,
    )
