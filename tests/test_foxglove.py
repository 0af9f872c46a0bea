"""Tests of sim.record.foxglove: a real recording's Foxglove channels, read as Foxglove would.

The channels are decoded with mcap's own reader and ``mcap_protobuf``'s decoder (from the
schemas in the file alone), independent of sim.record.recording.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from sim.record.foxglove import METRICS_SCHEMA, log_message, write_foxglove
from sim.record.outputs import scene_due, write_mcap
from sim.record.recording import Recorder
from sim.record.replay import inspect_text, load_recording
from sim.world.records import RunResult

SWARM = "local"
SCENE_HZ = 20.0  # every 5th update at h_c = 0.01 s, plus the last
EVENTS = [(0.0, "arrived robot 20"), (0.035, "removed robot 3 (lost)"), (0.07, "fault: cut")]


@pytest.fixture(scope="module")
def result(uniform_run: RunResult) -> RunResult:
    """The shared local run, with a few events of each kind."""
    return dataclasses.replace(uniform_run, events=list(EVENTS))


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory, result: RunResult) -> Path:
    path = tmp_path_factory.mktemp("fox") / "run.mcap"
    write_mcap(path, result, scene_hz=SCENE_HZ)
    return path


def _read(path: Path) -> dict[str, list[tuple[Any, Any, Any, Any]]]:
    """``{topic: [(schema, channel, message, decoded)]}``, in file order."""
    out: dict[str, list[tuple[Any, Any, Any, Any]]] = {}
    factory = DecoderFactory()
    decoders: dict[int, Any] = {}
    with path.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if channel.message_encoding == "msgpack":
                decoded = msgpack.unpackb(message.data, raw=False, strict_map_key=False)
            elif channel.message_encoding == "json":
                decoded = json.loads(message.data)
            else:
                if channel.id not in decoders:
                    decoders[channel.id] = factory.decoder_for(channel.message_encoding, schema)
                decoded = decoders[channel.id](message.data)
            out.setdefault(channel.topic, []).append((schema, channel, message, decoded))
    return out


def _topic(kind: str) -> str:
    return f"drhcc/{SWARM}/foxglove/{kind}"


def test_scene_spheres_are_the_recorded_positions(recording: Path, result: RunResult) -> None:
    """One protobuf SceneUpdate per scene update (the scene rate's), each robot's sphere
    at exactly the world/positions of the same update, cube at its centroid."""
    msgs = _read(recording)
    scenes = msgs[_topic("scene")]
    positions = {m[3]["k"]: m[3] for m in msgs[f"drhcc/{SWARM}/world/positions"]}
    centroids = {m[3]["k"]: m[3] for m in msgs[f"drhcc/{SWARM}/world/centroids"]}
    h_c = result.scenario.params.h_c
    want = [s.k for s in result.steps if scene_due(s.k, h_c, SCENE_HZ, final=s.plans is None)]
    assert 2 < len(want) < len(result.steps)
    assert len(scenes) == len(want)
    for (schema, channel, message, scene), k in zip(scenes, want, strict=True):
        assert schema.name == "foxglove.SceneUpdate" and schema.encoding == "protobuf"
        assert channel.message_encoding == "protobuf"
        assert message.publish_time == round(result.steps[k].t * 1e9)
        robots = [e for e in scene.entities if e.id.startswith("robot/")]
        assert [e.id for e in robots] == [f"robot/{i}" for i in result.ids]
        recorded = positions[k]["positions"]
        cens = centroids[k]["centroids"]
        assert len(recorded) == len(robots) == 20
        for ent, p, c in zip(robots, recorded, cens, strict=True):
            assert ent.frame_id == "world"
            (sphere,) = ent.spheres
            assert (sphere.pose.position.x, sphere.pose.position.y) == (p[0], p[1])
            assert sphere.pose.position.z == 0.0
            (cube,) = ent.cubes
            assert (cube.pose.position.x, cube.pose.position.y) == (c[0], c[1])
        assert scene.deletions[0].type == 1  # ALL: robots that left disappear
        t_ns = round(result.steps[k].t * 1e9)
        assert (robots[0].timestamp.seconds, robots[0].timestamp.nanos) == divmod(t_ns, 10**9)


def test_cells_close_and_plans_start_at_the_robot(recording: Path, result: RunResult) -> None:
    """Each cell is a LINE_LOOP of the recorded cell's vertices (closed by the type,
    the first vertex not repeated); the plan a LINE_STRIP from the position; the
    region a LINE_LOOP of its vertices."""
    msgs = _read(recording)
    cells = {m[3]["k"]: m[3] for m in msgs[f"drhcc/{SWARM}/world/cells"]}
    region = result.scenario.region.vertices
    for _, _, message, scene in msgs[_topic("scene")]:
        k = round(message.publish_time / 1e9 / result.scenario.params.h_c)
        step = result.steps[k]
        by_id = {e.id: e for e in scene.entities}
        (boundary,) = by_id["region"].lines
        assert boundary.type == 1  # LINE_LOOP
        assert [(q.x, q.y) for q in boundary.points] == [tuple(v) for v in region.tolist()]
        for n, rid in enumerate(result.ids):
            ent = by_id[f"robot/{rid}"]
            loops = [ln for ln in ent.lines if ln.type == 1]
            (loop,) = loops
            pts = [(q.x, q.y) for q in loop.points]
            recorded = [tuple(v) for v in cells[k]["cells"][n]]
            assert len(pts) >= 3 and pts == recorded
            assert pts[0] != pts[-1]  # closed by LINE_LOOP, not by a repeated point
            strips = [ln for ln in ent.lines if ln.type == 0]
            if step.plans is None:
                assert strips == []
                continue
            (strip,) = strips
            assert len(strip.points) == result.scenario.params.horizon + 1
            assert (strip.points[0].x, strip.points[0].y) == tuple(step.positions[n])
            end = step.positions[n] + step.plans[n].sum(axis=0) * result.scenario.params.dt
            assert math.isclose(strip.points[-1].x, end[0], abs_tol=1e-12)
            assert math.isclose(strip.points[-1].y, end[1], abs_tol=1e-12)


def test_log_is_the_run_events(recording: Path) -> None:
    """foxglove.Log entries: the run's events, text and sim time, in order."""
    logs = _read(recording)[_topic("log")]
    assert [(m[3].message, m[3].level) for m in logs] == [(text, 2) for _, text in EVENTS]
    for (schema, _, message, log), (t, _) in zip(logs, EVENTS, strict=True):
        assert schema.name == "foxglove.Log" and schema.encoding == "protobuf"
        assert message.publish_time == round(t * 1e9)
        assert log.timestamp.seconds * 10**9 + log.timestamp.nanos == round(t * 1e9)
        assert log.name == "drhcc"


def test_metrics_channel_every_update(recording: Path, result: RunResult) -> None:
    """JSON metrics for Foxglove's plots: every update's residual, J, H*, the closest two
    robots came and the collisions, as run."""
    metrics = _read(recording)[_topic("metrics")]
    assert len(metrics) == len(result.steps)
    for (schema, channel, _, payload), step in zip(metrics, result.steps, strict=True):
        assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
        assert json.loads(schema.data) == METRICS_SCHEMA
        assert payload == {
            "k": step.k,
            "t": step.t,
            "residual": step.residual,
            "J": step.J,
            "H_star": step.H_star,
            "min_separation": step.min_separation,
            "collisions": step.collisions,
        }


def test_density_grid_once(recording: Path, result: RunResult) -> None:
    """One foxglove.Grid of phi (float32) over the region's bounding box."""
    (grid_msg,) = _read(recording)[_topic("density")]
    schema, _, _, grid = grid_msg
    assert schema.name == "foxglove.Grid"
    sc = result.scenario
    lo = sc.region.vertices.min(axis=0)
    hi = sc.region.vertices.max(axis=0)
    cols = grid.column_count
    phi = np.frombuffer(grid.data, dtype="<f4").reshape(-1, cols)
    assert phi.shape == (cols, cols) and grid.cell_stride == 4 and grid.row_stride == 4 * cols
    assert [f.name for f in grid.fields] == ["phi"]
    assert math.isclose(grid.pose.position.x, lo[0]) and math.isclose(grid.pose.position.y, lo[1])
    assert math.isclose(grid.cell_size.x * cols, hi[0] - lo[0])
    x = lo[0] + 2.5 * grid.cell_size.x
    y = lo[1] + 1.5 * grid.cell_size.y
    want = float(np.asarray(sc.density(np.array([x]), np.array([y]))).reshape(-1)[0])
    assert math.isclose(float(phi[1, 2]), want, rel_tol=1e-6)


def test_replay_and_inspect_still_read_it(recording: Path, result: RunResult) -> None:
    """The Foxglove channels do not disturb replay and inspect."""
    replayed, info = load_recording(recording)
    assert info.complete and len(replayed.steps) == len(result.steps)
    text = inspect_text(recording)
    assert _topic("scene") in text and _topic("log") in text


def test_scene_skips_unknown_robots(tmp_path: Path, result: RunResult) -> None:
    """A robot with NaN position and centroid and an empty cell has an empty entity."""
    step = result.steps[0]
    positions = step.positions.copy()
    centroids = step.centroids.copy()
    positions[3] = np.nan
    centroids[3] = np.nan
    cells = list(step.cells)
    cells[3] = np.zeros((0, 2))
    rec = dataclasses.replace(step, positions=positions, centroids=centroids, cells=cells)
    with Recorder(tmp_path / "x.mcap") as recorder:
        write_foxglove(recorder, rec, result.ids, SWARM, dt=0.01)
    ((_, _, _, scene),) = _read(tmp_path / "x.mcap")[_topic("scene")]
    entity = scene.entities[3]
    assert entity.id == "robot/3"
    assert len(entity.spheres) == len(entity.cubes) == len(entity.lines) == 0
    assert len(scene.entities[4].spheres) == 1 and len(scene.entities[4].lines) == 2


def test_log_message_refuses_an_unknown_level() -> None:
    with pytest.raises(ValueError, match="level"):
        log_message(0.0, "x", level=9)


def test_the_layout_shows_topics_a_recording_has(recording: Path) -> None:
    """docs/foxglove-layout.json names only topics of a local run's recording, and the
    metrics fields its plots read."""
    layout = json.loads((Path(__file__).parents[1] / "docs" / "foxglove-layout.json").read_text())
    topics = set(_read(recording))
    named: set[str] = set()
    for panel, config in layout["configById"].items():
        named |= set(config.get("topics", {}))
        if "topicToRender" in config:
            named.add(config["topicToRender"])
        for path in config.get("paths", []):
            topic, _, field = path["value"].rpartition(".")
            named.add(topic.strip('"'))
            assert field in METRICS_SCHEMA["properties"], (panel, field)
    assert named and named <= topics, named - topics
