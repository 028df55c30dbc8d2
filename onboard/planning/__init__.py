"""The trajectory planner T (pure core): planning tasks, the one algorithm that solves them, and
the limits.

``planner`` holds the tasks and :func:`~onboard.planning.planner.plan`; ``limits`` the speed, tilt
and thrust limits with their convex-hull checks.
"""
