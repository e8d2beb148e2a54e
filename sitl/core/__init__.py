"""Pure simulation core: flight model, parameters, mission store and ArduPlane-like autopilot.

Nothing here reads a clock or does I/O: time advances only by ``Autopilot.step()``.
"""
