"""The autopilot side of the onboard shell: the MAVLink link (``link``), pure translation of
setpoints and telemetry (``translate``), the project's rotor-level dialect (``dialect``), signature
checks (``signing``) and the arm/OFFBOARD/land state machine (``supervisor``).
"""
