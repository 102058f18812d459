"""The operator console (textual), rendering the ground-station service."""
