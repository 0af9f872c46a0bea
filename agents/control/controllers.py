"""Controllers as step functions: own state + neighbours' latest messages -> a plan.

The same code runs in the in-process runner and in a networked agent. A controller
object holds only what must persist for one robot between steps (its set-up QP solver).

- ``drhcc``: Problem 2 with every constraint, solved with PIQP (docs/algorithm.md section 4);
  Algorithm 1 initialisation (first step: kappa = inf, all estimated controls zero);
  fallback to the estimated control uhat_i when the QP is infeasible or fails.
- ``lqr``: the same per-robot problem with no constraint, in closed form (section 6).
- ``lloyd``: u = -k_p (p - C), scaled down to |u|_inf <= u_max (section 6).
- ``crhcc`` is centralised: see ``agents.control.centralised``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from agents.arrays import FloatArray
from agents.control.bodies import Guard, buffered_rows, scaled_into
from agents.control.params import ControllerParams
from agents.control.problem import LocalProblem, rollout, shift_and_pad
from agents.control.qp import QPSolver
from agents.control.tube import TubeGuard, scaled_from
from agents.geometry.region import ConvexRegion


@dataclass(frozen=True)
class RobotView:
    """What a robot knows of one robot (itself or a neighbour) at update t_k.

    position p(t_k) [m], centroid C [m], plan: that robot's previous optimal plan (N,2)
    [m/s] (None before its first plan).
    """

    id: int
    position: FloatArray
    centroid: FloatArray
    plan: FloatArray | None


@dataclass(frozen=True)
class StepResult:
    """plan (N,2) [m/s]: apply plan[:m]; cost H_i* (None if the controller has none)."""

    plan: FloatArray
    fallback: bool
    status: str
    cost: float | None
    timings: dict[str, float] = field(default_factory=dict)  # [s] per phase


def saturate(u: FloatArray, u_max: float) -> FloatArray:
    """Scale each input (rows) so |u|_inf <= u_max, keeping its direction."""
    peak = np.max(np.abs(u), axis=-1, keepdims=True)
    return u * np.minimum(1.0, u_max / np.maximum(peak, 1e-300))


def build_local_problem(
    params: ControllerParams,
    region: ConvexRegion,
    own: RobotView,
    neighbours: Sequence[RobotView],
    *,
    constrained: bool = True,
    guard: Guard | TubeGuard | None = None,
) -> LocalProblem:
    """Problem 2's data for robot ``own`` (B5: estimated trajectories by shift-and-pad).

    On the first step (own.plan is None) Algorithm 1 applies: every estimated control is
    zero and the compatibility constraint is dropped (kappa = inf).
    """
    n, m = params.horizon, params.update_every
    first = own.plan is None
    if neighbours:
        # rollout of each neighbour's shift_and_pad (zeros on the first step), all at once
        controls = np.zeros((len(neighbours), n, 2))
        if not first:
            plans = [nb.plan for nb in neighbours]
            stacked = _stacked(plans)
            if stacked is not None:
                rest = stacked[:, m:n]
                controls[:, : rest.shape[1]] = rest
            else:
                for j, plan in enumerate(plans):
                    if plan is not None:
                        rest = np.asarray(plan, dtype=float)[m:n]
                        controls[j, : len(rest)] = rest
        starts = np.array([nb.position for nb in neighbours], dtype=float).reshape(-1, 1, 2)
        traj = starts + params.dt * controls.cumsum(axis=1)
        offsets = np.array([nb.centroid for nb in neighbours], dtype=float) - own.centroid
    else:
        traj = np.zeros((0, n, 2))
        offsets = np.zeros((0, 2))
    tube = guard if isinstance(guard, TubeGuard) and constrained else None
    lockstep_guard = guard if isinstance(guard, Guard) else None
    safe = None
    if constrained and tube is None:
        safe = _safe_rows(params, own, neighbours, lockstep_guard)
    compat_lo = compat_hi = None
    delta = params.delta
    if constrained and not first and math.isfinite(delta):
        own_est = rollout(own.position, shift_and_pad(own.plan, m, n), params.dt)
        compat_lo, compat_hi = own_est - delta, own_est + delta
    return LocalProblem(
        p0=np.asarray(own.position, dtype=float),
        centroid=np.asarray(own.centroid, dtype=float),
        neighbour_traj=traj,
        offsets=offsets,
        xi=params.xi,
        eta=params.eta,
        sigma=params.sigma,
        dt=params.dt,
        u_max=params.u_max if constrained else math.inf,
        region=region,
        compat_lo=compat_lo,
        compat_hi=compat_hi,
        terminal_half_width=params.terminal_half_width if constrained else math.inf,
        safe=safe,
        step_rows=(tube.rows.a, tube.rows.b) if tube is not None else None,
        nest_lo=tube.nest_lo if tube is not None else None,
        nest_hi=tube.nest_hi if tube is not None else None,
    )


def _stacked(plans: list[FloatArray | None]) -> FloatArray | None:
    """The plans as one (k, L, 2) array if every one is there and of one shape, else None."""
    if any(p is None for p in plans):
        return None
    try:
        out = np.array(plans, dtype=float)
    except ValueError:  # plans of different lengths
        return None
    return out if out.ndim == 3 and out.shape[2] == 2 else None


class Controller:
    """One robot's controller; ``step`` is B5-B7 of the paper's Table I."""

    def __init__(self, params: ControllerParams, region: ConvexRegion) -> None:
        self.params = params
        self.region = region

    def step(
        self,
        own: RobotView,
        neighbours: Sequence[RobotView],
        guard: Guard | TubeGuard | None = None,
    ) -> StepResult:
        """B5-B7 for ``own``; ``guard``: with bodies over the network, the rows it keeps
        to instead of its neighbours' buffered rows (``agents.control.bodies.Guard``)."""
        raise NotImplementedError

    def _kept_safe(
        self,
        own: RobotView,
        neighbours: Sequence[RobotView],
        plan: FloatArray,
        guard: Guard | TubeGuard | None = None,
        rows: tuple[FloatArray, FloatArray] | None = None,
    ) -> FloatArray:
        """``plan`` (N,2) [m/s] with bodies (``params.buffered``; else the plan as it is):
        each input saturated into the box |u|_inf <= u_max (a body's move per update must
        be bounded: the rows over the network count on it), then scaled down so that every
        position it predicts stays in S and in the robot's buffered cell, or the
        ``guard``'s rows; zero if the guard holds it still. DRHCC's QP solution passes
        through here too: PIQP meets a row to its feasibility tolerance (1e-9), and a
        row broken by that much puts two bodies 1e-10 m inside 2 r, a collision the
        simulator would count; scaled, the rows hold to rounding."""
        if not self.params.buffered:
            return plan
        if isinstance(guard, TubeGuard):
            return self._nested(own, plan, guard)
        if guard is not None and not guard.clear:
            return np.zeros_like(plan)
        p0 = np.asarray(own.position, dtype=float)
        if rows is None:  # DRHCC hands in its problem's own
            rows = _safe_rows(self.params, own, neighbours, guard)
        assert rows is not None  # buffered
        in_s = (np.vstack([rows[0], self.region.A]), np.concatenate([rows[1], self.region.b]))
        return scaled_into(p0, saturate(plan, self.params.u_max), self.params.dt, in_s)

    def _nested(self, own: RobotView, plan: FloatArray, guard: TubeGuard) -> FloatArray:
        """In real time: ``plan`` saturated into the box, then moved from the previous
        plan towards it as far as the guard's rows, its nesting box and S allow
        (``agents.control.tube.scaled_from``); the previous plan itself when the robot
        cannot certify a new one."""
        if not guard.rows.clear:
            return guard.previous
        p0 = np.asarray(own.position, dtype=float)
        boxed = saturate(plan, self.params.u_max)
        region_rows = (self.region.A, self.region.b)
        kept = scaled_from(p0, guard.previous, boxed, self.params.dt, guard, region_rows)
        return guard.previous if kept is None else kept


def _followed(guard: Guard | TubeGuard | None, plan: FloatArray) -> bool:
    """Whether a real-time plan is the previous one, followed: no new plan could be
    certified."""
    return isinstance(guard, TubeGuard) and plan is guard.previous


def _safe_rows(
    params: ControllerParams,
    own: RobotView,
    neighbours: Sequence[RobotView],
    guard: Guard | None,
) -> tuple[FloatArray, FloatArray] | None:
    """The rows every predicted position of ``own`` keeps to: its buffered cell among
    ``neighbours``, or the ``guard``'s rows when it has one (None: no bodies)."""
    if not params.buffered:
        return None
    if guard is not None:
        return guard.rows
    p0 = np.asarray(own.position, dtype=float)
    others = np.array([nb.position for nb in neighbours], dtype=float).reshape(-1, 2)
    return buffered_rows(p0, others, params.radius)


class DRHCC(Controller):
    """Distributed RHC: Problem 2 with input, region, compatibility and terminal constraints."""

    def __init__(self, params: ControllerParams, region: ConvexRegion) -> None:
        super().__init__(params, region)
        self.solver = QPSolver(params.qp_form)

    def step(
        self,
        own: RobotView,
        neighbours: Sequence[RobotView],
        guard: Guard | TubeGuard | None = None,
    ) -> StepResult:
        if isinstance(guard, TubeGuard) and not guard.rows.clear:
            return StepResult(guard.previous, True, f"follow: {guard.why}", None)
        if isinstance(guard, Guard) and not guard.clear:  # e.g. too near an unheard robot
            plan = np.zeros((self.params.horizon, 2))
            return StepResult(plan, True, f"hold: {guard.why}", None)
        t0 = time.perf_counter()
        problem = build_local_problem(self.params, self.region, own, neighbours, guard=guard)
        data = problem.staged() if self.params.qp_form == "sparse" else problem.condensed()
        t1 = time.perf_counter()
        result = self.solver.solve(data)
        t2 = time.perf_counter()
        timings = {"qp_build": t1 - t0, "qp_solve": t2 - t1}
        n = self.params.horizon
        if result.x is None and (problem.safe is not None or problem.step_rows is not None):
            return self._safe_stop(problem, own, neighbours, guard, result.status, timings)
        if result.x is None:
            # the estimated control keeps compatibility and (if the last plan did) S
            plan = shift_and_pad(own.plan, self.params.update_every, n)
            return StepResult(plan, True, result.status, problem.cost(plan), timings)
        solved = result.x[: 2 * n].reshape(n, 2).copy()
        plan = self._kept_safe(own, neighbours, solved, guard, problem.safe)
        if _followed(guard, plan):
            return StepResult(plan, True, f"follow: {result.status}", problem.cost(plan), timings)
        return StepResult(plan, False, result.status, problem.cost(plan), timings)

    def _safe_stop(
        self,
        problem: LocalProblem,
        own: RobotView,
        neighbours: Sequence[RobotView],
        guard: Guard | TubeGuard | None,
        status: str,
        timings: dict[str, float],
    ) -> StepResult:
        """Problem 2 with the buffered cell failed (``status``): the compatibility and
        terminal constraints give way, never the cell. The problem without them is
        feasible (u = 0 is a point of it), so it is solved instead (``safe_stop``); should
        that fail too, the robot holds still (``hold``). The estimated control of an
        unsafe run is no fallback here: it may leave the cell. In real time (a
        ``TubeGuard``) the nesting box stays, and the last resort is the previous plan,
        followed (``follow``): holding still would leave what it announced."""
        t0 = time.perf_counter()
        gateless = problem.without_gates()
        data = gateless.staged() if self.params.qp_form == "sparse" else gateless.condensed()
        result = self.solver.solve(data)
        timings["qp_solve"] += time.perf_counter() - t0
        n = self.params.horizon
        if result.x is None and isinstance(guard, TubeGuard):
            plan = guard.previous
            return StepResult(plan, True, f"follow: {status}", problem.cost(plan), timings)
        if result.x is None:
            plan = np.zeros((n, 2))
            return StepResult(plan, True, f"hold: {status}", problem.cost(plan), timings)
        solved = result.x[: 2 * n].reshape(n, 2).copy()
        plan = self._kept_safe(own, neighbours, solved, guard, problem.safe)
        status = f"follow: {status}" if _followed(guard, plan) else f"safe_stop: {status}"
        return StepResult(plan, True, status, problem.cost(plan), timings)


class LQR(Controller):
    """The same per-robot problem, unconstrained, in closed form (a linear feedback)."""

    def step(
        self,
        own: RobotView,
        neighbours: Sequence[RobotView],
        guard: Guard | TubeGuard | None = None,
    ) -> StepResult:
        t0 = time.perf_counter()
        problem = build_local_problem(self.params, self.region, own, neighbours, constrained=False)
        plan = self._kept_safe(own, neighbours, problem.unconstrained(), guard)
        status = "follow: closed_form" if _followed(guard, plan) else "closed_form"
        return StepResult(
            plan,
            _followed(guard, plan),
            status,
            problem.cost(plan),
            {"qp_solve": time.perf_counter() - t0},
        )


class Lloyd(Controller):
    """Cortes' gradient law u = -k_p (p - C), saturated at u_max; the plan repeats it."""

    def step(
        self,
        own: RobotView,
        neighbours: Sequence[RobotView],
        guard: Guard | TubeGuard | None = None,
    ) -> StepResult:
        u = saturate(-self.params.lloyd_gain * (own.position - own.centroid), self.params.u_max)
        plan = self._kept_safe(own, neighbours, np.tile(u, (self.params.horizon, 1)), guard)
        followed = _followed(guard, plan)
        return StepResult(plan, followed, "follow: gradient" if followed else "gradient", None)


def make_controller(params: ControllerParams, region: ConvexRegion) -> Controller:
    """The per-robot controller for params.kind (crhcc has none: it is centralised)."""
    kinds: dict[str, type[Controller]] = {"drhcc": DRHCC, "lqr": LQR, "lloyd": Lloyd}
    if params.kind not in kinds:
        raise ValueError(
            f"controller {params.kind!r} has no per-robot step (known: {', '.join(kinds)}); "
            "crhcc is solved centrally by agents.control.centralised"
        )
    return kinds[params.kind](params, region)
