"""MAVLink link: the mission-protocol client, commands and progress (pymavlink, asyncio); MAVSDK backend."""
