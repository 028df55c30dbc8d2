"""giveway sim_bridge: software stand-ins (quadrotor physics, MAVLink vehicle, radio emulator, lockstep simulator)."""
