"""Trajectories (pure core): Bézier curves, piecewise trajectories, degree-9 segments, circular
trajectories.

Everything the planner produces and the messages carry: ``bezier`` (curves, hulls, subdivision),
``trajectory`` (piecewise Bézier ``Trajectory``, ``distance_extrema``), ``segments`` (degree-9
segments from end derivatives), ``cylindrical`` (circles of the formation).
"""
