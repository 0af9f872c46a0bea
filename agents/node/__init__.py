"""The agent process: its loop around the robot machine, its command line
(``drhcc agent``, ``python -m agents.node``) and the argument types the command lines
share.
"""
