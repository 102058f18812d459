"""The MQTT bus: report schema and topics, the collector, the vehicles' reporter, the embedded broker."""
