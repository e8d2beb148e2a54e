"""Judging closed-loop flights: how a run went, from the vehicle's telemetry and the true solids."""
