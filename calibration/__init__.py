"""giveway calibration: fitting channel and vehicle models from logs."""
