"""The PX4 personality of a sim_bridge vehicle: modes and failsafes (``modes``), the offboard
control path (``control``), telemetry (``telemetry``), parameters (``params``), MAVLink I/O
(``mavlink_io``) and the vehicle that ties them to the physics (``vehicle``).
"""
