"""Robots with bodies on their own clocks: announced plans as nested tubes, and the rows
that keep a robot's plan 2 r from every tube it knows of (docs/algorithm.md, "Bodies in
real time").

In real time a robot plans from data of different ages, so no two robots cut their
cells from the same positions, and the buffered cells of one update do not apply. What
a robot knows of another instead is the plan it last announced: at tick k_j its position
p_j and its inputs, hence its announced positions xhat_j(s) for every tick s >= k_j
(held at the last one past the horizon). Each robot keeps every plan it makes *nested*
in the one before (``nesting_half_widths``): the plan made at tick k' moves its position
at tick s by at most

    eps(s - k_prev) - eps(s - k'),    eps(tau) = a tau^2 dt^2 / 2   [m]

from where the plan made at k_prev put it (a = ``replan_accel`` [m/s^2]). Summed over
every plan made after k_j this telescopes: robot j is at tick s within eps(s - k_j) of
xhat_j(s), whatever it plans later (``tube_radius``). It is also within
rho (s - k_j) of p_j, rho = sqrt(2) u_max dt the farthest a step of dt moves it.

A robot i planning at tick k keeps the segment of each step [s - 1, s] of its announced
plan on the far side of a line from both containers of robot j at s - 1 and at s, by
2 r (``tube_rows``): each step's two ends obey the step's row, so the segment does, and
j's segment lies in the convex hull of its two discs. Robots known only by the tile the
step's roster puts them in are kept 2 r + rho (s - k_roster) from that tile. A robot
that cannot keep every row follows the plan it announced before (nested by zero, and
2 r from everything its own rows kept it from), so every tick of every robot's motion
is covered by a plan that kept it 2 r from all it could meet.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from agents.arrays import FloatArray


def tube_radius(tau: FloatArray | float, dt: float, accel: float) -> FloatArray:
    """eps(tau) = a (tau dt)^2 / 2 [m]: how far a robot may be at tick s from the
    position its plan announced tau = s - k_j ticks before (a [m/s^2], dt [s])."""
    t = np.asarray(tau, dtype=float) * dt
    return 0.5 * accel * t * t


def nesting_half_widths(
    ticks: FloatArray, k_prev: int, k: int, dt: float, accel: float
) -> FloatArray:
    """The inf-norm half-widths [m] of the boxes a plan made at tick k keeps its
    positions of ``ticks`` s in, around those the plan made at k_prev gave them: the
    disc of radius eps(s - k_prev) - eps(s - k), its inscribed square (/ sqrt 2)."""
    s = np.asarray(ticks, dtype=float)
    grow = tube_radius(s - k_prev, dt, accel) - tube_radius(s - k, dt, accel)
    return np.maximum(grow, 0.0) / math.sqrt(2.0)


@dataclass(frozen=True)
class Announcement:
    """What robot j last said of itself: its position p [m] at tick k and its announced
    positions xhat(s) [m] for the ticks s = k + 1 .. k + len(path) (held after)."""

    k: int
    p: FloatArray
    path: FloatArray  # (L, 2) [m]

    def at(self, ticks: FloatArray) -> FloatArray:
        """xhat_j(s) (len(ticks), 2) [m]: p before k + 1, the path, then its last point."""
        index = np.clip(np.asarray(ticks, dtype=int) - self.k - 1, -1, len(self.path) - 1)
        points = np.vstack([self.p[None, :], self.path]) if len(self.path) else self.p[None, :]
        return points[np.minimum(index + 1, len(points) - 1)]


@dataclass(frozen=True)
class TubeRows:
    """Per-step rows A_k x <= b_k for the plan's positions k = 1..N (A (N, q, 2),
    b (N, q); inactive rows are 0 <= inf), and whether the robot's fixed first position
    obeys its step's rows (``clear``; if not it cannot certify a new plan)."""

    a: FloatArray
    b: FloatArray
    clear: bool


def tube_rows(
    start: FloatArray,
    reference: FloatArray,
    k: int,
    others: Sequence[Announcement],
    squares: Sequence[tuple[FloatArray, FloatArray, int]],
    radius: float,
    limits: tuple[float, float, float],
) -> TubeRows:
    """The rows of a plan whose position at tick k + 1 is ``start`` [m] (fixed: the input
    under way) and whose QP positions p(1..N) are those of ticks k + 2 .. k + N + 1
    (the last is not announced and gets no row). ``reference`` (N, 2) [m]: where the
    robot would be at those ticks (its previous plan): each row's normal points from
    there towards the other robot. ``others``: the announcements heard; ``squares``:
    (lo, hi, k_roster) of the robots known only by their tile. ``limits``: (dt [s],
    rho [m] the farthest one dt step moves a robot, a [m/s^2] ``replan_accel``).

    Step [s - 1, s], s = k + 2 .. k + N, puts its row on both its ends: p(s - k - 2)
    (``start`` for the first step) and p(s - k - 1)."""
    dt, rho, accel = limits
    n = len(reference)
    ends = np.arange(k + 2, k + n + 1, dtype=float)  # the steps' ends s (N - 1 of them)
    rows = [
        _announcement_rows(start, reference, ends, j, radius, dt, rho, accel) for j in others
    ] + [_square_rows(start, reference, ends, sq, radius, rho) for sq in squares]
    q = 2 * len(rows)
    a = np.zeros((n, q, 2))
    b = np.full((n, q), np.inf)
    clear = True
    for r, (normals, bounds) in enumerate(rows):
        clear = clear and bool(normals[0] @ start <= bounds[0])
        # step s's row on its far end p(s - k - 1) (index s - k - 2) ...
        a[: n - 1, 2 * r] = normals
        b[: n - 1, 2 * r] = bounds
        # ... and on its near end p(s - k - 2) (index s - k - 3), from the second step
        a[: n - 2, 2 * r + 1] = normals[1:]
        b[: n - 2, 2 * r + 1] = bounds[1:]
    return TubeRows(a, b, clear)


def _announcement_rows(
    start: FloatArray,
    reference: FloatArray,
    ends: FloatArray,
    j: Announcement,
    radius: float,
    dt: float,
    rho: float,
    accel: float,
) -> tuple[FloatArray, FloatArray]:
    """Robot j's row for each step [s - 1, s] (normals (N - 1, 2), bounds (N - 1,)):
    n^T x <= max(min over the step's two ends of n^T xhat_j - eps, n^T p_j - rho (s -
    k_j)) - 2 r, n the unit vector from the robot's reference at s to xhat_j(s)."""
    near, far = j.at(ends - 1), j.at(ends)
    ref = reference[: len(ends)]
    normals = _unit(far - ref, fallback=far - start)
    tube_near = np.einsum("ij,ij->i", normals, near) - _spread(ends - 1 - j.k, dt, rho, accel)
    tube_far = np.einsum("ij,ij->i", normals, far) - _spread(ends - j.k, dt, rho, accel)
    reach = normals @ j.p - rho * np.maximum(np.abs(ends - 1 - j.k), np.abs(ends - j.k))
    return normals, np.maximum(np.minimum(tube_near, tube_far), reach) - 2.0 * radius


def _spread(tau: FloatArray, dt: float, rho: float, accel: float) -> FloatArray:
    """[m] how far robot j may be from xhat_j(s), tau = s - k_j: eps(tau) after its
    announcement, and rho |tau| before it (xhat_j is p_j there: it moved at most that)."""
    return np.where(tau >= 0, tube_radius(np.maximum(tau, 0), dt, accel), -rho * tau)


def _square_rows(
    start: FloatArray,
    reference: FloatArray,
    ends: FloatArray,
    square: tuple[FloatArray, FloatArray, int],
    radius: float,
    rho: float,
) -> tuple[FloatArray, FloatArray]:
    """The rows of a robot known only by its tile (lo, hi) [m] at roster tick k_r: for
    each step, the half-plane at the square's point q nearest the reference, moved out
    2 r + rho (s - k_r) (the robot may be anywhere in its tile and move since)."""
    lo, hi, k_r = square
    ref = reference[: len(ends)]
    nearest = np.clip(ref, lo, hi)
    normals = _unit(nearest - ref, fallback=np.clip(start, lo, hi) - start)
    bounds = np.einsum("ij,ij->i", normals, nearest) - 2.0 * radius - rho * (ends - k_r)
    return normals, bounds


def _unit(v: FloatArray, fallback: FloatArray) -> FloatArray:
    """Each row of v over its length; a row of zero length takes the fallback's
    direction (or +x): the reference sits on the other robot's point."""
    v = np.array(v, dtype=float).reshape(-1, 2)
    fb = np.broadcast_to(np.asarray(fallback, dtype=float).reshape(-1, 2), v.shape)
    length = np.hypot(v[:, 0], v[:, 1])
    small = length <= 1e-12
    v[small] = fb[small]
    length = np.hypot(v[:, 0], v[:, 1])
    v[length <= 1e-12] = (1.0, 0.0)
    return v / np.hypot(v[:, 0], v[:, 1])[:, None]


def within_box(rows: TubeRows, reference: FloatArray, half: FloatArray) -> TubeRows:
    """``rows`` without those no position in the nesting box can reach: p(k) within
    ``half`` (N, 2) [m] of ``reference`` (N, 2) [m] (inf-norm) gives a^T p(k) at most
    a^T ref(k) + |a|_1 half(k), so a row with b above that never binds, and is made
    inactive (b = inf). The QP's solutions are those of the full rows; it has fewer."""
    reach = np.einsum("kqd,kd->kq", rows.a, reference)
    reach += np.einsum("kqd,kd->kq", np.abs(rows.a), np.where(np.isfinite(half), half, np.inf))
    b = np.where(reach < rows.b, np.inf, rows.b)
    return TubeRows(rows.a, b, rows.clear)


@dataclass(frozen=True)
class TubeGuard:
    """What a robot with a body keeps to in real time: the per-step ``rows``, the
    nesting box nest_lo/hi (N, 2) [m] on its QP positions p(1..N), and ``previous``
    (N, 2) [m/s], its previous plan's inputs from the plan's first step on (zero before
    any), which it follows when it cannot keep them (``why``)."""

    rows: TubeRows
    nest_lo: FloatArray
    nest_hi: FloatArray
    previous: FloatArray
    why: str = "a robot it must keep from is too near"


def scaled_from(
    p0: FloatArray,
    previous: FloatArray,
    plan: FloatArray,
    dt: float,
    guard: TubeGuard,
    region_rows: tuple[FloatArray, FloatArray],
) -> FloatArray | None:
    """The plan previous + s (plan - previous) (N, 2) [m/s] for the largest s in [0, 1]
    whose positions p(k) = P(k) + s D(k) from p0 [m] keep every constraint a^T p <= b of
    the guard (its step rows, its nesting box) and of S (``region_rows``): for each one
    with a^T D > 0, s <= (b - a^T P) / (a^T D). None when the previous plan's positions P
    already break one (by more than rounding): the robot cannot certify a new plan;
    ``previous`` itself when s = 0."""
    prev_pos = p0 + dt * np.cumsum(previous, axis=0)
    move = dt * np.cumsum(plan - previous, axis=0)
    a_k, b_k = guard.rows.a, guard.rows.b
    room = [b_k - np.einsum("kqd,kd->kq", a_k, prev_pos)]
    push = [np.einsum("kqd,kd->kq", a_k, move)]
    room += [prev_pos - guard.nest_lo, guard.nest_hi - prev_pos]
    push += [-move, move]
    a_s, b_s = region_rows
    room.append(b_s[None, :] - prev_pos @ a_s.T)
    push.append(move @ a_s.T)
    s = 1.0
    for r, d in zip(room, push, strict=True):
        finite = np.isfinite(r)
        if np.any(r[finite] < -_SLACK):
            return None
        binding = finite & (d > 0)
        if np.any(binding):
            s = min(s, float(np.min(np.maximum(r[binding], 0.0) / d[binding])))
    return previous if s <= 0.0 else previous + s * (plan - previous)


#: [m] how far the previous plan may break a constraint and still be followed as nested
_SLACK = 1e-12
