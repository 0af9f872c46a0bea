"""``drhcc bench bodies``: what the buffered Voronoi cells cost, and what they change.

Table 1: one DRHCC step of a robot with 6 or 15 Voronoi neighbours (a ring of them),
with and without the cell's rows: the QP's build and solve time per robot-step
(medians), and the ratio. Table 2: the paper's scenarios with a robot radius, run in
one process with safety ``bvc`` and ``none``: steps, convergence, J at the end,
collisions, the closest two robots came, and the robots whose centroid the others' bodies
keep out of reach at the end (blocked). Table 3: the packed start in real time over
Zenoh, every robot on its own clock, per controller, with and without a delay on every
agent link: collisions, the closest two robots came, the plans the world applied late
(the guarantee's condition), the robots' fallbacks (plans followed), J and the ticks kept.
"""

from __future__ import annotations

import copy
import math
import tempfile
from pathlib import Path

import numpy as np

from agents.control.controllers import DRHCC, RobotView
from agents.control.params import ControllerParams
from agents.geometry.region import ConvexRegion
from faults.plan import plan_from_table
from sim.bench.common import table
from sim.launch.launcher import Launch, run_zenoh
from sim.node.config import SimConfig
from sim.world.local import run_local
from sim.world.scenario import load_scenario, scenario_from_table

RADIUS = 0.03  # [m] in table 1
RING = 0.2  # [m] the neighbours' distance in table 1
#: (scenario, radius [m]) of table 2: bodies that fit the CVT (the paper's 20 robots end
#: about 0.22 m apart in the unit square, closer under the Gaussian) and bodies that do
#: not (2 r at or above that spacing: the cells bind at the end, robots are blocked), and
#: the packed start
BODIES = (
    ("paper-uniform-20", 0.08),
    ("paper-uniform-20", 0.1),
    ("paper-gaussian-20", 0.05),
    ("paper-gaussian-20", 0.1),
    ("paper-lqr-3-far", 0.4),
    ("packed-corner-30", 0.03),
)


#: table 3: the packed start in real time at this speed [sim s / wall s], its delay
REALTIME_SPEED = 0.1
DELAY = {"t": 0.0, "kind": "delay", "mean": 0.02, "jitter": 0.01}  # [s] of wall time


def realtime_rows(duration: float | None) -> list[list[object]]:
    """Table 3's rows: packed-corner-30 over Zenoh in real time for ``duration`` [s] of
    sim time (None: the scenario's), each controller without and with DELAY."""
    rows: list[list[object]] = []
    for kind in ("drhcc", "lqr", "lloyd"):
        for delayed in (False, True):
            table_ = copy.deepcopy(load_scenario("packed-corner-30").table)
            table_["controller"]["kind"] = kind
            if duration is not None:
                table_["timing"]["duration"] = duration
            sc = scenario_from_table(table_, "packed-corner-30.toml")
            plan = (
                plan_from_table({"name": "delay", "events": [DELAY]}, "delay") if delayed else None
            )
            with tempfile.TemporaryDirectory() as out:
                config = SimConfig(sc, clock="realtime", speed=REALTIME_SPEED)
                res = run_zenoh(config, Launch(Path(out), faults=plan))
            clock = res.realtime
            rows.append(
                [
                    kind,
                    "20 +- 10 ms" if delayed else "none",
                    res.steps[-1].t,
                    res.converged,
                    res.collisions,
                    res.min_separation,
                    clock.get("late_plans"),
                    res.fallbacks,
                    f"{res.steps[0].J:.4g} -> {res.steps[-1].J:.4g}",
                    None if clock.get("ticks_kept") is None else 100 * clock["ticks_kept"],
                ]
            )
    return rows


def step_cost(neighbours: int, safety: str, reps: int) -> tuple[float, float]:
    """Median [s] of qp_build and qp_solve of one DRHCC step of a robot at the centre of
    a ring of ``neighbours`` robots (every one a Voronoi neighbour), previous plans
    known (the compatibility constraint on, as in a run after its first update)."""
    region = ConvexRegion.box(-1.0, -1.0, 1.0, 1.0)
    params = ControllerParams(radius=RADIUS, safety=safety, kappa=1000.0, u_max=1.0)
    angles = 2 * math.pi * np.arange(neighbours) / neighbours
    ring = RING * np.column_stack([np.cos(angles), np.sin(angles)])
    plan = np.full((params.horizon, 2), 0.1)
    own = RobotView(0, np.zeros(2), np.array([0.05, 0.02]), plan)
    nbrs = [RobotView(j + 1, p, 0.9 * p, plan) for j, p in enumerate(ring)]
    controller = DRHCC(params, region)
    build, solve = [], []
    for _ in range(reps):
        res = controller.step(own, nbrs)
        build.append(res.timings["qp_build"])
        solve.append(res.timings["qp_solve"])
    return float(np.median(build)), float(np.median(solve))


def bench_bodies(quick: bool = False) -> str:
    """Both tables (see the module docstring)."""
    reps = 50 if quick else 300
    cost_rows = []
    for k in (6, 15):
        (b0, s0), (b1, s1) = step_cost(k, "none", reps), step_cost(k, "bvc", reps)
        cost_rows.append([k, b0 * 1e3, s0 * 1e3, b1 * 1e3, s1 * 1e3, (b1 + s1) / (b0 + s0)])
    costs = table(
        [
            "neighbours",
            "build [ms] none",
            "solve [ms] none",
            "build [ms] bvc",
            "solve [ms] bvc",
            "ratio (bvc / none)",
        ],
        cost_rows,
    )
    run_rows = []
    for name, radius in BODIES[:2] if quick else BODIES:
        table_ = copy.deepcopy(load_scenario(name).table)
        table_["robots"]["radius"] = radius  # checked as a file's: starts 2 r apart
        for safety in ("bvc", "none"):
            table_.setdefault("controller", {})["safety"] = safety
            res = run_local(scenario_from_table(table_, f"{name}.toml"))
            run_rows.append(
                [
                    name,
                    radius,
                    safety,
                    len(res.steps) - 1,
                    res.converged,
                    res.steps[-1].J,
                    res.collisions,
                    res.min_separation,
                    len(res.blocked),
                ]
            )
    runs = table(
        [
            "scenario",
            "radius [m]",
            "safety",
            "steps",
            "converged",
            "final J",
            "collisions",
            "min separation [m]",
            "blocked (end)",
        ],
        run_rows,
    )
    realtime = table(
        [
            "controller",
            "delay",
            "sim time [s]",
            "converged",
            "collisions",
            "min separation [m]",
            "late plans",
            "fallbacks",
            "J (start -> end)",
            "ticks kept [%]",
        ],
        realtime_rows(1.0 if quick else None),
    )
    return (
        f"One DRHCC step, a robot amid a ring of neighbours {RING} m away (r = {RADIUS} m), "
        f"median of {reps}, per robot-step:\n\n{costs}\n\n"
        f"The paper's scenarios with a radius, in one process:\n\n{runs}\n\n"
        f"The packed start in real time over Zenoh at speed {REALTIME_SPEED}, 20 agent "
        f"processes, every robot on its own clock:\n\n{realtime}"
    )
