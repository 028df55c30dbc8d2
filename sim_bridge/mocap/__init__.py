"""The bench's motion-capture system: ``emulator`` (pure) turns the vehicle's truth into
mocap frames with latency, noise and dropouts; the vehicle shell sends them
(``giveway sim-bridge --mocap-to``)."""
