"""giveway sim_bridge: software stand-ins for the bench.

Quadrotor physics, the PX4-like MAVLink vehicle, the radio emulator, the lockstep simulator.
"""
