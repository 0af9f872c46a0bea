"""Mass, centroid and cost per density kind against an independent reference
(docs/algorithm.md, sections 1 and 2).

The reference shares no code with agents/geometry/integrate.py (nor
agents/geometry/density.py): the density formula is written out here from the table, the
polygon is cut into vertical trapezoids (not fanned into triangles), and each trapezoid,
mapped onto the unit square, is integrated by scipy's adaptive cubature (a product
Gauss-Kronrod rule). Its error is scipy's own estimate (Kronrod minus Gauss, summed over
its subregions), requested below a relative 1e-10 of every integral; the assertions add
it to what the product promises.
"""

from typing import Any

import numpy as np
import pytest
import scipy
import scipy.integrate
from scipy.interpolate import RegularGridInterpolator
from shapely.geometry import Polygon, box

from agents.geometry import integrate
from agents.geometry.density import density_from_table
from agents.geometry.voronoi import Cell, all_cells, cell_metrics
from tests.problems import random_positions, unit_square

GRID = np.array([[0.1, 0.5, 1.0, 0.2], [0.3, 2.0, 0.1, 0.0], [1.0, 0.4, 0.6, 3.0]])

DENSITIES: dict[str, dict[str, Any]] = {
    "uniform": {"kind": "uniform"},
    "uniform-weight": {"kind": "uniform", "weight": 3.0},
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
    "line-offset": {"kind": "line", "k": 50.0, "a": 0.3, "b": 1.0, "c": -0.7},
    "disk": {"kind": "disk", "k": 20.0, "center": [0.5, 0.5], "r": 0.3, "sharpness": 50.0},
    "disk-sharp": {"kind": "disk", "k": 400.0, "center": [0.5, 0.5], "r": 0.3},
    "disk-ellipse": {"kind": "disk", "k": 40.0, "center": [0.4, 0.6], "r": 0.25, "a": 2.0},
    "grid": {"kind": "grid", "values": GRID.tolist(), "bounds": [0.0, 0.0, 1.0, 1.0]},
}

#: the shapes of the second test, all inside the unit square S, counter-clockwise
SHAPES = {
    "triangle": [(0.1, 0.15), (0.85, 0.3), (0.4, 0.9)],
    "pentagon": [(0.2, 0.1), (0.8, 0.15), (0.95, 0.6), (0.5, 0.92), (0.08, 0.55)],
    # a parallelogram 0.93 m long and 2.1 mm wide across the diagonal and the disk's rim
    "thin": [(0.0497, 0.6190), (0.9497, 0.3790), (0.9503, 0.3810), (0.0503, 0.6210)],
}

#: what the reference asks of scipy: a relative error of every integral over every trapezoid
REF_RTOL = 1e-10


def _accuracy(table: dict) -> tuple[float, float]:
    """What the product promises, (a, c): M and J within a relative a, the centroid within
    c diam(S). A uniform density has closed forms, so rounding only: J = 1/2 (Q - 2 p.L +
    ||p||^2 M) cancels, by up to about 1e3 in the thin cell, hence 1e-11 on J. Any other
    density is adaptive (docs/algorithm.md section 2): the rule refines until its error
    estimate is below 1e-6 M, and the centroid is held within 1e-6 diam(S). That estimate
    (8x8 against 5x5 points) is fair where phi is smooth. It reads low at a raster's kinks,
    where the bilinear pieces meet with a jump in slope: a grid cell's mass was off by
    1.03e-6 of itself here. So a raster's M and J get 1e-5; its centroid keeps 1e-6 diam."""
    if table["kind"] == "uniform":
        return 1e-11, 1e-12
    return (1e-5 if table["kind"] == "grid" else 1e-6), 1e-6


def _phi(table: dict):
    """phi(x, y) of a [density] table by the formulas of docs/algorithm.md section 1."""
    kind = table["kind"]
    if kind == "uniform":
        w = table.get("weight", 1.0)
        return lambda x, y: np.full(np.shape(x), w)
    if kind == "gaussian":
        a, b = table["center"]
        k = table["k"] if "k" in table else 0.5 / table["std"] ** 2
        w = table.get("weight", 1.0)
        return lambda x, y: w * np.exp(-k * ((x - a) ** 2 + (y - b) ** 2))
    if kind == "mixture":
        comps = [
            (c.get("weight", 1.0), c["mean"], np.linalg.inv(np.array(c["cov"])))
            for c in table["components"]
        ]

        def mixture(x, y):
            out = np.zeros(np.shape(x))
            for w, (mx, my), inv in comps:
                d = np.stack([x - mx, y - my], axis=-1)
                out += w * np.exp(-0.5 * np.einsum("...i,ij,...j->...", d, inv, d))
            return out

        return mixture
    if kind == "line":
        k, a, b, c = table["k"], table.get("a", 1.0), table.get("b", -1.0), table.get("c", 0.0)
        return lambda x, y: np.exp(-k * (a * x + b * y + c) ** 2)
    if kind == "disk":
        k, (xc, yc), r = table["k"], table["center"], table["r"]
        a, b, sharp = table.get("a", 1.0), table.get("b", 1.0), table.get("sharpness", 50.0)

        def disk(x, y):
            z = a * (x - xc) ** 2 + b * (y - yc) ** 2 - r**2
            return np.exp(-k * z * (np.arctan(sharp * z) / np.pi + 0.5))

        return disk
    assert kind == "grid"
    values = np.array(table["values"], dtype=float)
    x0, y0, x1, y1 = table["bounds"]
    ys, xs = np.linspace(y0, y1, values.shape[0]), np.linspace(x0, x1, values.shape[1])
    bilinear = RegularGridInterpolator((ys, xs), values, method="linear")

    def grid(x, y):
        q = np.stack([np.clip(y, y0, y1), np.clip(x, x0, x1)], axis=-1)
        return bilinear(q.reshape(-1, 2)).reshape(np.shape(x))

    return grid


def _pieces(vertices: np.ndarray, table: dict) -> list[np.ndarray]:
    """The polygon, or for a raster its parts in each raster square (phi is smooth on
    each: bilinear), so that the cubature meets no kink."""
    if table["kind"] != "grid":
        return [vertices]
    ny, nx = np.shape(table["values"])
    x0, y0, x1, y1 = table["bounds"]
    gx, gy = np.linspace(x0, x1, nx), np.linspace(y0, y1, ny)
    poly, out = Polygon(vertices), []
    for i in range(nx - 1):
        for j in range(ny - 1):
            piece = poly.intersection(box(gx[i], gy[j], gx[i + 1], gy[j + 1]))
            if piece.geom_type == "Polygon" and piece.area > 0:
                out.append(np.array(piece.exterior.coords[:-1]))
    return out


def _trapezoids(vertices: np.ndarray) -> np.ndarray:
    """A convex polygon as vertical trapezoids, rows (xa, xb, lo_a, lo_b, hi_a, hi_b): the
    strip between consecutive vertex abscissae, bounded below and above by one edge each
    (read at two inner abscissae, where no vertical edge or vertex is in the way).
    Abscissae within 1e-12 of the polygon's width are one (a sliver of that width holds
    no more than that share of the area)."""
    v0 = np.asarray(vertices, dtype=float)
    v1 = np.roll(v0, -1, axis=0)
    left, right = np.minimum(v0[:, 0], v1[:, 0]), np.maximum(v0[:, 0], v1[:, 0])
    xs = np.unique(v0[:, 0])
    xs = xs[np.concatenate([[True], np.diff(xs) > 1e-12 * (xs[-1] - xs[0])])]
    rows = []
    for xa, xb in zip(xs[:-1], xs[1:], strict=True):
        ends = []
        for x in (xa + (xb - xa) / 3, xa + 2 * (xb - xa) / 3):
            m = (left < x) & (x < right)
            y = v0[m, 1] + (x - v0[m, 0]) * (v1[m, 1] - v0[m, 1]) / (v1[m, 0] - v0[m, 0])
            ends.append((y.min(), y.max()))
        (lo1, hi1), (lo2, hi2) = ends  # at 1/3 and 2/3: extend the lines to xa and xb
        rows.append((xa, xb, 2 * lo1 - lo2, 2 * lo2 - lo1, 2 * hi1 - hi2, 2 * hi2 - hi1))
    return np.array(rows)


def _reference(vertices, table: dict, p) -> tuple[np.ndarray, np.ndarray]:
    """[M, Lx, Ly, J] = int [1, x, y, 1/2 |q - p|^2] phi(q) dq over the polygon, and the
    reference's error estimate of each (scipy.integrate.cubature, REF_RTOL)."""
    phi = _phi(table)
    xa, xb, la, lb, ha, hb = np.concatenate(
        [_trapezoids(v) for v in _pieces(np.asarray(vertices, dtype=float), table)]
    ).T

    def f(st: np.ndarray) -> np.ndarray:  # (n, 2) points of the unit square -> (n, T, 4)
        s, t = st[:, :1], st[:, 1:]
        x = xa + s * (xb - xa)
        lo, hi = la + s * (lb - la), ha + s * (hb - ha)
        y = lo + t * (hi - lo)
        w = phi(x, y) * (xb - xa) * (hi - lo)
        return np.stack([w, w * x, w * y, 0.5 * w * ((x - p[0]) ** 2 + (y - p[1]) ** 2)], -1)

    res = scipy.integrate.cubature(f, [0.0, 0.0], [1.0, 1.0], rtol=REF_RTOL, atol=0.0)
    assert res.status == "converged"
    return res.estimate.sum(axis=0), res.error.sum(axis=0)


def _check_against_reference(vertices, p, table: dict, diam: float) -> None:
    """cell_metrics of the polygon with generator p against _reference:

    |M - M_ref| <= a M_ref + e_M,   |C - C_ref| <= c diam + e_C,   |J - J_ref| <= a J_ref + e_J

    with (a, c) the product's accuracy (_accuracy), e_M, e_J the reference's error estimates
    and e_C = (|e_L| + |C_ref| e_M) / M_ref their first-order effect on C = L / M."""
    v = np.asarray(vertices, dtype=float)
    cell = Cell(0, np.asarray(p, dtype=float), v, (-1,) * len(v), ())
    density = density_from_table(table)
    got = cell_metrics(cell, density)
    ref, err = _reference(v, table, p)
    a, c = _accuracy(table)
    mass, centroid, cost = ref[0], ref[1:3] / ref[0], ref[3]
    e_c = (np.hypot(err[1], err[2]) + np.linalg.norm(centroid) * err[0]) / mass
    assert not got.massless
    assert abs(got.mass - mass) <= a * mass + err[0], (got.mass, mass, err[0])
    assert np.linalg.norm(got.centroid - centroid) <= c * diam + e_c, (got.centroid, centroid)
    assert abs(got.cost - cost) <= a * cost + err[3], (got.cost, cost, err[3])


@pytest.fixture(scope="module")
def cells():
    region = unit_square()
    pos = random_positions(region, 12, 7)
    return region, all_cells(region, range(12), pos)


@pytest.mark.parametrize("name", sorted(DENSITIES))
def test_voronoi_cells_match_an_independent_reference(name: str, cells) -> None:
    """On 12 random Voronoi cells of the unit square, every density kind: mass, centroid
    (within 1e-6 diam) and J_i about the cell's own generator agree with the reference."""
    region, cs = cells
    for cell in cs:
        _check_against_reference(cell.vertices, cell.position, DENSITIES[name], region.diameter)


@pytest.mark.parametrize("shape", sorted(SHAPES))
@pytest.mark.parametrize("name", sorted(DENSITIES))
def test_shapes_match_an_independent_reference(name: str, shape: str) -> None:
    """A triangle, a convex pentagon and a thin cell, every density kind, J_i about a
    point off the centroid (the vertex mean moved by (0.03, -0.02))."""
    v = np.array(SHAPES[shape])
    p = v.mean(axis=0) + np.array([0.03, -0.02])
    _check_against_reference(v, p, DENSITIES[name], unit_square().diameter)


def test_coarse_fixed_grid_fails_the_line_density(cells) -> None:
    """The target needs adaptivity: a single 5x5 rule per fan triangle misses it."""
    region, cs = cells
    table = DENSITIES["line-paper"]
    density = density_from_table(table)
    worst = 0.0
    for cell in cs:
        v = cell.vertices
        tris = np.stack([np.repeat(v[:1], len(v) - 2, 0), v[1:-1], v[2:]], axis=1)
        tot = integrate._triangle_integrals(tris, density, 5).sum(axis=0)
        ref, _ = _reference(v, table, cell.position)
        worst = max(worst, float(np.linalg.norm(tot[1:3] / tot[0] - ref[1:3] / ref[0])))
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
