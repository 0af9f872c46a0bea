"""The vectorised tessellation (agents.geometry.tessellation) against the reference voronoi_cell."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from agents.geometry.region import ConvexRegion, polygon_area
from agents.geometry.tessellation import tessellate
from agents.geometry.voronoi import Cell, all_cells
from tests.problems import hexagon, random_positions, unit_square

REGIONS = {"square": unit_square, "hexagon": hexagon}


def _gaussian_clusters(region: ConvexRegion, n: int, seed: int) -> np.ndarray:
    """n points in a few tight Gaussian clusters (sd 1 % of the diameter), inside S."""
    rng = np.random.default_rng(seed)
    centres = random_positions(region, 4, seed + 100)
    sd = 0.01 * region.diameter
    out: list[np.ndarray] = []
    while len(out) < n:
        p = centres[rng.integers(len(centres))] + sd * rng.standard_normal(2)
        if region.contains(p[None, :], tol=-1e-6)[0]:
            out.append(p)
    return np.array(out)


@cache
def _case(region_name: str, kind: str, n: int, coincident: bool) -> tuple[np.ndarray, list[Cell]]:
    """Positions and the reference cells (all_cells: voronoi_cell from all others)."""
    region = REGIONS[region_name]()
    seed = 7 * n + (kind == "clustered")
    pos = (
        random_positions(region, n, seed)
        if kind == "random"
        else _gaussian_clusters(region, n, seed)
    )
    if coincident and n >= 4:
        pos[1] = pos[0]  # pairs on one spot
        pos[n - 1] = pos[n // 2]
    return pos, all_cells(region, range(n), pos)


def _area(cell: Cell) -> float:
    return polygon_area(cell.vertices) if len(cell.vertices) >= 3 else 0.0


@pytest.mark.parametrize("coincident", [False, True], ids=["distinct", "coincident"])
@pytest.mark.parametrize("n", [1, 2, 20, 200, 1000])
@pytest.mark.parametrize("kind", ["random", "clustered"])
@pytest.mark.parametrize("region_name", list(REGIONS))
def test_matches_the_reference(region_name: str, kind: str, n: int, coincident: bool) -> None:
    """Every robot's neighbours are voronoi_cell's; the cells partition S (areas sum to
    |S|); each cell's area is voronoi_cell's, all within 1e-9 relative."""
    region = REGIONS[region_name]()
    pos, ref = _case(region_name, kind, n, coincident)
    cells = tessellate(region, range(n), pos)
    assert len(cells) == n
    assert [c.owner for c in cells] == list(range(n))
    for i in range(n):
        assert cells[i].neighbours == ref[i].neighbours, i
        np.testing.assert_array_equal(cells[i].position, pos[i])
    areas = [_area(c) for c in cells]
    assert sum(areas) == pytest.approx(region.area, rel=1e-9)
    for i in range(n):
        assert areas[i] == pytest.approx(_area(ref[i]), rel=1e-9, abs=1e-12 * region.area), i
    # the vectorised cut did the work: only robots sharing a spot, and those next to
    # them, went to the reference
    if not coincident:
        assert len(cells.suspect) <= max(1, n // 100)
    else:
        assert len(cells.suspect) <= 40


@pytest.mark.parametrize("region_name", list(REGIONS))
def test_cells_are_counter_clockwise_and_edges_labelled(region_name: str) -> None:
    """Vertices run counter-clockwise; every edge is labelled -1 (on S's boundary) or
    with a robot, and the neighbours are the labels of edges of positive length."""
    region = REGIONS[region_name]()
    pos, _ = _case(region_name, "random", 200, False)
    for cell in tessellate(region, range(200), pos):
        assert polygon_area(cell.vertices) > 0
        assert len(cell.edge_owner) == len(cell.vertices)
        assert set(cell.neighbours) <= set(cell.edge_owner) - {-1}


@pytest.mark.parametrize("coincident", [False, True], ids=["distinct", "coincident"])
def test_exact_is_the_reference_to_the_bit(coincident: bool) -> None:
    """exact(row) gives all_cells's cell exactly (vertices, edge owners, neighbours)."""
    region = unit_square()
    pos, ref = _case("square", "clustered", 200, coincident)
    cells = tessellate(region, range(200), pos)
    for row in [*range(0, 200, 13), 0, 1, 100, 199]:
        got = cells.exact(row)
        assert cells[row] is got
        np.testing.assert_array_equal(got.vertices, ref[row].vertices)
        assert got.edge_owner == ref[row].edge_owner
        assert got.neighbours == ref[row].neighbours
    for row in cells.suspect:  # suspects were replaced at once
        np.testing.assert_array_equal(cells[row].vertices, ref[row].vertices)


DEGENERATE = {
    "one robot": [[0.3, 0.4]],
    "two on one spot": [[0.5, 0.5], [0.5, 0.5]],
    "all on one spot": [[0.5, 0.5]] * 4,
    "three on one spot": [[0.5, 0.5]] * 3 + [[0.2, 0.2], [0.8, 0.3]],
    "nearly one spot": [[0.5, 0.5], [0.5 + 1e-13, 0.5], [0.2, 0.3], [0.8, 0.7]],
    "on the boundary": [[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0], [0.5, 1], [0, 0.5], [0.5, 0.5]],
    "outside S": [[0.5, 0.5], [1.5, 0.5], [0.2, 0.8], [-0.3, -0.3]],
    "collinear": [[x, 0.5] for x in np.linspace(0.1, 0.9, 7)],
    "grid": [[x, y] for x in np.linspace(0.1, 0.9, 5) for y in np.linspace(0.1, 0.9, 5)],
}


@pytest.mark.parametrize("name", list(DEGENERATE))
def test_degenerate_input_matches_the_reference(name: str) -> None:
    """Shared spots (split by id), one robot, robots on or outside the boundary, lines and
    grids: no crash, and every cell's neighbours and area are the reference's."""
    region = unit_square()
    pos = np.array(DEGENERATE[name], dtype=float)
    ids = [10 * (len(pos) - i) for i in range(len(pos))]  # ids not in row order
    cells = tessellate(region, ids, pos)
    ref = all_cells(region, ids, pos)
    for got, want in zip(cells, ref, strict=True):
        assert got.owner == want.owner
        assert got.neighbours == want.neighbours
        assert _area(got) == pytest.approx(_area(want), rel=1e-9, abs=1e-15)
    assert sum(_area(c) for c in cells) == pytest.approx(region.area, rel=1e-9)


def test_empty_world() -> None:
    assert len(tessellate(unit_square(), [], np.zeros((0, 2)))) == 0


def test_ids_and_positions_must_agree() -> None:
    with pytest.raises(ValueError, match="3 ids for 2 positions"):
        tessellate(unit_square(), [0, 1, 2], np.zeros((2, 2)))
