"""Imperative shell: asyncio links, service wiring, MQTT, tlog and the command line."""
