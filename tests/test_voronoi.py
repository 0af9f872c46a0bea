"""Voronoi cells inside S, neighbours, and the cell integrals."""

import numpy as np
import pytest
import shapely
from scipy.spatial import Delaunay
from shapely.geometry import Polygon, box

from agents.geometry.density import Uniform
from agents.geometry.region import ConvexRegion
from agents.geometry.voronoi import all_cells, cell_metrics, voronoi_cell
from tests.problems import hexagon, random_positions, unit_square


def _brute_force_cell(region_vertices: np.ndarray, p: np.ndarray, others: np.ndarray) -> Polygon:
    """Reference: shapely intersection of S with every bisector half-plane (no pruning)."""
    cell = Polygon(region_vertices)
    big = 100.0
    for q in others:
        n = q - p
        mid = 0.5 * (p + q)
        t = np.array([-n[1], n[0]]) / np.linalg.norm(n)
        u = -n / np.linalg.norm(n)
        half = Polygon(
            [mid + big * t, mid + big * t + big * u, mid - big * t + big * u, mid - big * t]
        )
        cell = cell.intersection(half)
    return cell


@pytest.mark.parametrize("region_fn", [unit_square, hexagon])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cells_partition_the_region(region_fn, seed: int) -> None:
    """Areas sum to |S|, pairwise overlaps have zero area, each cell holds its robot."""
    region = region_fn()
    pos = random_positions(region, 40, seed)
    cells = all_cells(region, range(40), pos)
    polys = [Polygon(c.vertices) for c in cells]
    assert sum(p.area for p in polys) == pytest.approx(region.area, rel=1e-12)
    for i in range(40):
        assert polys[i].buffer(1e-12).contains(shapely.Point(pos[i]))
        for j in range(i + 1, 40):
            assert polys[i].intersection(polys[j]).area < 1e-12


@pytest.mark.parametrize("seed", range(5))
def test_pruned_cell_equals_brute_force(seed: int) -> None:
    """Clipping nearest-first with the 2R stop gives the cell clipped by every robot."""
    region = unit_square()
    pos = random_positions(region, 60, seed)
    for i in range(0, 60, 7):
        others = np.delete(pos, i, axis=0)
        cell = voronoi_cell(region, i, pos[i], [j for j in range(60) if j != i], others)
        ref = _brute_force_cell(region.vertices, pos[i], others)
        assert Polygon(cell.vertices).symmetric_difference(ref).area < 1e-12


@pytest.mark.parametrize("seed", range(3))
def test_neighbour_relation_is_symmetric(seed: int) -> None:
    """j in N_i exactly when i in N_j."""
    region = hexagon()
    pos = random_positions(region, 50, seed)
    cells = all_cells(region, range(50), pos)
    for i, c in enumerate(cells):
        for j in c.neighbours:
            assert i in cells[j].neighbours
        assert i not in c.neighbours


def test_delaunay_edge_outside_region_is_not_a_neighbour() -> None:
    """A, B share a Delaunay edge whose Voronoi edge lies above S: not neighbours in S."""
    region = unit_square()
    pos = np.array([[0.2, 0.9], [0.8, 0.9], [0.5, 0.8], [0.5, 0.2]])
    tri = Delaunay(pos)
    edges = {
        tuple(sorted((int(s[a]), int(s[b]))))
        for s in tri.simplices
        for a, b in ((0, 1), (1, 2), (0, 2))
    }
    assert (0, 1) in edges
    cells = all_cells(region, range(4), pos)
    assert 1 not in cells[0].neighbours and 0 not in cells[1].neighbours
    assert 2 in cells[0].neighbours and 2 in cells[1].neighbours


def test_coincident_robots_split_deterministically_by_id() -> None:
    """Two robots on one point still partition S, lower id on the left."""
    region = unit_square()
    pos = np.array([[0.5, 0.5], [0.5, 0.5], [0.2, 0.8]])
    cells = all_cells(region, [3, 7, 9], pos)
    total = sum(Polygon(c.vertices).area for c in cells)
    assert total == pytest.approx(1.0, rel=1e-12)
    assert Polygon(cells[0].vertices).centroid.x < 0.5 < Polygon(cells[1].vertices).centroid.x


def test_uniform_metrics_match_shapely() -> None:
    """Uniform density: mass is the area and the centroid the area centroid."""
    region = hexagon()
    pos = random_positions(region, 15, 4)
    for c in all_cells(region, range(15), pos):
        m = cell_metrics(c, Uniform())
        ref = Polygon(c.vertices)
        assert m.mass == pytest.approx(ref.area, rel=1e-12)
        assert np.allclose(m.centroid, [ref.centroid.x, ref.centroid.y], atol=1e-12)


def test_single_robot_owns_the_region() -> None:
    """One robot: its cell is S and it has no neighbours."""
    region = unit_square()
    cell = voronoi_cell(region, 0, [0.3, 0.3], [], np.zeros((0, 2)))
    assert Polygon(cell.vertices).equals(box(0, 0, 1, 1)) and cell.neighbours == ()


@pytest.mark.parametrize("seed", range(6))
def test_cell_from_robots_within_reach_equals_full_cell(seed: int) -> None:
    """Cell.reach is a certificate: the robots within reach give the same cell, to the
    bit, as all robots; one robot inside reach left out can change it."""
    rng = np.random.default_rng(seed)
    region = ConvexRegion.box(0.0, 0.0, 10.0, 10.0)
    pos = rng.uniform(0.0, 10.0, (300, 2))
    for i in rng.choice(300, 10, replace=False):
        others = [j for j in range(300) if j != i]
        full = voronoi_cell(region, int(i), pos[i], others, pos[others])
        dist = np.linalg.norm(pos[others] - pos[i], axis=1)
        near = [j for j, d in zip(others, dist, strict=True) if d <= full.reach]
        cut = voronoi_cell(region, int(i), pos[i], near, pos[near])
        assert np.array_equal(cut.vertices, full.vertices)
        assert cut.neighbours == full.neighbours and cut.reach == full.reach
        assert full.reach >= 2.0 * max(np.linalg.norm(full.vertices - pos[i], axis=1))
        nearest = near[int(np.argmin(dist[[others.index(j) for j in near]]))]
        fewer = [j for j in near if j != nearest]
        assert voronoi_cell(region, int(i), pos[i], fewer, pos[fewer]).neighbours != (
            full.neighbours
        )
