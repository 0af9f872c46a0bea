"""Foxglove channels: the SDK's protobuf messages, so a recording draws itself.

A run's ``run.mcap`` carries, next to the msgpack world channels, Foxglove channels
built from ``foxglove.messages`` of Foxglove's maintained SDK (``foxglove-sdk``), which
owns the message types and their schemas; each is recorded protobuf-encoded
(``msg.encode()``) under the SDK's own schema (``Type.get_schema()``: name, encoding
``protobuf``, a FileDescriptorSet) by the project's own writer
(:meth:`sim.record.recording.Recorder.write_protobuf`; docs/architecture.md,
"Recording"):

- ``drhcc/<swarm>/foxglove/scene``: one ``foxglove.SceneUpdate`` per scene update. In
  Foxglove's 3D panel (fixed frame ``world``) per robot a sphere at its position, its
  Voronoi cell as a closed line, a small cube at the cell's centroid, its planned
  trajectory as a line strip and its id; plus the region's boundary.
- ``drhcc/<swarm>/foxglove/density``: one ``foxglove.Grid`` of the density phi over the
  region's bounding box (a ``float32`` field ``phi``), once per recording.
- ``drhcc/<swarm>/foxglove/log``: ``foxglove.Log`` of arrivals, removals, faults and
  token changes.
- ``drhcc/<swarm>/foxglove/metrics``: JSON (schema ``drhcc.Metrics``) with the
  residual, J and H* of every update, for Foxglove's plots (the SDK has no fitting type).

Non-finite positions, centroids or cell vertices (a robot unknown at this update) are
left out of the scene rather than written.
"""

from __future__ import annotations

import colorsys
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from foxglove.messages import (
    Color,
    CubePrimitive,
    Grid,
    KeyValuePair,
    LinePrimitive,
    LinePrimitiveLineType,
    Log,
    LogLevel,
    PackedElementField,
    PackedElementFieldNumericType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneEntityDeletion,
    SceneEntityDeletionType,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector2,
    Vector3,
)

from sim.record.recording import JSON, PROTOBUF, Recorder, json_schema_data
from sim.world.records import StepRecord

__all__ = [
    "FRAME_ID",
    "LOG_LEVELS",
    "METRICS_SCHEMA",
    "scene_topic",
    "foxglove_channels",
    "swarm_of",
    "scene_update",
    "density_grid",
    "log_message",
    "metrics_message",
    "write_foxglove",
    "write_density",
    "write_log",
    "write_metrics",
]

FRAME_ID = "world"
"""Frame of every entity: the mission space's coordinates [m], z = 0."""

LOG_LEVELS = (
    LogLevel.Unknown,
    LogLevel.Debug,
    LogLevel.Info,
    LogLevel.Warning,
    LogLevel.Error,
    LogLevel.Fatal,
)
"""``foxglove.LogLevel`` by number, 0 UNKNOWN .. 5 FATAL (2 INFO)."""
LOG_INFO = 2

ROBOT_SIZE = 0.02
"""Sphere diameter of a robot, as a fraction of the scene's extent [1]."""
LINE_PX = 2.0
"""Cell outline thickness [px] (scale invariant)."""
PLAN_PX = 1.0
"""Planned trajectory thickness [px] (scale invariant)."""
FONT_PX = 12.0
"""Robot label size [px] (scale invariant)."""
DENSITY_CELLS = 64
"""Columns and rows of the density grid [1]."""

METRICS_SCHEMA: dict[str, Any] = {
    "title": "drhcc.Metrics",
    "description": "Coverage metrics of one update",
    "type": "object",
    "properties": {
        "k": {"type": "integer", "minimum": 0},
        "t": {"type": "number"},
        "residual": {"type": "number"},
        "J": {"type": "number"},
        "H_star": {"type": ["number", "null"]},
        "min_separation": {"type": ["number", "null"]},
        "collisions": {"type": "integer", "minimum": 0},
    },
    "required": ["k", "t", "residual", "J", "H_star", "min_separation", "collisions"],
}
"""JSON Schema of the ``foxglove/metrics`` channel."""
_METRICS_NAME = "drhcc.Metrics"

_SCENE_SCHEMA = SceneUpdate.get_schema()
_LOG_SCHEMA = Log.get_schema()
_GRID_SCHEMA = Grid.get_schema()
_IDENTITY = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)

# -- messages --------------------------------------------------------------------------


def _ns(t: float) -> int:
    if not (math.isfinite(t) and t >= 0.0):
        raise ValueError(f"time must be finite and >= 0 [s], got {t}")
    return int(round(t * 1e9))


def _time(t: float) -> Timestamp:
    ns = _ns(t)
    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _pose(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=float(x), y=float(y), z=float(z)), orientation=_IDENTITY)


def _rgba(r: float, g: float, b: float, a: float = 1.0) -> Color:
    return Color(r=float(r), g=float(g), b=float(b), a=float(a))


def robot_color(robot_id: int, alpha: float = 1.0) -> Color:
    """A stable colour per robot id: hues spread by the golden ratio."""
    hue = (robot_id * 0.618033988749895) % 1.0
    r, g, b = colorsys.hsv_to_rgb(hue, 0.75, 0.9)
    return _rgba(r, g, b, alpha)


def _line(
    points: np.ndarray,
    color: Color,
    kind: LinePrimitiveLineType = LinePrimitiveLineType.LineLoop,
    thickness: float = LINE_PX,
) -> LinePrimitive:
    return LinePrimitive(
        type=kind,
        pose=_pose(),
        thickness=thickness,
        scale_invariant=True,
        points=[Point3(x=x, y=y, z=0.0) for x, y in points.tolist()],
        color=color,
    )


def _finite_rows(points: Any) -> np.ndarray:
    """(K, 2) float array of ``points``; empty if any coordinate is non-finite."""
    a = np.asarray(points, dtype=float).reshape(-1, 2)
    return a if np.isfinite(a).all() else np.zeros((0, 2))


def _extent(rec: StepRecord, region: np.ndarray | None) -> float:
    """The largest side of the bounding box of everything drawn [m] (1 if degenerate)."""
    parts = [_finite_rows(rec.positions), *(_finite_rows(c) for c in rec.cells)]
    if region is not None:
        parts.append(_finite_rows(region))
    pts = np.concatenate(parts) if parts else np.zeros((0, 2))
    if len(pts) == 0:
        return 1.0
    side = float(np.max(np.ptp(pts, axis=0)))
    return side if side > 0.0 else 1.0


def scene_update(
    rec: StepRecord,
    ids: Sequence[int],
    *,
    region: np.ndarray | None = None,
    robot_size: float | None = None,
    dt: float | None = None,
) -> SceneUpdate:
    """The ``foxglove.SceneUpdate`` of one update.

    One entity per robot, id ``robot/<id>``: a sphere at its position, its cell as a
    ``LINE_LOOP`` (the first vertex not repeated), a cube at its centroid (half the
    sphere's size), a text label and, given ``dt``, its planned trajectory as a
    ``LINE_STRIP`` from the position (plans are velocities held ``dt`` each); its
    neighbours as entity metadata. Every update first deletes all earlier entities, so
    a robot that left the swarm disappears. All at z = 0 in frame ``world``,
    timestamped with the update's sim time ``rec.t`` [s].

    :param ids: robot ids, one per row of ``rec.positions``.
    :param region: (K, 2) region vertices [m]; drawn as entity ``region`` if given.
    :param robot_size: sphere diameter [m]; default ``ROBOT_SIZE`` times the scene's
        extent.
    :param dt: the plans' step [s]; no trajectories if None.
    """
    ids = [int(i) for i in ids]
    if len(ids) != len(rec.positions):
        raise ValueError(f"{len(ids)} ids for {len(rec.positions)} positions")
    size = robot_size if robot_size is not None else ROBOT_SIZE * _extent(rec, region)
    stamp = _time(rec.t)
    entities: list[SceneEntity] = []
    if region is not None:
        entities.append(
            SceneEntity(
                timestamp=stamp,
                frame_id=FRAME_ID,
                id="region",
                lines=[_line(_finite_rows(region), _rgba(0.2, 0.2, 0.2))],
            )
        )
    for n, rid in enumerate(ids):
        entities.append(_robot_entity(rec, n, rid, size, stamp, dt))
    return SceneUpdate(
        deletions=[SceneEntityDeletion(timestamp=stamp, type=SceneEntityDeletionType.All, id="")],
        entities=entities,
    )


def _robot_entity(
    rec: StepRecord, n: int, rid: int, size: float, stamp: Timestamp, dt: float | None
) -> SceneEntity:
    """Entity ``robot/<rid>`` of row ``n`` of ``rec`` (see :func:`scene_update`): its
    sphere and label, its cell, its plan (given ``dt`` [s]) and its centroid's cube,
    each left out where it is unknown; ``size`` [m] is the sphere's diameter."""
    color = robot_color(rid)
    nbrs = rec.neighbours[n] if n < len(rec.neighbours) else ()
    pos = _finite_rows(rec.positions[n])
    spheres, texts = _marker(pos, rid, size, color)
    lines, cubes = [], []
    if n < len(rec.cells):
        cell = _finite_rows(rec.cells[n])
        if len(cell) >= 2:
            lines.append(_line(cell, color))
    if dt is not None and rec.plans is not None and n < len(rec.plans) and len(pos):
        path = _plan_path(pos, rec.plans[n], dt)
        if len(path) >= 2:
            lines.append(
                _line(path, robot_color(rid, 0.8), LinePrimitiveLineType.LineStrip, PLAN_PX)
            )
    if n < len(rec.centroids):
        cen = _finite_rows(rec.centroids[n])
        if len(cen):
            cubes.append(
                CubePrimitive(
                    pose=_pose(*cen[0].tolist()),
                    size=Vector3(x=0.5 * size, y=0.5 * size, z=0.5 * size),
                    color=robot_color(rid, alpha=0.6),
                )
            )
    return SceneEntity(
        timestamp=stamp,
        frame_id=FRAME_ID,
        id=f"robot/{rid}",
        metadata=[
            KeyValuePair(key="id", value=str(rid)),
            KeyValuePair(key="neighbours", value=str(list(nbrs))),
        ],
        spheres=spheres,
        lines=lines,
        cubes=cubes,
        texts=texts,
    )


def _marker(
    pos: np.ndarray, rid: int, size: float, color: Color
) -> tuple[list[SpherePrimitive], list[TextPrimitive]]:
    """Robot ``rid``'s sphere of diameter ``size`` [m] at ``pos`` (a (1, 2) row [m]) and
    its id as a label ``size`` above it; neither if ``pos`` is empty (unknown)."""
    if not len(pos):
        return [], []
    x, y = pos[0].tolist()
    sphere = SpherePrimitive(pose=_pose(x, y), size=Vector3(x=size, y=size, z=size), color=color)
    label = TextPrimitive(
        pose=_pose(x, y + size),
        billboard=True,
        font_size=FONT_PX,
        scale_invariant=True,
        color=_rgba(0.0, 0.0, 0.0),
        text=str(rid),
    )
    return [sphere], [label]


def _plan_path(pos: np.ndarray, plan: Any, dt: float) -> np.ndarray:
    """The planned trajectory from ``pos`` (a (1, 2) row [m]): ``pos``, then
    pos + (u_0 + ... + u_j) dt after step j, the plan's velocities u_i [m/s] each held
    ``dt`` [s]; empty if any point is non-finite."""
    path = pos[0] + np.cumsum(np.asarray(plan, dtype=float) * dt, axis=0)
    return _finite_rows(np.vstack([pos, path]))


def density_grid(
    density: Callable[[np.ndarray, np.ndarray], np.ndarray],
    region: np.ndarray,
    *,
    cells: int = DENSITY_CELLS,
    t: float = 0.0,
) -> Grid:
    """A ``foxglove.Grid`` of phi over the region's bounding box, ``cells`` x ``cells``,
    each cell phi at its centre as ``float32`` field ``phi`` (rows along y)."""
    pts = _finite_rows(region)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    step = (hi - lo) / cells
    xs = lo[0] + (np.arange(cells) + 0.5) * step[0]
    ys = lo[1] + (np.arange(cells) + 0.5) * step[1]
    gx, gy = np.meshgrid(xs, ys)  # row-major, y-major
    phi = np.broadcast_to(np.asarray(density(gx, gy), dtype=float), gx.shape)
    return Grid(
        timestamp=_time(t),
        frame_id=FRAME_ID,
        pose=_pose(lo[0], lo[1], -0.001),  # just below the scene
        column_count=cells,
        cell_size=Vector2(x=float(step[0]), y=float(step[1])),
        row_stride=4 * cells,
        cell_stride=4,
        fields=[
            PackedElementField(name="phi", offset=0, type=PackedElementFieldNumericType.Float32)
        ],
        data=np.ascontiguousarray(phi, dtype="<f4").tobytes(),
    )


def log_message(t: float, text: str, level: int = LOG_INFO, *, name: str = "drhcc") -> Log:
    """A ``foxglove.Log`` at sim time t [s]; ``level`` 0 UNKNOWN .. 5 FATAL (2 INFO)."""
    if level not in range(6):
        raise ValueError(f"log level must be 0..5 (foxglove.LogLevel), got {level}")
    return Log(timestamp=_time(t), level=LOG_LEVELS[level], message=str(text), name=name)


def metrics_message(rec: StepRecord) -> dict[str, Any]:
    """The ``foxglove/metrics`` payload of one update (non-finite values as null)."""

    def num(v: float | None) -> float | None:
        return float(v) if v is not None and math.isfinite(v) else None

    return {
        "k": int(rec.k),
        "t": float(rec.t),
        "residual": num(rec.residual),
        "J": num(rec.J),
        "H_star": num(rec.H_star),
        "min_separation": num(rec.min_separation),
        "collisions": int(rec.collisions),
    }


def scene_topic(swarm: str) -> str:
    """The scene channel of a swarm: ``drhcc/<swarm>/foxglove/scene``."""
    return f"drhcc/{swarm}/foxglove/scene"


def _topic(swarm: str, kind: str) -> str:
    return f"drhcc/{swarm}/foxglove/{kind}"


def foxglove_channels(swarm: str) -> dict[str, tuple[str, tuple[str, str, bytes]]]:
    """Every Foxglove channel of a swarm's recording, as the recorder hands its messages
    to a live view: topic -> (message encoding, (schema name, schema encoding, schema
    data)). The scene, the density, the log and the metrics."""
    proto = {"scene": _SCENE_SCHEMA, "density": _GRID_SCHEMA, "log": _LOG_SCHEMA}
    channels = {
        _topic(swarm, kind): (PROTOBUF, (schema.name, PROTOBUF, bytes(schema.data)))
        for kind, schema in proto.items()
    }
    metrics = (_METRICS_NAME, "jsonschema", json_schema_data(METRICS_SCHEMA))
    channels[_topic(swarm, "metrics")] = (JSON, metrics)
    return channels


def swarm_of(topic: str) -> str | None:
    """The swarm whose Foxglove channel topic is (``drhcc/<swarm>/foxglove/<kind>``,
    one of ``foxglove_channels``), or None for any other topic."""
    parts = topic.split("/")
    if len(parts) != 4 or parts[0] != "drhcc" or parts[2] != "foxglove" or not parts[1]:
        return None
    return parts[1] if topic in foxglove_channels(parts[1]) else None


def write_foxglove(
    recorder: Recorder,
    rec: StepRecord,
    ids: Sequence[int],
    swarm: str,
    *,
    region: np.ndarray | None = None,
    robot_size: float | None = None,
    dt: float | None = None,
    log_time_ns: int | None = None,
) -> None:
    """Record the update's scene on ``drhcc/<swarm>/foxglove/scene``.

    :param log_time_ns: record time [ns]; default the sim time, like the world channels
        of a local run. The publish time is always the sim time ``rec.t``.
    """
    t_ns = _ns(rec.t)
    msg = scene_update(rec, ids, region=region, robot_size=robot_size, dt=dt)
    recorder.write_protobuf(
        scene_topic(swarm),
        msg.encode(),
        schema_name=_SCENE_SCHEMA.name,
        schema_data=_SCENE_SCHEMA.data,
        log_time_ns=t_ns if log_time_ns is None else log_time_ns,
        publish_time_ns=t_ns,
    )


def write_density(
    recorder: Recorder,
    density: Callable[[np.ndarray, np.ndarray], np.ndarray],
    region: np.ndarray,
    swarm: str,
    *,
    log_time_ns: int = 0,
) -> None:
    """Record the density grid once on ``drhcc/<swarm>/foxglove/density`` (sim time 0)."""
    recorder.write_protobuf(
        _topic(swarm, "density"),
        density_grid(density, region).encode(),
        schema_name=_GRID_SCHEMA.name,
        schema_data=_GRID_SCHEMA.data,
        log_time_ns=log_time_ns,
        publish_time_ns=0,
    )


def write_log(
    recorder: Recorder,
    swarm: str,
    t: float,
    text: str,
    *,
    level: int = LOG_INFO,
    log_time_ns: int,
    publish_time_ns: int | None = None,
) -> None:
    """Record a ``foxglove.Log`` at sim time t [s] on ``drhcc/<swarm>/foxglove/log``."""
    recorder.write_protobuf(
        _topic(swarm, "log"),
        log_message(t, text, level).encode(),
        schema_name=_LOG_SCHEMA.name,
        schema_data=_LOG_SCHEMA.data,
        log_time_ns=log_time_ns,
        publish_time_ns=_ns(t) if publish_time_ns is None else publish_time_ns,
    )


def write_metrics(
    recorder: Recorder, rec: StepRecord, swarm: str, *, log_time_ns: int | None = None
) -> None:
    """Record the update's residual, J and H* on ``drhcc/<swarm>/foxglove/metrics``."""
    t_ns = _ns(rec.t)
    recorder.write_json(
        _topic(swarm, "metrics"),
        metrics_message(rec),
        schema_name=_METRICS_NAME,
        schema=METRICS_SCHEMA,
        log_time_ns=t_ns if log_time_ns is None else log_time_ns,
        publish_time_ns=t_ns,
    )
