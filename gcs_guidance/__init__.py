"""gcs-guidance: ground-station vision-based obstacle avoidance for fixed-wing MAVs.

Layers (docs/design.md): ``core`` is pure numpy/scipy planning code, ``protocol`` holds sans-I/O
MAVLink state machines, ``shell`` does the asyncio I/O.
"""

from gcs_guidance._version import __version__

__all__ = ["__version__"]
