"""Motion-capture poses to the autopilot (docs/deploy.md, "Motion capture").

``frames`` (mocap axes -> NED) and ``forward`` (pose -> ODOMETRY, rate, latency record) are
pure; ``sources`` (the ``motioncapture`` library and the bench emulator behind one URL) and
``service`` (``giveway mocap-forward``) are the shell.
"""
