"""The mission space: validation and half-plane form."""

import numpy as np
import pytest

from agents.geometry.region import ConvexRegion, RegionError


def test_half_planes_contain_exactly_the_polygon() -> None:
    """A p <= b holds inside the square and fails just outside each edge."""
    r = ConvexRegion.box(0, 0, 2, 1)
    assert r.contains(np.array([[1.0, 0.5], [0.0, 0.0], [2.0, 1.0]])).all()
    outside = np.array([[-1e-3, 0.5], [2.001, 0.5], [1.0, -1e-3], [1.0, 1.001]])
    assert not r.contains(outside, tol=0.0).any()
    assert r.area == pytest.approx(2.0)
    assert r.diameter == pytest.approx(np.sqrt(5.0))


def test_clockwise_input_is_reversed() -> None:
    """Clockwise vertices give the same region, counter-clockwise."""
    r = ConvexRegion.from_vertices([[0, 0], [0, 1], [1, 1], [1, 0]])
    assert r.area > 0


@pytest.mark.parametrize(
    ("vertices", "fragment"),
    [
        ([[0, 0], [1, 0]], "at least 3"),
        ([[0, 0], [1, 1], [2, 2]], "zero area"),
        ([[0, 0], [2, 0], [1, 0.5], [2, 2], [0, 2]], "not convex"),
        ([[np.cos(a), np.sin(a)] for a in np.radians([0, 144, 288, 72, 216])], "self-intersecting"),
        ([[0, 0], [1, float("nan")], [0, 1]], "non-finite"),
        ([[0, 0], [1, float("inf")], [0, 1]], "non-finite"),
    ],
)
def test_bad_polygons_are_refused_with_reason(vertices: list, fragment: str) -> None:
    """Each invalid polygon raises RegionError saying which rule it breaks."""
    with pytest.raises(RegionError, match=fragment):
        ConvexRegion.from_vertices(vertices)
