"""A robot's controller: the parameters, Problem 2 and its QP forms, PIQP, the four
controllers (drhcc, lqr, lloyd; crhcc's one QP) and the bodies' buffered Voronoi rows.
No I/O.
"""
