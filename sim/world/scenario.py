"""Scenario files: one TOML file says where, what, who and how (docs/algorithm.md sections 1, 3, 8).

A scenario is a bundled name (``drhcc scenarios`` lists them; the files live in
``sim/scenarios/<name>.toml``) or the path of a ``.toml`` file. Every key is checked before
anything runs; a wrong key, type or value is refused with a one-line ``ScenarioError`` that
names the key, says what is wrong and how to fix it.

Format (lengths in [m], times in [s])::

    name = "paper-gaussian-20"     # optional, defaults to the file's stem
    description = "Fig. 2: ..."    # optional, one line

    [region]                       # required: exactly one of
    vertices = [[0, 0], [1, 0], [1, 1], [0, 1]]   # a convex polygon (counter-clockwise) [m]
    # box = [0, 0, 1, 1]                          # [xmin, ymin, xmax, ymax] [m]

    [density]                      # required; kind and its parameters:
    kind = "gaussian"              #   uniform:  weight
    center = [0.8, 0.8]            #   gaussian: center, k [1/m^2] (paper form) or std [m], weight
    k = 1.0                        #   mixture:  components = [{weight, mean, cov}, ...]
                                   #   line:     k, a, b, c      (exp(-k (a x + b y + c)^2))
                                   #   disk:     k, center, r, a, b, sharpness
                                   #   grid:     values (rows along y), bounds (default: bbox)

    [robots]                       # required: either random positions ...
    count = 20                     #   number of robots (>= 1)
    seed = 1                       #   numpy default_rng(seed), uniform in the region
    # positions = [[0.1, 0.2], ...]  # ... or explicit start points [m] (count optional)
    # ids = [0, 1, ...]            # optional unique non-negative ints, default 0..n-1
    # radius = 0.03                # every robot's body radius r [m] (default 0: points);
                                   #   starts >= 2 r apart, r below S's inradius

    [controller]                   # optional; defaults are agents.control.params.ControllerParams
    kind = "drhcc"                 # drhcc | crhcc | lloyd | lqr
    xi = 1.0                       # coupling and centroid weight [1/s]
    eta = 0.01                     # input weight [s]
    sigma = 1.0                    # terminal weight [1]
    kappa = inf                    # compatibility constant [1/s^2]; inf drops the constraint
    eps = inf                      # terminal level [m^2]; inf drops the terminal set
    u_max = 1.0                    # input box |u|_inf <= u_max [m/s]
    lloyd_gain = 10.0              # k_p of the Lloyd law [1/s]
    qp_form = "sparse"             # sparse | dense
    safety = "auto"                # bvc | none | auto (bvc with a radius, else none)

    [timing]                       # optional
    dt = 0.01                      # integration step [s]
    horizon = 10                   # N >= 2 steps
    update_every = 1               # m steps between updates, 1 <= m < N
    duration = 1.0                 # simulated time [s]

    [stop]                         # optional
    residual_tol = 1e-3            # stop when max_i |p_i - C_i| < residual_tol * diam(S)

Rules: integers are accepted where a number is expected, booleans never; ``horizon``,
``update_every``, ``count``, ``seed`` and ``ids`` must be integers. No number may be nan,
and only ``controller.kappa`` and ``controller.eps`` may be ``inf``. All weights, ``dt``,
``duration`` and ``residual_tol`` must be positive. Random starts are drawn by rejection
sampling in the region's bounding box, at least 1e-3 * diam(S) apart; explicit starts must
lie in the region and no two may be closer than 1e-9 * diam(S).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from agents.arrays import FloatArray
from agents.control.params import ControllerParams, ParamsError
from agents.errors import DrhccError
from agents.geometry.density import Density, DensityError, density_from_table
from agents.geometry.region import ConvexRegion, RegionError
from agents.tomlfiles import bundled_descriptions, load_toml
from agents.values import integer, one_line, pair, positive
from agents.values import is_int as _is_int
from agents.values import is_number as _is_number
from agents.values import type_name as _type

#: random starts keep at least this separation [diam(S)]
RANDOM_SEPARATION = 1e-3
#: explicit starts closer than this [diam(S)] count as the same point
SAME_POINT = 1e-9
#: candidates drawn per robot before rejection sampling gives up
MAX_DRAWS_PER_ROBOT = 10_000

#: the controller parameters that the file keeps in [timing]; the rest are in [controller]
_TIMING_PARAMS = ("dt", "horizon", "update_every")
_TABLES: dict[str, tuple[str, ...]] = {
    "region": ("vertices", "box"),
    "robots": ("count", "seed", "positions", "ids", "radius"),
    "controller": tuple(
        f.name for f in fields(ControllerParams) if f.name not in (*_TIMING_PARAMS, "radius")
    ),
    "timing": (*_TIMING_PARAMS, "duration"),
    "stop": ("residual_tol",),
}
_TOP_KEYS = (
    "name",
    "description",
    "region",
    "density",
    "robots",
    "controller",
    "timing",
    "stop",
    "faults",
)
_REQUIRED = ("region", "density", "robots")
DEFAULT_DURATION = 1.0  # [s]
DEFAULT_RESIDUAL_TOL = 1e-3  # [diam(S)]


class ScenarioError(DrhccError, ValueError):
    """A scenario that cannot be run; the one-line message names the key and the fix."""

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(message.split()))


@dataclass(frozen=True, eq=False)
class Scenario:
    """A validated scenario, ready to run.

    ``positions`` (n,2) [m] is read-only; ``ids`` are the robots' ids in the same order.
    ``duration`` [s] is the simulated time; the run stops early once
    ``max_i |p_i - C_i| < residual_tol * region.diameter``. ``density_table`` is the
    ``[density]`` table exactly as given and ``table`` the whole parsed file (metadata).
    ``source`` is the bundled name or the file path. (``eq=False``: arrays inside, so
    scenarios compare by identity.)
    """

    name: str
    description: str
    region: ConvexRegion
    density: Density
    density_table: dict[str, Any]
    ids: tuple[int, ...]
    positions: FloatArray
    params: ControllerParams
    duration: float
    residual_tol: float
    source: str
    table: dict[str, Any]


# --- public API -----------------------------------------------------------------------


def bundled_scenarios() -> list[tuple[str, str]]:
    """(name, one-line description) of every bundled scenario, sorted by name."""
    return bundled_descriptions("sim.scenarios")


def load_scenario(
    name_or_path: str,
    *,
    controller: str | None = None,
    duration: float | None = None,
    safety: str | None = None,
) -> Scenario:
    """Load a bundled scenario by name, or a ``.toml`` file by path, and validate it.

    ``controller`` overrides ``controller.kind``, ``safety`` ``controller.safety`` and
    ``duration`` [s] ``timing.duration``. All are validated like the file's own values.
    """
    table, source = load_toml(name_or_path, "sim.scenarios", "scenario", "scenario", ScenarioError)
    if controller is not None:
        table = _with(table, "controller", "kind", controller)
    if safety is not None:
        table = _with(table, "controller", "safety", safety)
    if duration is not None:
        table = _with(table, "timing", "duration", duration)
    return scenario_from_table(table, source)


def scenario_from_table(table: dict[str, Any], source: str) -> Scenario:
    """Validate a parsed scenario table (see the module docstring) and build the Scenario."""
    _check_keys(table, _TOP_KEYS, "", "table or key")
    for key in _REQUIRED:
        if key not in table:
            raise ScenarioError(f"{key}: missing required table (add a [{key}] table)")
    for key in ("region", "density", "robots", "controller", "timing", "stop"):
        if key in table and not isinstance(table[key], dict):
            raise ScenarioError(
                f"{key}: must be a table, got {_type(table[key])} (write it as [{key}])"
            )
    for key, known in _TABLES.items():
        _check_keys(table.get(key, {}), known, key + ".", "key")

    name = _string(table, "name", Path(source).stem)
    if not name:
        raise ScenarioError("name: must not be empty (give the scenario a name)")
    description = _string(table, "description", "")
    region = _region(table["region"])
    density_table = table["density"]
    try:
        density = density_from_table(density_table, _bbox(region))
    except DensityError as exc:
        raise ScenarioError(str(exc)) from None
    params = _params(table.get("controller", {}), table.get("timing", {}), table["robots"])
    timing = table.get("timing", {})
    duration = _number(timing, "timing.duration", DEFAULT_DURATION)
    if duration < params.dt:
        raise ScenarioError(
            f"timing.duration: {duration} s is shorter than one step dt = {params.dt} s "
            "(make duration >= dt)"
        )
    residual_tol = _number(table.get("stop", {}), "stop.residual_tol", DEFAULT_RESIDUAL_TOL)
    ids, positions = _robots(table["robots"], region, params.radius)
    return Scenario(
        name=name,
        description=description,
        region=region,
        density=density,
        density_table=density_table,
        ids=ids,
        positions=positions,
        params=params,
        duration=duration,
        residual_tol=residual_tol,
        source=source,
        table=table,
    )


# --- sections ---------------------------------------------------------------------------


def _region(t: Mapping[str, Any]) -> ConvexRegion:
    """[region]: exactly one of vertices (convex polygon) or box."""
    if ("vertices" in t) == ("box" in t):
        raise ScenarioError(
            "region: give exactly one of vertices = [[x, y], ...] or box = [xmin, ymin, xmax, ymax]"
        )
    try:
        if "vertices" in t:
            v = _points(t["vertices"], "region.vertices")
            return ConvexRegion.from_vertices(v)
        box = t["box"]
        if not isinstance(box, list) or len(box) != 4 or not all(_is_number(c) for c in box):
            raise ScenarioError(
                f"region.box: must be 4 numbers [xmin, ymin, xmax, ymax], got {box!r}"
            )
        xmin, ymin, xmax, ymax = (float(c) for c in box)
        if not all(math.isfinite(c) for c in (xmin, ymin, xmax, ymax)):
            raise ScenarioError(f"region.box: must be finite, got {box!r} (use finite bounds)")
        if not (xmax > xmin and ymax > ymin):
            raise ScenarioError(
                f"region.box: {box!r} has xmax <= xmin or ymax <= ymin "
                "(write it as [xmin, ymin, xmax, ymax])"
            )
        return ConvexRegion.box(xmin, ymin, xmax, ymax)
    except RegionError as exc:
        raise ScenarioError(f"region: {exc}") from None


def _params(
    ctrl: Mapping[str, Any], timing: Mapping[str, Any], robots: Mapping[str, Any]
) -> ControllerParams:
    """[controller], [timing] and robots.radius over the defaults of ControllerParams (its
    rules; the messages name each key by its table)."""
    raw = {**ctrl, **{k: v for k, v in timing.items() if k in _TIMING_PARAMS}}
    if "radius" in robots:
        raw["radius"] = robots["radius"]
    where = {k: "controller." for k in raw}
    where.update({k: "timing." for k in _TIMING_PARAMS}, radius="robots.")
    try:
        return ControllerParams.from_mapping(raw, where)
    except ParamsError as exc:
        raise ScenarioError(str(exc)) from None


def _robots(
    t: Mapping[str, Any], region: ConvexRegion, radius: float
) -> tuple[tuple[int, ...], FloatArray]:
    """[robots]: ids and (n,2) read-only start positions [m] of robots of ``radius`` [m]."""
    count = _integer(t, "robots.count", None) if "count" in t else None
    if count is not None and count < 1:
        raise ScenarioError(f"robots.count: must be at least 1, got {count} (set count >= 1)")
    diam = region.diameter
    if radius > 0 and radius >= region.inradius:
        raise ScenarioError(
            f"robots.radius: {radius:g} m does not fit the region (its largest disc has "
            f"radius {region.inradius:g} m; make the robots smaller)"
        )
    if "positions" in t:
        if "seed" in t:
            raise ScenarioError(
                "robots.seed: only used to draw random positions, but robots.positions is "
                "given (remove one of them)"
            )
        positions = _points(t["positions"], "robots.positions")
        if count is not None and count != len(positions):
            raise ScenarioError(
                f"robots.count: is {count} but robots.positions lists {len(positions)} "
                "(make them agree or drop count)"
            )
        _check_inside(positions, region)
        _check_apart(positions, SAME_POINT * diam)
        _check_bodies_apart(positions, radius)
    else:
        if count is None:
            raise ScenarioError(
                "robots: give count = <n> and seed = <int>, or positions = [[x, y], ...]"
            )
        if "seed" not in t:
            raise ScenarioError(
                "robots.seed: missing (random positions need seed = <int> to be repeatable)"
            )
        seed = _integer(t, "robots.seed", None)
        if seed < 0:
            raise ScenarioError(f"robots.seed: must be non-negative, got {seed} (use seed >= 0)")
        positions = random_positions(region, count, seed, 2.0 * radius)
    n = len(positions)
    if "ids" in t:
        ids = _ids(t["ids"], n)
    else:
        ids = tuple(range(n))
    positions.setflags(write=False)
    return ids, positions


def random_positions(region: ConvexRegion, count: int, seed: int, apart: float = 0.0) -> FloatArray:
    """``count`` points [m] uniform in the region, >= 1e-3 diam(S) and ``apart`` [m] apart.

    Rejection sampling in the bounding box with ``numpy.random.default_rng(seed)``: a
    candidate is kept if it lies in the region and far enough from those kept before.
    """
    rng = np.random.default_rng(seed)
    lo = region.vertices.min(axis=0)
    hi = region.vertices.max(axis=0)
    min_d2 = max(RANDOM_SEPARATION * region.diameter, apart) ** 2
    kept: list[FloatArray] = []
    for _ in range(MAX_DRAWS_PER_ROBOT * count):
        p = rng.uniform(lo, hi)
        if not region.contains(p, tol=0.0):
            continue
        if kept and float(np.min(np.sum((np.asarray(kept) - p) ** 2, axis=1))) < min_d2:
            continue
        kept.append(p)
        if len(kept) == count:
            return np.array(kept, dtype=float)
    raise ScenarioError(
        f"robots.count: could not place {count} robots at least "
        f"{max(RANDOM_SEPARATION * region.diameter, apart):g} m apart (lower count or radius)"
    )


# --- checks -----------------------------------------------------------------------------


def _check_inside(positions: FloatArray, region: ConvexRegion) -> None:
    outside = ~region.contains(positions, tol=SAME_POINT * region.diameter)
    if np.any(outside):
        i = int(np.argmax(outside))
        x, y = positions[i]
        raise ScenarioError(
            f"robots.positions[{i}]: ({x:g}, {y:g}) is outside the region "
            "(move it inside the region)"
        )


def _check_apart(positions: FloatArray, min_distance: float) -> None:
    if len(positions) < 2:
        return
    pairs = cKDTree(positions).query_pairs(min_distance)
    if pairs:
        i, j = min(pairs)
        x, y = positions[i]
        raise ScenarioError(
            f"robots.positions[{i}] and robots.positions[{j}]: both at ({x:g}, {y:g}) "
            f"(closer than {SAME_POINT:g} * diameter; every robot needs its own start point)"
        )


def _check_bodies_apart(positions: FloatArray, radius: float) -> None:
    """Robots of radius r [m] start at least 2 r apart (their bodies do not overlap)."""
    if radius <= 0 or len(positions) < 2:
        return
    pairs = cKDTree(positions).query_pairs(2.0 * radius)
    if pairs:
        i, j = min(pairs)
        gap = float(np.linalg.norm(positions[i] - positions[j]))
        raise ScenarioError(
            f"robots.positions[{i}] and robots.positions[{j}]: {gap:g} m apart, closer than "
            f"2 * robots.radius = {2 * radius:g} m (their bodies overlap; move them apart)"
        )


def _ids(value: Any, n: int) -> tuple[int, ...]:
    if not isinstance(value, list) or not all(_is_int(v) for v in value):
        raise ScenarioError(f"robots.ids: must be a list of integers, got {value!r}")
    if len(value) != n:
        raise ScenarioError(
            f"robots.ids: lists {len(value)} ids for {n} robots (give one id per robot)"
        )
    seen: dict[int, int] = {}
    for k, v in enumerate(value):
        if v < 0:
            raise ScenarioError(f"robots.ids[{k}]: must be non-negative, got {v} (use ids >= 0)")
        if v in seen:
            raise ScenarioError(
                f"robots.ids: id {v} appears twice (at [{seen[v]}] and [{k}]) (ids must be unique)"
            )
        seen[v] = k
    return tuple(int(v) for v in value)


def _check_keys(t: Mapping[str, Any], known: tuple[str, ...], prefix: str, what: str) -> None:
    for key in t:
        if key not in known:
            raise ScenarioError(
                f"{prefix}{key}: unknown {what} (known: {', '.join(sorted(known))})"
            )


# --- typed getters ----------------------------------------------------------------------


def _leaf(key: str) -> str:
    return key.rsplit(".", 1)[-1]


def _number(t: Mapping[str, Any], key: str, default: float) -> float:
    """A positive finite number [unit of the key]; ``key`` is the dotted name for messages."""
    return positive(
        t.get(_leaf(key), default),
        key,
        ScenarioError,
        inf_hint="only controller.kappa and controller.eps may be inf",
    )


def _integer(t: Mapping[str, Any], key: str, default: int | None) -> int:
    return integer(t.get(_leaf(key), default), key, ScenarioError)


def _string(t: Mapping[str, Any], key: str, default: str) -> str:
    return one_line(t.get(key, default), key, ScenarioError)


def _points(value: Any, key: str) -> FloatArray:
    """A list of [x, y] pairs of finite numbers [m] as an (n,2) array."""
    if not isinstance(value, list) or not value:
        raise ScenarioError(f"{key}: must be a non-empty list of [x, y] pairs, got {value!r}")
    return np.array([pair(p, f"{key}[{i}]", ScenarioError) for i, p in enumerate(value)])


# --- helpers ----------------------------------------------------------------------------


def _bbox(region: ConvexRegion) -> tuple[float, float, float, float]:
    lo = region.vertices.min(axis=0)
    hi = region.vertices.max(axis=0)
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def _with(table: dict[str, Any], section: str, key: str, value: Any) -> dict[str, Any]:
    """A shallow copy of ``table`` with ``[section].key = value``."""
    out = dict(table)
    sub = out.get(section, {})
    out[section] = {**sub, key: value} if isinstance(sub, dict) else sub
    return out
