"""What a hosted robot publishes in lockstep, as protocol messages: its position (B1)
with its last plan riding on it, its centroid with its neighbour set (B4), and its plan
(C1-C3) with the process's counts. ``agents.machine.robot.Robots`` puts them in its
``Outbox``."""

from __future__ import annotations

from typing import Any

from agents.control.controllers import StepResult
from agents.geometry.voronoi import CellMetrics
from agents.hearing.heard import Heard
from agents.machine.hooks import LinkHook
from agents.machine.hosted import Robot
from agents.net import protocol

#: link-fault decisions per plan message at most (the rest ride on the next ones)
FAULT_LOG_LIMIT = 1000


def position_message(robot: Robot) -> dict[str, Any]:
    """B1: the robot's position p_i(t_k) [m] of its step, with its plan (``u`` [m/s])
    of the step it was made at (``uk``, k-1 unless it missed one) riding on it."""
    plan: dict[str, Any] = {}
    if robot.own_plan is not None:
        plan = {"u": robot.own_plan.tolist(), "uk": robot.k_plan}
    return protocol.message(
        "position", robot.k, robot.t, id=robot.id, p=robot.position.tolist(), **plan
    )


def centroid_message(robot: Robot, met: CellMetrics) -> dict[str, Any]:
    """B4: the robot's centroid [m] of its step with its neighbour set, its cell's mass
    and cost (``met``), and whether the cell is exact (its centroid may stand for the
    true one)."""
    return protocol.message(
        "centroid",
        robot.k,
        robot.t,
        id=robot.id,
        c=robot.centroid.tolist(),
        neighbours=list(robot.neighbours),
        mass=met.mass,
        cost=met.cost,
        exact=robot.cell_exact,
    )


def plan_message(
    robot: Robot,
    res: StepResult,
    heard: Heard,
    link: LinkHook | None,
    hosted: int,
    compute: float,
    timings: dict[str, float],
) -> dict[str, Any]:
    """C1-C3: the robot's plan of its step for the simulator (``res``: the controller
    step, ``compute`` [s] it took, ``timings`` [s] by phase), with the process's counts:
    the payloads it dropped, the robot's stale waits, the link faults' decisions (the
    log FAULT_LOG_LIMIT at a time), and what it received [samples, bytes] per each of
    its ``hosted`` robots."""
    return protocol.message(
        "plan",
        robot.k,
        robot.t,
        id=robot.id,
        u=res.plan.tolist(),
        fallback=res.fallback,
        cost=res.cost,
        status=res.status[:64],
        dropped=heard.dropped.total(),
        stale=robot.stale,
        **(
            {"faults": dict(link.decisions), "fault_log": link.take_log(FAULT_LOG_LIMIT)}
            if link is not None
            else {}
        ),
        compute=compute,
        timings=timings,
        rx=heard.rx / hosted,
        rx_bytes=heard.rx_bytes / hosted,
    )
