"""The PX4 rover personality of the sim_bridge vehicle (``giveway sim-bridge --personality
px4_rover``): PX4's rover offboard rules around the differential-drive model."""
