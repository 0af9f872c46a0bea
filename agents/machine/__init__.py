"""The robot machine without I/O: what an agent process learns and hears (setup, roster,
heard, the tile view), the receiver that vets samples into it, and the robots' phases
on the lockstep clock (``robot``) and on their own clocks (``timed``).
"""
