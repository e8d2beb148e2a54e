"""gcs-guidance: ground-station vision-based obstacle avoidance for fixed-wing MAVs.

Layers (DESIGN.md): ``core`` is pure numpy/scipy planning code, ``protocol`` holds sans-I/O
MAVLink state machines, ``shell`` does the asyncio I/O.
"""

__version__ = "0.1.0"
