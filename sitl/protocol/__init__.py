"""Sans-I/O vehicle-side MAVLink: codec, telemetry streams, command/mission/param handling."""
