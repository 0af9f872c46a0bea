"""Shared builders for tests, named after their shape."""

from __future__ import annotations

import numpy as np

from agents.geometry.region import ConvexRegion


def unit_square() -> ConvexRegion:
    return ConvexRegion.box(0.0, 0.0, 1.0, 1.0)


def hexagon(radius: float = 1.0) -> ConvexRegion:
    ang = np.arange(6) * np.pi / 3
    return ConvexRegion.from_vertices(np.column_stack([radius * np.cos(ang), radius * np.sin(ang)]))


def random_positions(region: ConvexRegion, n: int, seed: int) -> np.ndarray:
    """n distinct points inside the region (rejection sampling in its bounding box)."""
    rng = np.random.default_rng(seed)
    lo, hi = region.vertices.min(axis=0), region.vertices.max(axis=0)
    out: list[np.ndarray] = []
    while len(out) < n:
        p = rng.uniform(lo, hi)
        if region.contains(p[None, :], tol=-1e-6)[0]:
            out.append(p)
    return np.array(out)
