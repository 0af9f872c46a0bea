"""The lockstep core every runner uses: scenarios, the step records, the lockstep loop and
its stop rule, who is in the world, what the simulator knows for sure, the in-process
runner, and what each group of a split swarm does.
"""
