"""The onboard agent: runs on each drone's companion computer, reads the autopilot and the UWB receiver,
and publishes every time of arrival over MQTT from a durable outbox (``aoa-rescue onboard``)."""
