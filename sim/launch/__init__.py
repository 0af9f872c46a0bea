"""Starting swarms: the launcher (router, simulator, agent processes), agents that die at
start-up, the router's access control and keys of a secure swarm, and ``drhcc compare``.
"""
