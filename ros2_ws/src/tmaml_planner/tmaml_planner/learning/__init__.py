"""Learning: networks, the three agents, training in the simulator and from bags."""
