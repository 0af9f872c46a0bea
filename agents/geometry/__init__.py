"""The mission space and its cells: the region S, the densities phi, the moments over a
polygon, a robot's Voronoi cell and its metrics (mass, centroid, cost), every cell at
once, and the tiles that keys are published under. No control, no I/O.
"""
