"""Flying a trajectory (pure core): differential flatness, the two-degrees-of-freedom controller,
the position filter, frames, and the vehicle's parameters and mixer.
"""
