"""giveway offboard: the ground side (bench launcher, campaigns, acceptance, analysis, CLI)."""
