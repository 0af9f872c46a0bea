"""Centroid accuracy per density kind against a converged reference (docs/algorithm.md,
section 2)."""

import numpy as np
import pytest
from shapely.geometry import Polygon, box

from agents import integrate
from agents.density import Density, density_from_table
from agents.voronoi import all_cells, cell_metrics
from tests.problems import random_positions, unit_square

DENSITIES = {
    "uniform": {"kind": "uniform"},
    "gaussian-paper": {"kind": "gaussian", "center": [0.8, 0.8], "k": 1.0},
    "gaussian-std": {"kind": "gaussian", "center": [0.3, 0.6], "std": 0.1, "weight": 2.0},
    "mixture": {
        "kind": "mixture",
        "components": [
            {"weight": 1.0, "mean": [0.2, 0.3], "cov": [[0.01, 0.004], [0.004, 0.02]]},
            {"weight": 0.5, "mean": [0.7, 0.8], "cov": [[0.03, -0.01], [-0.01, 0.02]]},
        ],
    },
    "line-paper": {"kind": "line", "k": 400.0, "a": 1.0, "b": -1.0, "c": 0.0},
    "disk": {"kind": "disk", "k": 20.0, "center": [0.5, 0.5], "r": 0.3, "sharpness": 50.0},
    "disk-sharp": {"kind": "disk", "k": 400.0, "center": [0.5, 0.5], "r": 0.3},
}

GRID = np.array([[0.1, 0.5, 1.0, 0.2], [0.3, 2.0, 0.1, 0.0], [1.0, 0.4, 0.6, 3.0]])


def _fixed_rule_centroid(vertices: np.ndarray, density: Density, levels: int) -> np.ndarray:
    """Reference: uniform midpoint subdivision `levels` times, 16x16 Gauss rule per triangle."""
    n = len(vertices)
    tris = np.stack([np.repeat(vertices[:1], n - 2, 0), vertices[1:-1], vertices[2:]], axis=1)
    for _ in range(levels):
        tris = integrate._split(tris).reshape(-1, 3, 2)
    tot = integrate._triangle_integrals(tris, density, 16).sum(axis=0)
    return tot[1:3] / tot[0]


@pytest.fixture(scope="module")
def cells():
    region = unit_square()
    pos = random_positions(region, 12, 7)
    return region, all_cells(region, range(12), pos)


@pytest.mark.parametrize("name", sorted(DENSITIES))
def test_centroid_within_1e6_diameter_of_converged_reference(name: str, cells) -> None:
    """Adaptive centroids agree with a reference that has itself converged (5 vs 6 levels)."""
    region, cs = cells
    density = density_from_table(DENSITIES[name])
    diam = region.diameter
    for cell in cs:
        ref5 = _fixed_rule_centroid(cell.vertices, density, 5)
        ref6 = _fixed_rule_centroid(cell.vertices, density, 6)
        assert np.linalg.norm(ref5 - ref6) < 1e-9 * diam  # the reference has converged
        got = cell_metrics(cell, density).centroid
        assert np.linalg.norm(got - ref6) < 1e-6 * diam


def _grid_reference(vertices: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Exact for a bilinear raster: clip the cell by each grid square, integrate each piece
    (a polynomial of degree <= 3 in s times phi) with an exact Gauss rule."""
    ny, nx = values.shape
    hx, hy = 1.0 / (nx - 1), 1.0 / (ny - 1)
    poly = Polygon(vertices)
    density = density_from_table(
        {"kind": "grid", "values": values.tolist(), "bounds": [0, 0, 1, 1]}
    )
    tot = np.zeros(4)
    for j in range(ny - 1):
        for i in range(nx - 1):
            piece = poly.intersection(box(i * hx, j * hy, (i + 1) * hx, (j + 1) * hy))
            if piece.area <= 0:
                continue
            v = np.array(piece.exterior.coords[:-1])
            if Polygon(v).exterior.is_ccw is False:
                v = v[::-1]
            m = len(v)
            tris = np.stack([np.repeat(v[:1], m - 2, 0), v[1:-1], v[2:]], axis=1)
            tot += integrate._triangle_integrals(tris, density, 6).sum(axis=0)
    return tot[1:3] / tot[0]


def test_grid_centroid_matches_exact_piecewise_reference(cells) -> None:
    """A bilinear raster's centroid is within 1e-6 diam of the exact piecewise integral."""
    region, cs = cells
    density = density_from_table({"kind": "grid", "values": GRID.tolist(), "bounds": [0, 0, 1, 1]})
    for cell in cs:
        got = cell_metrics(cell, density).centroid
        assert np.linalg.norm(got - _grid_reference(cell.vertices, GRID)) < 1e-6 * region.diameter


def test_coarse_fixed_grid_fails_the_line_density(cells) -> None:
    """The target needs adaptivity: a single 5x5 rule per fan triangle misses it."""
    region, cs = cells
    density = density_from_table(DENSITIES["line-paper"])
    worst = 0.0
    for cell in cs:
        v = cell.vertices
        tris = np.stack([np.repeat(v[:1], len(v) - 2, 0), v[1:-1], v[2:]], axis=1)
        tot = integrate._triangle_integrals(tris, density, 5).sum(axis=0)
        worst = max(
            worst, float(np.linalg.norm(tot[1:3] / tot[0] - _fixed_rule_centroid(v, density, 6)))
        )
    assert worst > 1e-6 * region.diameter


def test_uniform_closed_form_second_moment() -> None:
    """Q = int ||s||^2 over the unit square is 2/3."""
    m = integrate.polygon_moments_uniform(unit_square().vertices)
    assert m.second == pytest.approx(2.0 / 3.0, rel=1e-14)
    assert np.allclose(m.first, [0.5, 0.5])


def test_vanishing_density_falls_back_to_area_centroid() -> None:
    """A cell where phi underflows to 0 reports massless and uses the area centroid."""
    region = unit_square()
    cs = all_cells(region, [0, 1], np.array([[0.1, 0.1], [0.9, 0.9]]))
    density = density_from_table({"kind": "gaussian", "center": [50.0, 50.0], "k": 1.0})
    m = cell_metrics(cs[0], density)
    assert m.massless and np.all(np.isfinite(m.centroid))
    ref = Polygon(cs[0].vertices).centroid
    assert np.allclose(m.centroid, [ref.x, ref.y])
