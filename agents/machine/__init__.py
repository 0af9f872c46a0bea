"""The robot machine without I/O: the robots' phases on the lockstep clock (``robot``,
with each robot's state, waits and messages) and on their own clocks (``timed``), and
the outbox of what they send."""
