"""Plan → MAVLink missions: items, the team schedule, safety validation, and the file formats."""
