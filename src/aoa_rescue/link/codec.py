"""MISSION_ITEM(_INT) ↔ :class:`MissionItem`, in one place for the client and the fake vehicle's server."""

from __future__ import annotations

from typing import Any

import numpy as np

from aoa_rescue.link.transport import Message
from aoa_rescue.plan.missions.items import MissionItem

__all__ = ["encode_item", "item_of"]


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


def _deg_f32(v_e7: int) -> float:
    """ArduPilot's ``x * 1.0e-7f`` in float32 (``convert_MISSION_ITEM_INT_to_MISSION_ITEM``): 465191922
    → 46.519195556640625, as recorded."""
    return float(np.float32(v_e7) * np.float32(1e-7))


def encode_item(
    mav: Any,
    target: tuple[int, int],
    seq: int,
    current: bool,
    item: MissionItem,
    mission_type: int = 0,
    legacy: bool = False,
) -> Message:
    """A MISSION_ITEM_INT for ``item`` at ``seq``, addressed to ``target`` (sysid, compid); with ``legacy``
    the MISSION_ITEM of float32 degrees that ArduPilot answers a legacy MISSION_REQUEST with."""
    encode = mav.mission_item_encode if legacy else mav.mission_item_int_encode
    x, y = (_deg_f32(item.lat_e7), _deg_f32(item.lon_e7)) if legacy else (item.lat_e7, item.lon_e7)
    return encode(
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
        x,
        y,
        item.alt_m,
        mission_type,
    )
