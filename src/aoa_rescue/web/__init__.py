"""The map page for the coordinator (``aoa-rescue console --web``)."""
