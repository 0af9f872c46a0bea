"""A robot: the geometry, the control, the messages and the agent process.

Layers, lowest first (each imports only the ones below it, never ``sim`` or ``faults``):
``arrays``, ``errors``, ``values``, ``tomlfiles`` (what every layer shares);
``geometry``; ``control``; ``net``; ``hearing``; ``machine``; ``node``.
"""
