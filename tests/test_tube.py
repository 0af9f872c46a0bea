"""Bodies in real time (agents/control/tube.py): nested plans stay in the tube of an
older announcement, the rows keep a plan 2 r from every point another robot can be at,
and a plan scaled from the previous one keeps every row."""

from __future__ import annotations

import numpy as np
import pytest

from agents.control.controllers import RobotView, make_controller
from agents.control.params import ControllerParams
from agents.control.tube import (
    Announcement,
    TubeGuard,
    nesting_half_widths,
    scaled_from,
    tube_radius,
    tube_rows,
    within_box,
)
from agents.geometry.region import ConvexRegion

DT, RHO, ACCEL, RADIUS, N = 0.01, np.sqrt(2) * 0.01, 1.0, 0.03, 10


def test_plans_nested_one_after_another_stay_in_the_first_ones_tube() -> None:
    """A robot re-plans at random ticks, each plan as far from the last as the nesting
    box lets it (a corner of the box: the farthest in the inf-norm, inside the disc):
    at every tick its position stays within eps(s - k_0) of the first announcement."""
    rng = np.random.default_rng(7)
    horizon = 60
    ticks = np.arange(1, horizon + 1, dtype=float)
    first = np.cumsum(rng.uniform(-0.01, 0.01, (horizon, 2)), axis=0)
    plan, k_prev, made = first.copy(), 0, 0
    while made < horizon - 5:
        made = k_prev + int(rng.integers(1, 4))
        later = ticks > made
        half = nesting_half_widths(ticks[later], k_prev, made, DT, ACCEL)
        plan[later] += half[:, None] * rng.choice([-1.0, 1.0], (int(later.sum()), 2))
        k_prev = made
        bound = tube_radius(ticks[later], DT, ACCEL)  # from the announcement at tick 0
        assert np.all(np.hypot(*(plan[later] - first[later]).T) <= bound + 1e-15)


def _container_points(j: Announcement, s: float, rng: np.random.Generator) -> np.ndarray:
    """Points robot j may be at, at tick s: the tube's disc around xhat_j(s) intersected
    with the reach disc around p_j (sampled, the edges included)."""
    centre = j.at(np.array([s]))[0]
    eps = float(tube_radius(s - j.k, DT, ACCEL))
    reach = RHO * abs(s - j.k)
    angle = rng.uniform(0, 2 * np.pi, 4000)
    radius = eps * np.sqrt(rng.uniform(0, 1, 4000))
    radius[:400] = eps
    pts = centre + radius[:, None] * np.c_[np.cos(angle), np.sin(angle)]
    return pts[np.hypot(*(pts - j.p).T) <= reach + 1e-12]


@pytest.mark.parametrize("seed", range(4))
def test_a_position_that_keeps_the_rows_is_2r_from_wherever_the_other_can_be(seed: int) -> None:
    """Random announcements near a robot: every position that obeys a step's row is at
    least 2 r from every point of the other robot's containers at both ends of the step
    (and so from the segment between: the row is a half-plane)."""
    rng = np.random.default_rng(seed)
    k = 20
    start = np.array([0.5, 0.5])
    reference = start + np.cumsum(rng.uniform(-0.01, 0.01, (N, 2)), axis=0)
    others = []
    for _ in range(3):
        k_j = k - int(rng.integers(0, 4))
        p_j = start + rng.uniform(-0.15, 0.15, 2)
        path = p_j + np.cumsum(rng.uniform(-0.01, 0.01, (N, 2)), axis=0)
        others.append(Announcement(k_j, p_j, path))
    rows = tube_rows(start, reference, k, others, [], RADIUS, (DT, RHO, ACCEL))
    for idx in range(N - 1):  # p(idx + 1) is the far end of step s = k + 2 + idx
        s = k + 2 + idx
        for r, j in enumerate(others):
            a, b = rows.a[idx, 2 * r], rows.b[idx, 2 * r]
            # the points obeying the row nearest j's containers: on the row's line
            line = np.array([-a[1], a[0]])
            foot = a * b
            cand = foot + np.linspace(-0.5, 0.5, 401)[:, None] * line
            for tick in (s - 1, s):
                pts = _container_points(j, tick, rng)
                if len(pts) == 0:
                    continue
                gap = np.min(np.linalg.norm(cand[:, None] - pts[None], axis=2))
                assert gap >= 2 * RADIUS - 1e-12, (seed, idx, r, tick, gap)


def test_a_plan_scaled_from_the_previous_one_keeps_every_constraint() -> None:
    """scaled_from gives a plan whose positions keep the guard's rows, its nesting box
    and S; it is the new plan when that keeps them all, and None when the previous plan
    already breaks a row."""
    region = ConvexRegion.box(0.0, 0.0, 1.0, 1.0)
    p0 = np.array([0.5, 0.5])
    previous = np.zeros((N, 2))
    plan = np.tile([1.0, 0.0], (N, 1))  # straight towards a robot announced at x = 0.6
    other = Announcement(18, np.array([0.6, 0.5]), np.tile([0.6, 0.5], (N, 1)))
    reference = p0 + DT * np.cumsum(previous, axis=0)
    rows = tube_rows(p0, reference, 20, [other], [], RADIUS, (DT, RHO, ACCEL))
    half = np.full((N, 2), np.inf)
    guard = TubeGuard(rows, reference - half, reference + half, previous)
    kept = scaled_from(p0, previous, plan, DT, guard, (region.A, region.b))
    assert kept is not None and 0 < kept[0, 0] < 1.0
    positions = p0 + DT * np.cumsum(kept, axis=0)
    lhs = np.einsum("kqd,kd->kq", rows.a, positions)
    assert np.all(lhs <= rows.b + 1e-12)
    away = np.tile([-1.0, 0.0], (N, 1))
    assert np.array_equal(scaled_from(p0, previous, away, DT, guard, (region.A, region.b)), away)
    inside = Announcement(18, np.array([0.52, 0.5]), np.tile([0.52, 0.5], (N, 1)))
    near = tube_rows(p0, reference, 20, [inside], [], RADIUS, (DT, RHO, ACCEL))
    assert not near.clear
    blocked = TubeGuard(near, reference - half, reference + half, previous)
    assert scaled_from(p0, previous, away, DT, blocked, (region.A, region.b)) is None


@pytest.mark.parametrize("kind", ["drhcc", "lqr", "lloyd"])
def test_every_controller_follows_its_previous_plan_when_it_cannot_keep_the_rows(
    kind: str,
) -> None:
    """A robot whose fixed first position is already too near another's tube follows
    the plan it announced before (a fallback), whatever the controller; one with room
    plans anew, nested in it."""
    region = ConvexRegion.box(0.0, 0.0, 1.0, 1.0)
    params = ControllerParams(kind=kind, radius=RADIUS, safety="bvc", kappa=1000.0)
    controller = make_controller(params, region)
    p0 = np.array([0.5, 0.5])
    previous = np.tile([0.2, 0.0], (N, 1))
    reference = p0 + DT * np.cumsum(previous, axis=0)
    half = np.full((N, 2), 0.002)
    own = RobotView(0, p0, np.array([0.8, 0.5]), previous)
    for gap, follows in ((0.055, True), (0.3, False)):
        other = Announcement(19, p0 + [gap, 0.0], np.tile(p0 + [gap, 0.0], (N, 1)))
        rows = tube_rows(p0, reference, 20, [other], [], RADIUS, (DT, RHO, ACCEL))
        guard = TubeGuard(rows, reference - half, reference + half, previous)
        res = controller.step(own, [], guard)
        assert res.fallback == follows and res.status.startswith("follow") == follows
        positions = p0 + DT * np.cumsum(res.plan, axis=0)
        if follows:
            assert np.array_equal(res.plan, previous)
        else:
            assert np.all(np.abs(positions - reference)[: N - 1] <= 0.002 + 1e-9)
            assert not np.array_equal(res.plan, previous)


def test_rows_no_position_in_the_nesting_box_can_reach_are_left_out_and_nothing_else() -> None:
    """within_box drops the rows that cannot bind inside the nesting box: every position
    in the box obeys the pruned rows exactly when it obeys the full ones, and rows were
    dropped (robots far away)."""
    rng = np.random.default_rng(11)
    k, start = 20, np.array([0.5, 0.5])
    reference = start + np.cumsum(rng.uniform(-0.005, 0.005, (N, 2)), axis=0)
    others = [
        Announcement(k - 1, start + offset, np.tile(start + offset, (N, 1)))
        for offset in ([0.063, 0.0], [0.0, -0.065], [0.4, 0.3], [-0.5, 0.1])
    ]
    rows = tube_rows(start, reference, k, others, [], RADIUS, (DT, RHO, ACCEL))
    half = np.full((N, 2), 0.004)
    pruned = within_box(rows, reference, half)
    dropped = np.isfinite(rows.b) & ~np.isfinite(pruned.b)
    assert dropped.sum() > 0 and np.isfinite(pruned.b).sum() > 0
    for _ in range(2000):
        x = reference + rng.uniform(-1, 1, (N, 2)) * half
        full = np.einsum("kqd,kd->kq", rows.a, x) <= rows.b
        kept = np.einsum("kqd,kd->kq", pruned.a, x) <= pruned.b
        assert np.array_equal(full.all(), kept.all())
        assert np.all(full[dropped])  # a dropped row holds anywhere in the box
