"""What an agent process learns and hears: its swarm's setup, the steps' rosters, the
tables of what came and the staleness rule, its tile view, and the receiver that vets
every sample into them. No bus: the agent process hands samples in."""
