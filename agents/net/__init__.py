"""What crosses the network: the wire protocol, the one Zenoh bus, the TLS identities of a
secure swarm, and the plausibility rules every received message is held to.
"""
