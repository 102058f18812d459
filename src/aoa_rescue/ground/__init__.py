"""The ground side: the ground service (``service``) and its parts, the operation's run and replay (``run``),
the operator's actions, the map and the TAK feed."""
