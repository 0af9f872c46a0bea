"""The fast in-process paths give the reference's numbers to the bit.

The networked agents run the reference (voronoi_cell from every robot they hear,
cell_metrics per cell); the in-process runner takes faster routes to the same numbers.
Equality here is exact (array_equal, ==), never approximate.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from agents import integrate, voronoi
from agents.density import density_from_table
from agents.region import ConvexRegion
from agents.voronoi import (
    Cell,
    CellMetrics,
    all_cell_metrics,
    all_cells,
    cell_metrics,
    voronoi_cell,
)
from tests.problems import hexagon, random_positions, unit_square


def _reference_cells(region: ConvexRegion, ids: list[int], pos: np.ndarray) -> list[Cell]:
    """voronoi_cell of each robot from all the others, in world order."""
    return [
        voronoi_cell(region, rid, pos[i], ids[:i] + ids[i + 1 :], np.delete(pos, i, axis=0))
        for i, rid in enumerate(ids)
    ]


def _assert_same_cells(got: list[Cell], ref: list[Cell]) -> None:
    assert len(got) == len(ref)
    for a, b in zip(got, ref, strict=True):
        assert a.owner == b.owner
        assert np.array_equal(a.position, b.position)
        assert a.vertices.shape == b.vertices.shape
        assert np.array_equal(a.vertices, b.vertices)
        assert a.edge_owner == b.edge_owner
        assert a.neighbours == b.neighbours
        assert a.reach == b.reach


def _clustered(n: int, seed: int) -> np.ndarray:
    """Tight clusters plus a few lone robots: cells of very different sizes."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform(0.1, 0.9, (4, 2))
    pts = centres[rng.integers(0, 4, n - 5)] + rng.normal(0.0, 0.01, (n - 5, 2))
    lone = rng.uniform(0.0, 1.0, (5, 2))
    return np.clip(np.vstack([pts, lone]), 0.0, 1.0)


def _lattice(n_side: int) -> np.ndarray:
    """A square grid: many exact distance ties (the stable order must match)."""
    g = (np.arange(n_side) + 0.5) / n_side
    x, y = np.meshgrid(g, g)
    return np.column_stack([x.ravel(), y.ravel()])


CASES = {
    "uniform-300": lambda: (unit_square(), random_positions(unit_square(), 300, 0)),
    "hexagon-200": lambda: (hexagon(), random_positions(hexagon(), 200, 1)),
    "clustered-250": lambda: (unit_square(), _clustered(250, 2)),
    "lattice-17": lambda: (unit_square(), _lattice(17)),
    "outside-and-double": lambda: (
        unit_square(),
        np.vstack(
            [random_positions(unit_square(), 120, 3), [[1.3, 0.4], [-0.2, -0.1], [0.5, 0.5]]]
        )[np.r_[0:123, 7]],  # robot 123 sits exactly on robot 7
    ),
}


@pytest.mark.parametrize("first_k", [voronoi.FIRST_K, 3])
@pytest.mark.parametrize("case", sorted(CASES))
def test_all_cells_equal_the_cut_from_every_other_robot(
    case: str, first_k: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """all_cells hands voronoi_cell only nearby robots (first_k = 3 forces the widening
    on almost every cell); every cell is still the one cut from the whole swarm."""
    monkeypatch.setattr(voronoi, "FIRST_K", first_k)
    region, pos = CASES[case]()
    rng = np.random.default_rng(len(pos))
    ids = [int(i) for i in rng.permutation(10 * len(pos))[: len(pos)]]  # any ids, any order
    _assert_same_cells(all_cells(region, ids, pos), _reference_cells(region, ids, pos))


@pytest.mark.parametrize("n", [0, 1, 2, 5, 26, 27])
def test_all_cells_small_swarms(n: int) -> None:
    region = unit_square()
    pos = random_positions(region, n, 4) if n else np.zeros((0, 2))
    ids = list(range(n))
    _assert_same_cells(all_cells(region, ids, pos), _reference_cells(region, ids, pos))


DENSITIES: dict[str, dict[str, Any]] = {
    "uniform": {"kind": "uniform", "weight": 1.5},
    "gaussian": {"kind": "gaussian", "center": [0.8, 0.8], "k": 1.0},
    "gaussian-narrow": {"kind": "gaussian", "center": [0.3, 0.6], "std": 0.05, "weight": 2.0},
    "vanishing": {"kind": "gaussian", "center": [-3.0, -3.0], "k": 400.0},  # massless cells
    "mixture": {
        "kind": "mixture",
        "components": [
            {"weight": 1.0, "mean": [0.2, 0.3], "cov": [[0.01, 0.004], [0.004, 0.02]]},
            {"weight": 0.5, "mean": [0.7, 0.8], "cov": [[0.03, -0.01], [-0.01, 0.02]]},
        ],
    },
    "line": {"kind": "line", "k": 400.0, "a": 1.0, "b": -1.0, "c": 0.0},  # refines
    "disk": {"kind": "disk", "k": 20.0, "center": [0.5, 0.5], "r": 0.3, "sharpness": 50.0},
    "grid": {
        "kind": "grid",
        "values": [[0.1, 0.5, 1.0, 0.2], [0.3, 2.0, 0.1, 0.0], [1.0, 0.4, 0.6, 3.0]],
        "bounds": [0, 0, 1, 1],
    },
}


def _metric_cells() -> list[Cell]:
    """Cells of 3 to 10+ vertices, large and tiny, and empty ones (robots outside S)."""
    region = unit_square()
    pos = np.vstack([_clustered(150, 5), random_positions(region, 60, 6), [[3.0, 3.0]]])
    cells = all_cells(region, list(range(len(pos))), pos)
    assert {len(c.vertices) for c in cells} >= {0, 3, 4, 5, 6, 7, 8, 9}
    return cells


def _assert_same_metrics(a: CellMetrics, b: CellMetrics) -> None:
    assert (a.mass, a.area, a.cost, a.massless) == (b.mass, b.area, b.cost, b.massless)
    assert np.array_equal(a.centroid, b.centroid)


@pytest.mark.parametrize("name", sorted(DENSITIES))
def test_batched_moments_equal_one_polygon_at_a_time(name: str) -> None:
    density = density_from_table(DENSITIES[name])
    cells = [c for c in _metric_cells() if len(c.vertices) >= 3]
    polys = [c.vertices for c in cells]
    for got, poly in zip(integrate.polygon_moments_many(polys, density), polys, strict=True):
        ref = integrate.polygon_moments(poly, density)
        assert (got.mass, got.second, got.area) == (ref.mass, ref.second, ref.area)
        assert np.array_equal(got.first, ref.first)


@pytest.mark.parametrize("name", sorted(DENSITIES))
def test_all_cell_metrics_equal_cell_metrics(name: str) -> None:
    density = density_from_table(DENSITIES[name])
    cells = _metric_cells()
    got = all_cell_metrics(cells, density)
    assert len(got) == len(cells)
    for a, cell in zip(got, cells, strict=True):
        _assert_same_metrics(a, cell_metrics(cell, density))
