"""The plan side: a scenario (TOML) → each team's stops (``planning``) → MAVLink missions and their files
(``missions``). No I/O beyond reading the scenario and writing mission files; nothing here talks to a vehicle."""
