"""Imperative shell: asyncio sockets, the simulated clock, the command line."""
