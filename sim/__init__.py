"""The world: the lockstep core, the recording, the simulator process, the launcher, the
benchmarks and the command line.

Layers, lowest first (each imports only the ones below it, and ``agents`` and
``faults``): ``world``; ``record``; ``node``; ``launch``; ``bench``; ``cli``.
"""
