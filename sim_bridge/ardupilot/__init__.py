"""The ArduCopter personality of a sim_bridge vehicle: flight modes and failsafes (``modes``),
parameters with C-cast wire values (``params``), GUIDED setpoints (``control``), the
ArduCopter-shaped HEARTBEAT (``telemetry``) and the vehicle (``vehicle``). Physics, the
position controller, framing and the other telemetry are shared with :mod:`sim_bridge.px4`.
"""
