"""giveway offboard: the ground side (scenarios, bench launcher, campaigns, analysis, CLI)."""
