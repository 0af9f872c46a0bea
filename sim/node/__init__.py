"""The simulator process on the network: its configuration, the networked step source,
what it hears (inbox) and waits for, its journal into MCAP, the link-fault table it
serves, its freeze watch, its real-time clock and its side of runtime fault requests.
"""
