"""Vehicle physics: the rotor-level quadrotor (``quadrotor``) and wind and gusts (``wind``).
"""
