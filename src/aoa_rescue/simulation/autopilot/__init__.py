"""A fake autopilot that speaks real MAVLink (ArduCopter and PX4 dialects), judged by recorded SITL traffic."""
