"""Event densities phi: S -> R+ (docs/algorithm.md section 1), vectorised over points.

Every density is called as ``phi(x, y)`` with arrays of coordinates [m] of one shape and
returns an array of that shape. ``density_from_table`` builds one from a scenario's
``[density]`` table and refuses unknown keys, wrong types and impossible values.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from agents.arrays import FloatArray
from agents.errors import DrhccError
from agents.values import choice, number, pair, positive


class DensityError(DrhccError, ValueError):
    """A density table that cannot be built (the message names the key)."""


class Density:
    """Base: a non-negative function of position. ``is_uniform`` allows closed forms."""

    is_uniform: bool = False

    def __call__(self, x: FloatArray, y: FloatArray) -> FloatArray:  # pragma: no cover
        raise NotImplementedError


@dataclass(frozen=True)
class Uniform(Density):
    """phi = w."""

    weight: float = 1.0
    is_uniform = True

    def __call__(self, x: FloatArray, y: FloatArray) -> FloatArray:
        return np.full(np.shape(x), self.weight)


@dataclass(frozen=True)
class Gaussian(Density):
    """phi = w exp(-k ((x-a)^2 + (y-b)^2)), k = 1/(2 s^2) [1/m^2]."""

    a: float
    b: float
    k: float
    weight: float = 1.0

    def __call__(self, x: FloatArray, y: FloatArray) -> FloatArray:
        return self.weight * np.exp(-self.k * ((x - self.a) ** 2 + (y - self.b) ** 2))


@dataclass(frozen=True)
class Mixture(Density):
    """phi = sum_c w_c exp(-1/2 (s-m_c)^T Sigma_c^-1 (s-m_c)) (unnormalised Gaussians)."""

    weights: tuple[float, ...]
    means: tuple[tuple[float, float], ...]
    inv_covs: tuple[tuple[float, float, float], ...]  # (Sxx^-1, Sxy^-1, Syy^-1)

    def __call__(self, x: FloatArray, y: FloatArray) -> FloatArray:
        out = np.zeros(np.shape(x))
        for w, (mx, my), (ixx, ixy, iyy) in zip(
            self.weights, self.means, self.inv_covs, strict=True
        ):
            dx, dy = x - mx, y - my
            out += w * np.exp(-0.5 * (ixx * dx * dx + 2 * ixy * dx * dy + iyy * dy * dy))
        return out


@dataclass(frozen=True)
class Line(Density):
    """phi = exp(-k (a x + b y + c)^2): a ridge along the line a x + b y + c = 0."""

    k: float
    a: float
    b: float
    c: float

    def __call__(self, x: FloatArray, y: FloatArray) -> FloatArray:
        z = self.a * x + self.b * y + self.c
        return np.exp(-self.k * z * z)


def smooth_ramp(z: FloatArray, sharpness: float) -> FloatArray:
    """SR_l(z) = z (arctan(l z)/pi + 1/2): ~0 for z < 0, ~z for z > 0."""
    return z * (np.arctan(sharpness * z) / np.pi + 0.5)


@dataclass(frozen=True)
class Disk(Density):
    """phi = exp(-k SR_l(a (x-xc)^2 + b (y-yc)^2 - r^2)): ~1 inside the ellipse, decays out."""

    k: float
    xc: float
    yc: float
    r: float
    a: float = 1.0
    b: float = 1.0
    sharpness: float = 50.0

    def __call__(self, x: FloatArray, y: FloatArray) -> FloatArray:
        z = self.a * (x - self.xc) ** 2 + self.b * (y - self.yc) ** 2 - self.r**2
        return np.exp(-self.k * smooth_ramp(z, self.sharpness))


@dataclass(frozen=True)
class Grid(Density):
    """Bilinear interpolation of a raster ``values[row=y][col=x]`` over [x0,x1]x[y0,y1].

    Outside the raster the nearest edge value holds.
    """

    values: FloatArray
    x0: float
    y0: float
    x1: float
    y1: float

    def __call__(self, x: FloatArray, y: FloatArray) -> FloatArray:
        ny, nx = self.values.shape
        fx = np.clip((np.asarray(x) - self.x0) / (self.x1 - self.x0) * (nx - 1), 0, nx - 1)
        fy = np.clip((np.asarray(y) - self.y0) / (self.y1 - self.y0) * (ny - 1), 0, ny - 1)
        i0 = np.minimum(fx.astype(int), nx - 2)
        j0 = np.minimum(fy.astype(int), ny - 2)
        tx, ty = fx - i0, fy - j0
        v = self.values
        return (
            (1 - tx) * (1 - ty) * v[j0, i0]
            + tx * (1 - ty) * v[j0, i0 + 1]
            + (1 - tx) * ty * v[j0 + 1, i0]
            + tx * ty * v[j0 + 1, i0 + 1]
        )


# --- building from a scenario table -------------------------------------------------

_KEYS: dict[str, dict[str, str]] = {
    # key -> expected type name ("num", "pair", "list", "matrix")
    "uniform": {"weight": "num"},
    "gaussian": {"center": "pair", "k": "num", "std": "num", "weight": "num"},
    "mixture": {"components": "list"},
    "line": {"k": "num", "a": "num", "b": "num", "c": "num"},
    "disk": {"k": "num", "center": "pair", "r": "num", "a": "num", "b": "num", "sharpness": "num"},
    "grid": {"values": "matrix", "bounds": "list"},
}


def _num(table: Mapping[str, Any], key: str, where: str, default: float | None = None) -> float:
    """The finite number table[key], or ``default`` if it is absent (None: required)."""
    if key not in table:
        if default is None:
            raise DensityError(f"{where}.{key}: missing (give {key} = <number>)")
        return default
    return number(table[key], f"{where}.{key}", DensityError)


def _positive(
    table: Mapping[str, Any], key: str, where: str, default: float | None = None
) -> float:
    """The positive finite number table[key], or ``default`` if it is absent."""
    if key not in table and default is not None:
        return default
    return positive(_num(table, key, where), f"{where}.{key}", DensityError)


def _pair(table: Mapping[str, Any], key: str, where: str) -> tuple[float, float]:
    return pair(table.get(key), f"{where}.{key}", DensityError)


def _check_keys(table: Mapping[str, Any], allowed: set[str], where: str) -> None:
    for key in table:
        if key not in allowed:
            raise DensityError(
                f"{where}.{key} is not a known key (known: {', '.join(sorted(allowed))})"
            )


def density_from_table(
    table: Mapping[str, Any], bbox: tuple[float, float, float, float] | None = None
) -> Density:
    """Build a density from ``{"kind": ..., params...}``; bbox is the region's for grids."""
    where = "density"
    kind = choice(table.get("kind"), "density.kind", DensityError, tuple(_KEYS), "density")
    _check_keys(table, set(_KEYS[kind]) | {"kind"}, where)
    if kind == "uniform":
        return Uniform(_positive(table, "weight", where, 1.0))
    if kind == "gaussian":
        a, b = _pair(table, "center", where)
        if ("k" in table) == ("std" in table):
            raise DensityError("density: give exactly one of k (paper form) or std [m]")
        k = (
            _positive(table, "k", where)
            if "k" in table
            else 0.5 / _positive(table, "std", where) ** 2
        )
        return Gaussian(a, b, k, _positive(table, "weight", where, 1.0))
    if kind == "mixture":
        comps = table.get("components")
        if not isinstance(comps, list) or not comps:
            raise DensityError("density.components must be a non-empty list of tables")
        ws, ms, ics = [], [], []
        for n, comp in enumerate(comps):
            cw = f"density.components[{n}]"
            if not isinstance(comp, dict):
                raise DensityError(f"{cw} must be a table with weight, mean, cov")
            _check_keys(comp, {"weight", "mean", "cov"}, cw)
            ws.append(_positive(comp, "weight", cw, 1.0))
            ms.append(_pair(comp, "mean", cw))
            cov = np.asarray(comp.get("cov", None), dtype=float) if "cov" in comp else None
            if cov is None or cov.shape != (2, 2) or not np.all(np.isfinite(cov)):
                raise DensityError(f"{cw}.cov must be a finite 2x2 matrix [[sxx, sxy], [sxy, syy]]")
            if abs(cov[0, 1] - cov[1, 0]) > 1e-12 or np.any(np.linalg.eigvalsh(cov) <= 0):
                raise DensityError(f"{cw}.cov must be symmetric positive definite")
            inv = np.linalg.inv(cov)
            ics.append((float(inv[0, 0]), float(inv[0, 1]), float(inv[1, 1])))
        return Mixture(tuple(ws), tuple(ms), tuple(ics))
    if kind == "line":
        a, b = _num(table, "a", where, 1.0), _num(table, "b", where, -1.0)
        if a == 0 and b == 0:
            raise DensityError("density: a and b of a line cannot both be zero")
        return Line(_positive(table, "k", where), a, b, _num(table, "c", where, 0.0))
    if kind == "disk":
        xc, yc = _pair(table, "center", where)
        return Disk(
            k=_positive(table, "k", where),
            xc=xc,
            yc=yc,
            r=_positive(table, "r", where),
            a=_positive(table, "a", where, 1.0),
            b=_positive(table, "b", where, 1.0),
            sharpness=_positive(table, "sharpness", where, 50.0),
        )
    # grid
    values = np.asarray(table.get("values", []), dtype=float)
    if values.ndim != 2 or min(values.shape) < 2:
        raise DensityError("density.values must be a matrix (list of rows) of at least 2x2")
    if not np.all(np.isfinite(values)) or np.any(values < 0):
        raise DensityError("density.values must be finite and non-negative")
    bounds = table.get("bounds", list(bbox) if bbox else None)
    if bounds is None or len(bounds) != 4 or not all(np.isfinite(bounds)):
        raise DensityError("density.bounds must be [xmin, ymin, xmax, ymax]")
    x0, y0, x1, y1 = (float(c) for c in bounds)
    if not (x1 > x0 and y1 > y0):
        raise DensityError("density.bounds must have xmax > xmin and ymax > ymin")
    values.setflags(write=False)
    return Grid(values, x0, y0, x1, y1)
