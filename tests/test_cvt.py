"""A converged run ends on a centroidal Voronoi configuration, checked from its final
positions alone (docs/algorithm.md sections 2 and 7).

Nothing of the product's geometry or quadrature is used. The cells come from qhull
(scipy.spatial.Voronoi) on the positions and their mirror images in the four sides of the
box S: the bisector of a robot and its image is that side, so each robot's Voronoi region
among them all is its cell in S. The mass, first moment and J_i of each cell are those of
tests/test_integrate.py's reference: the density's formula written out from the scenario's
table, the cell cut into vertical trapezoids, scipy's adaptive cubature on each.

The reference's error on a centroid is its cubature's error estimate (a relative 1e-10 of
each integral) carried through C = L / M, plus the rounding of qhull's vertices, which
VERTEX_EPS bounds: the cells are checked to tile S to that accuracy.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import Voronoi

from sim.world.records import RunResult
from tests.test_integrate import _reference
from tests.test_runs import _run

#: [m] the rounding of qhull's vertices on coordinates of order 1 (double precision)
VERTEX_EPS = 1e-12


def _cells_in_box(points: np.ndarray, box: list[float]) -> list[np.ndarray]:
    """Each point's Voronoi cell in the box [x0, y0, x1, y1], counter-clockwise vertices."""
    x0, y0, x1, y1 = box
    x, y = points[:, 0], points[:, 1]
    images = [
        points,
        np.column_stack([2 * x0 - x, y]),
        np.column_stack([2 * x1 - x, y]),
        np.column_stack([x, 2 * y0 - y]),
        np.column_stack([x, 2 * y1 - y]),
    ]
    vor = Voronoi(np.concatenate(images))
    cells = []
    for i in range(len(points)):
        region = vor.regions[vor.point_region[i]]
        assert region and -1 not in region, f"robot {i}: an unbounded region"
        v = vor.vertices[region]
        mid = v.mean(axis=0)
        v = v[np.argsort(np.arctan2(v[:, 1] - mid[1], v[:, 0] - mid[0]))]
        cells.append(np.clip(v, [x0, y0], [x1, y1]))  # qhull's rounding onto the sides
    return cells


def _area(v: np.ndarray) -> float:
    x, y = v[:, 0], v[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _check_final_configuration(res: RunResult) -> None:
    sc = res.scenario
    box = sc.table["region"]["box"]
    x0, y0, x1, y1 = box
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=float)
    assert np.array_equal(sc.region.vertices, corners), "the mirror images need a box S"
    final = res.steps[-1]
    p = final.positions
    cells = _cells_in_box(p, box)
    # the reference's own checks: the cells tile S, and each holds its robot
    areas = np.array([_area(v) for v in cells])
    assert np.all(areas > 0)
    assert abs(areas.sum() - (x1 - x0) * (y1 - y0)) < len(p) * VERTEX_EPS
    for i, v in enumerate(cells):
        edge = np.roll(v, -1, axis=0) - v
        rel = p[i] - v
        assert np.all(edge[:, 0] * rel[:, 1] - edge[:, 1] * rel[:, 0] > 0), f"robot {i}"
    ref = [_reference(v, sc.density_table, p[i]) for i, v in enumerate(cells)]
    mass = np.array([r[0][0] for r in ref])
    centroids = np.array([r[0][1:3] for r in ref]) / mass[:, None]
    costs = np.array([r[0][3] for r in ref])
    err = np.array([r[1] for r in ref])
    e_c = (np.hypot(err[:, 1], err[:, 2]) + np.linalg.norm(centroids, axis=1) * err[:, 0]) / mass
    ref_err = float(e_c.max()) + VERTEX_EPS  # [m] on any centroid, so on the residual
    residual = float(np.max(np.linalg.norm(p - centroids, axis=1)))
    tol = sc.residual_tol * sc.region.diameter
    # the claim: a CVT to the run's own tolerance, measured independently
    assert res.converged
    assert residual < tol + ref_err, (residual, tol, ref_err)
    # and the run's own numbers are those of the reference, to the product's accuracy
    # (docs/algorithm.md section 2: closed forms for a uniform density, else 1e-6 diam(S))
    uniform = sc.density_table["kind"] == "uniform"
    accuracy = (1e-12 if uniform else 1e-6) * sc.region.diameter
    assert abs(final.residual - residual) <= ref_err + accuracy, (final.residual, residual)
    assert np.max(np.linalg.norm(final.centroids - centroids, axis=1)) <= ref_err + accuracy
    j_rel = 1e-11 if uniform else 1e-6
    assert abs(final.J - costs.sum()) <= j_rel * costs.sum() + err[:, 3].sum()


@pytest.mark.parametrize("name", ["paper-uniform-20", "paper-gaussian-20"])
def test_a_converged_run_ends_on_a_cvt(name: str) -> None:
    """The final positions of the paper's uniform and Gaussian runs are their cells'
    centroids to the run's residual tolerance, recomputed from those positions alone."""
    _check_final_configuration(_run(name))
