"""Foxglove channels: JSON messages with Foxglove's schemas, so a recording draws itself.

A run's ``run.mcap`` carries, next to the msgpack world channels, one
``foxglove.SceneUpdate`` per scene update on ``drhcc/<swarm>/foxglove/scene``
(docs/architecture.md, "Recording"). Opened in Foxglove's 3D panel (fixed frame ``world``) it shows
per robot a sphere at its position, its Voronoi cell as a closed line, a small cube at
the cell's centroid and its id; plus the region's boundary when it is known.

The schemas here are compact JSON Schemas with the field names, types and ``required``
lists of Foxglove's published ``foxglove.SceneUpdate`` and ``foxglove.Log``
(github.com/foxglove/foxglove-sdk, ``schemas/jsonschema``), without the descriptions and
without the optional newer fields (``message_id``, ``lineage``) that we never write.

Every message is built from plain Python numbers: the recorder's JSON writer refuses NaN
and inf, so non-finite positions, centroids or cell vertices (a robot unknown at this
update) are left out of the scene rather than written.
"""

from __future__ import annotations

import colorsys
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from sim.record.recording import Recorder
from sim.records import StepRecord

__all__ = [
    "LOG_SCHEMA",
    "SCENE_UPDATE_SCHEMA",
    "FRAME_ID",
    "LINE_STRIP",
    "LINE_LOOP",
    "LINE_LIST",
    "LOG_INFO",
    "scene_topic",
    "scene_update",
    "log_message",
    "write_foxglove",
]

FRAME_ID = "world"
"""Frame of every entity: the mission space's coordinates [m], z = 0."""

LINE_STRIP, LINE_LOOP, LINE_LIST = 0, 1, 2
"""``foxglove.LineType`` values."""

DELETE_MATCHING_ID, DELETE_ALL = 0, 1
"""``foxglove.SceneEntityDeletionType`` values."""

LOG_UNKNOWN, LOG_DEBUG, LOG_INFO, LOG_WARNING, LOG_ERROR, LOG_FATAL = range(6)
"""``foxglove.LogLevel`` values."""

ROBOT_SIZE = 0.02
"""Sphere diameter of a robot, as a fraction of the scene's extent [1]."""
LINE_PX = 2.0
"""Cell outline thickness [px] (scale invariant)."""
FONT_PX = 12.0
"""Robot label size [px] (scale invariant)."""

# -- schemas ---------------------------------------------------------------------------


def _obj(props: dict[str, Any], required: Sequence[str] | None = None) -> dict[str, Any]:
    """An object schema; every property required unless ``required`` says otherwise."""
    return {
        "type": "object",
        "properties": props,
        "required": list(props) if required is None else list(required),
    }


def _array(items: dict[str, Any]) -> dict[str, Any]:
    return {"type": "array", "items": items}


def _enum(*values: int) -> dict[str, Any]:
    return {"oneOf": [{"const": v} for v in values]}


_NUMBER: dict[str, Any] = {"type": "number"}
_BOOL: dict[str, Any] = {"type": "boolean"}
_STRING: dict[str, Any] = {"type": "string"}
_NSEC: dict[str, Any] = {"type": "integer", "minimum": 0, "maximum": 999_999_999}
# Foxglove's time and duration list no required fields.
_TIME = _obj({"sec": {"type": "integer", "minimum": 0}, "nsec": _NSEC}, required=())
_DURATION = _obj({"sec": {"type": "integer"}, "nsec": _NSEC}, required=())
_VECTOR3 = _obj({"x": _NUMBER, "y": _NUMBER, "z": _NUMBER})
_POINT3 = _VECTOR3
_QUATERNION = _obj({"x": _NUMBER, "y": _NUMBER, "z": _NUMBER, "w": _NUMBER})
_POSE = _obj({"position": _VECTOR3, "orientation": _QUATERNION})
_COLOR = _obj({"r": _NUMBER, "g": _NUMBER, "b": _NUMBER, "a": _NUMBER})
_INDICES = _array({"type": "integer", "minimum": 0})

_ARROW = _obj(
    {
        "pose": _POSE,
        "shaft_length": _NUMBER,
        "shaft_diameter": _NUMBER,
        "head_length": _NUMBER,
        "head_diameter": _NUMBER,
        "color": _COLOR,
    }
)
_CUBE = _obj({"pose": _POSE, "size": _VECTOR3, "color": _COLOR})
_SPHERE = _obj({"pose": _POSE, "size": _VECTOR3, "color": _COLOR})
_CYLINDER = _obj(
    {
        "pose": _POSE,
        "size": _VECTOR3,
        "bottom_scale": _NUMBER,
        "top_scale": _NUMBER,
        "color": _COLOR,
    }
)
_LINE = _obj(
    {
        "type": _enum(LINE_STRIP, LINE_LOOP, LINE_LIST),
        "pose": _POSE,
        "thickness": _NUMBER,
        "scale_invariant": _BOOL,
        "points": _array(_POINT3),
        "color": _COLOR,
        "colors": _array(_COLOR),
        "indices": _INDICES,
    }
)
_TRIANGLES = _obj(
    {
        "pose": _POSE,
        "points": _array(_POINT3),
        "color": _COLOR,
        "colors": _array(_COLOR),
        "indices": _INDICES,
    }
)
_TEXT = _obj(
    {
        "pose": _POSE,
        "billboard": _BOOL,
        "font_size": _NUMBER,
        "scale_invariant": _BOOL,
        "color": _COLOR,
        "text": _STRING,
    }
)
_MODEL = _obj(
    {
        "pose": _POSE,
        "scale": _VECTOR3,
        "color": _COLOR,
        "override_color": _BOOL,
        "url": _STRING,
        "media_type": _STRING,
        "data": {"type": "string", "contentEncoding": "base64"},
    }
)
_ENTITY = _obj(
    {
        "timestamp": _TIME,
        "frame_id": _STRING,
        "id": _STRING,
        "lifetime": _DURATION,
        "frame_locked": _BOOL,
        "metadata": _array(_obj({"key": _STRING, "value": _STRING})),
        "arrows": _array(_ARROW),
        "cubes": _array(_CUBE),
        "spheres": _array(_SPHERE),
        "cylinders": _array(_CYLINDER),
        "lines": _array(_LINE),
        "triangles": _array(_TRIANGLES),
        "texts": _array(_TEXT),
        "models": _array(_MODEL),
    }
)
_DELETION = _obj({"timestamp": _TIME, "type": _enum(DELETE_MATCHING_ID, DELETE_ALL), "id": _STRING})

SCENE_UPDATE_SCHEMA: dict[str, Any] = {
    "title": "foxglove.SceneUpdate",
    "description": "An update to the entities displayed in a 3D scene",
    **_obj({"deletions": _array(_DELETION), "entities": _array(_ENTITY)}),
}
"""JSON Schema of ``foxglove.SceneUpdate`` (field names as published by Foxglove)."""

LOG_SCHEMA: dict[str, Any] = {
    "title": "foxglove.Log",
    "description": "A log message",
    **_obj(
        {
            "timestamp": _TIME,
            "level": _enum(*range(6)),
            "message": _STRING,
            "name": _STRING,
            "file": _STRING,
            "line": {"type": "integer", "minimum": 0},
        }
    ),
}
"""JSON Schema of ``foxglove.Log`` (field names as published by Foxglove)."""

# -- messages --------------------------------------------------------------------------


def _time(t: float) -> dict[str, int]:
    """``{sec, nsec}`` of a time t >= 0 [s]."""
    ns = _ns(t)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _ns(t: float) -> int:
    if not (math.isfinite(t) and t >= 0.0):
        raise ValueError(f"time must be finite and >= 0 [s], got {t}")
    return int(round(t * 1e9))


def _point(x: float, y: float, z: float = 0.0) -> dict[str, float]:
    return {"x": float(x), "y": float(y), "z": float(z)}


def _pose(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> dict[str, Any]:
    return {"position": _point(x, y, z), "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def _rgba(r: float, g: float, b: float, a: float = 1.0) -> dict[str, float]:
    return {"r": float(r), "g": float(g), "b": float(b), "a": float(a)}


def robot_color(robot_id: int, alpha: float = 1.0) -> dict[str, float]:
    """A stable colour per robot id: hues spread by the golden ratio."""
    hue = (robot_id * 0.618033988749895) % 1.0
    r, g, b = colorsys.hsv_to_rgb(hue, 0.75, 0.9)
    return _rgba(r, g, b, alpha)


def _line(points: np.ndarray, color: dict[str, float], kind: int = LINE_LOOP) -> dict[str, Any]:
    return {
        "type": kind,
        "pose": _pose(),
        "thickness": LINE_PX,
        "scale_invariant": True,
        "points": [_point(x, y) for x, y in points],
        "color": color,
        "colors": [],
        "indices": [],
    }


def _entity(entity_id: str, t: float, metadata: dict[str, str]) -> dict[str, Any]:
    return {
        "timestamp": _time(t),
        "frame_id": FRAME_ID,
        "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0},  # until replaced or deleted
        "frame_locked": False,
        "metadata": [{"key": k, "value": v} for k, v in metadata.items()],
        "arrows": [],
        "cubes": [],
        "spheres": [],
        "cylinders": [],
        "lines": [],
        "triangles": [],
        "texts": [],
        "models": [],
    }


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
) -> dict[str, Any]:
    """The ``foxglove.SceneUpdate`` of one update.

    One entity per robot, id ``robot/<id>``: a sphere at its position, its cell as a
    ``LINE_LOOP``, a cube at its centroid (half the sphere's size) and a text label;
    its neighbours as entity metadata. Every update first deletes all earlier entities,
    so a robot that left the swarm disappears. All at z = 0 in frame ``world``,
    timestamped with the update's sim time ``rec.t`` [s].

    :param ids: robot ids, one per row of ``rec.positions``.
    :param region: (K, 2) region vertices [m]; drawn as entity ``region`` if given.
    :param robot_size: sphere diameter [m]; default ``ROBOT_SIZE`` times the scene's
        extent.
    """
    ids = [int(i) for i in ids]
    if len(ids) != len(rec.positions):
        raise ValueError(f"{len(ids)} ids for {len(rec.positions)} positions")
    size = robot_size if robot_size is not None else ROBOT_SIZE * _extent(rec, region)
    entities: list[dict[str, Any]] = []
    if region is not None:
        boundary = _entity("region", rec.t, {})
        boundary["lines"].append(_line(_finite_rows(region), _rgba(0.2, 0.2, 0.2)))
        entities.append(boundary)
    for n, rid in enumerate(ids):
        color = robot_color(rid)
        nbrs = rec.neighbours[n] if n < len(rec.neighbours) else ()
        ent = _entity(f"robot/{rid}", rec.t, {"id": str(rid), "neighbours": str(list(nbrs))})
        pos = _finite_rows(rec.positions[n])
        if len(pos):
            x, y = pos[0]
            ent["spheres"].append(
                {"pose": _pose(x, y), "size": _point(size, size, size), "color": color}
            )
            ent["texts"].append(
                {
                    "pose": _pose(x, y + size),
                    "billboard": True,
                    "font_size": FONT_PX,
                    "scale_invariant": True,
                    "color": _rgba(0.0, 0.0, 0.0),
                    "text": str(rid),
                }
            )
        if n < len(rec.cells):
            cell = _finite_rows(rec.cells[n])
            if len(cell) >= 2:
                ent["lines"].append(_line(cell, color))
        if n < len(rec.centroids):
            cen = _finite_rows(rec.centroids[n])
            if len(cen):
                half = 0.5 * size
                ent["cubes"].append(
                    {
                        "pose": _pose(*cen[0]),
                        "size": _point(half, half, half),
                        "color": robot_color(rid, alpha=0.6),
                    }
                )
        entities.append(ent)
    return {
        "deletions": [{"timestamp": _time(rec.t), "type": DELETE_ALL, "id": ""}],
        "entities": entities,
    }


def log_message(
    t: float, text: str, level: int = LOG_INFO, *, name: str = "drhcc"
) -> dict[str, Any]:
    """A ``foxglove.Log`` at sim time t [s]; ``level`` 0 UNKNOWN .. 5 FATAL (2 INFO)."""
    if level not in range(6):
        raise ValueError(f"log level must be 0..5 (foxglove.LogLevel), got {level}")
    return {
        "timestamp": _time(t),
        "level": int(level),
        "message": str(text),
        "name": name,
        "file": "",
        "line": 0,
    }


def scene_topic(swarm: str) -> str:
    """The scene channel of a swarm: ``drhcc/<swarm>/foxglove/scene``."""
    return f"drhcc/{swarm}/foxglove/scene"


def write_foxglove(
    recorder: Recorder,
    rec: StepRecord,
    ids: Sequence[int],
    swarm: str,
    *,
    region: np.ndarray | None = None,
    robot_size: float | None = None,
    log_time_ns: int | None = None,
) -> None:
    """Record the update's scene on ``drhcc/<swarm>/foxglove/scene``.

    :param log_time_ns: record time [ns]; default the sim time, like the world channels
        of a local run. The publish time is always the sim time ``rec.t``.
    """
    t_ns = _ns(rec.t)
    recorder.write_json(
        scene_topic(swarm),
        scene_update(rec, ids, region=region, robot_size=robot_size),
        schema_name="foxglove.SceneUpdate",
        schema=SCENE_UPDATE_SCHEMA,
        log_time_ns=t_ns if log_time_ns is None else log_time_ns,
        publish_time_ns=t_ns,
    )
