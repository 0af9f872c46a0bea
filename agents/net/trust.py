"""What a well-formed message may claim: the plausibility rules and their drop reasons.

``protocol.decode`` makes sure a payload is well formed; that does not make it true. In
insecure mode any client that reaches the router can publish well-formed messages on
any key, with the id in the payload matching the key. So whoever knows better checks:
the simulator owns the true positions and cells (``sim/world/truth.py``); an agent knows the
simulator's identity (its liveliness token, named in the scenario) and the world of each
step. A message that fails a check is dropped and counted under its reason, as a
malformed one is (docs/reliability.md, "What is checked against what is known").
``REASONS`` lists these reasons, in this one place (the decode's own are in
``protocol.py``).
"""

from __future__ import annotations

import math
from collections.abc import Collection
from itertools import chain
from typing import Any

from agents.arrays import Point
from agents.control.params import ControllerParams
from agents.geometry.region import ConvexRegion
from agents.net.protocol import ProtocolError

WRONG_STEP = "wrong_step"
NOT_MEMBER = "not_member"
WRONG_POSITION = "wrong_position"
WRONG_CENTROID = "wrong_centroid"
INFEASIBLE_PLAN = "infeasible_plan"
FORGED_CONTROL = "forged_control"
WRONG_TOKEN = "wrong_token"
NOT_THE_SIM = "not_the_sim"
WRONG_SENDER = "wrong_sender"

#: every reason a plausibility check drops a message for, and what it means
REASONS: dict[str, str] = {
    WRONG_STEP: "a step k not posed yet (from the future), or older than the staleness "
    "rule uses (k < newest - stale_limit)",
    NOT_MEMBER: "the sender is not in the world of that step",
    WRONG_POSITION: "not the robot's true position of that step (simulator), or not in "
    "the tile the step's world names for the robot (agents)",
    WRONG_CENTROID: "a centroid, mass or cost no cell can have: outside S, a negative "
    "mass or cost, a mass above S's, a cost above 1/2 R^2 M; or, claimed exact, not in "
    "the robot's true cell or not with the simulator's neighbours",
    INFEASIBLE_PLAN: "a plan of the wrong length, with an input beyond the bound the "
    "controller obeys, or with a negative or overflowing cost",
    FORGED_CONTROL: "a sim/control not from the simulator this agent joined (its token "
    "not seen, not the scenario's), or of an implausible step",
    WRONG_TOKEN: "a robot's liveliness token from a second holder while its first is "
    "alive, or a bye naming another holder than the robot's token",
    NOT_THE_SIM: "a sample on a key only the simulator publishes (poses, world, metrics, "
    "faults, scenario, fault replies) from another session; at an agent, a pose, world "
    "or link-fault table that does not name the scenario's simulator",
    WRONG_SENDER: "an entry of a batch for a robot whose token another process holds "
    "than the robot the batch's key names (a process batches only the robots it hosts; "
    "a robot or key robot whose token has not been seen yet passes)",
}

#: [1/m * diam(S)] how far a point may lie outside S, a centroid outside its cell (the
#: integration's centroid accuracy), and still be plausible
CENTROID_TOL = 1e-6
#: relative slack on a cell's mass against S's (two integrations, each to 1e-6 of its mass)
MASS_TOL = 1e-3
#: relative slack on the input bound: a QP solution meets its box to the solver's tolerance
INPUT_TOL = 1e-6
#: a plan's cost H_i* at most: n such costs still add up to a finite H*
MAX_PLAN_COST = 1e300
#: the controllers whose plans obey the input box |u|_inf <= u_max
BOXED = ("drhcc", "lloyd")


def refuse(reason: str, detail: str) -> ProtocolError:
    """The error a failed check raises: dropped and counted under ``reason``."""
    return ProtocolError(reason, detail)


def newest_plan_step(k: int, realtime: bool) -> int:
    """The newest step a plan riding on a position of step k may be of: in lockstep the
    previous one (a robot publishes its position before it plans), in real time k itself
    (a robot publishes its position with the plan it just made from that pose)."""
    return k if realtime else k - 1


def input_bound(params: ControllerParams, region: ConvexRegion) -> float:
    """[m/s] the largest |u|_inf a plan may hold: u_max for the controllers that obey the
    input box (drhcc, lloyd), and for every controller of robots with bodies (the bodies'
    proof counts on no robot moving more than sqrt(2) u_max dt in a step: lqr's plans
    are saturated into the box then); lqr without bodies has none, so diam(S) / dt: no
    plan may carry a robot across S within one dt step."""
    if params.kind in BOXED or params.buffered:
        return params.u_max * (1.0 + INPUT_TOL)
    return region.diameter / params.dt


def step_reach(params: ControllerParams, region: ConvexRegion) -> float:
    """[m] rho = sqrt(2) b dt, the farthest a plan the world takes moves a robot in one
    step of dt (b = ``input_bound``, per axis)."""
    return math.sqrt(2.0) * input_bound(params, region) * params.dt


def check_plan(u: list[list[float]], horizon: int, bound: float, cost: float | None = None) -> None:
    """``infeasible_plan`` for a plan u (N,2) [m/s] (a checked message's list of points)
    with N != horizon, an input with |u|_inf > bound [m/s], or a cost H_i* (a sum of
    squares) below 0 or above MAX_PLAN_COST."""
    if len(u) != horizon:
        raise refuse(INFEASIBLE_PLAN, f"{len(u)} inputs, the horizon is {horizon}")
    if u and max(map(abs, chain.from_iterable(u))) > bound:
        raise refuse(INFEASIBLE_PLAN, f"an input beyond {bound:g} m/s")
    if cost is not None and not 0.0 <= cost <= MAX_PLAN_COST:
        raise refuse(INFEASIBLE_PLAN, f"cost {cost:g}")


def check_centroid_point(c: Point, region: ConvexRegion, position: Point | None = None) -> None:
    """``wrong_centroid`` unless the centroid c [m] is a point of S, up to CENTROID_TOL
    diam(S), or the robot's own ``position`` [m] (if known): the centroid of a flat or
    empty cell, which a robot outside S may have."""
    tol = CENTROID_TOL * region.diameter
    cx, cy = float(c[0]), float(c[1])
    if position is not None and math.hypot(cx - position[0], cy - position[1]) <= tol:
        return
    outside = region.outside(cx, cy)
    if outside > tol:
        raise refuse(WRONG_CENTROID, f"centroid {outside:.3g} m outside S")


def check_mass_cost(
    mass: float, cost: float, position: Point, region: ConvexRegion, total_mass: float
) -> None:
    """``wrong_centroid`` unless 0 <= M_i <= M(S) and 0 <= J_i <= 1/2 R^2 M_i, with R [m]
    the farthest a point of S lies from the robot's position: what any cell of S has."""
    if not 0.0 <= mass <= total_mass * (1.0 + MASS_TOL):
        raise refuse(WRONG_CENTROID, f"mass {mass:g} (S has {total_mass:g})")
    px, py = float(position[0]), float(position[1])
    far2 = max((x - px) ** 2 + (y - py) ** 2 for x, y in region.vertex_list)
    if not 0.0 <= cost <= 0.5 * far2 * mass * (1.0 + MASS_TOL):
        raise refuse(WRONG_CENTROID, f"cost {cost:g} for mass {mass:g}")


def check_pose(p: Point, region: ConvexRegion) -> None:
    """``wrong_position`` for a pose p [m] farther than diam(S) outside S: the simulator
    keeps its robots in S up to one step's move, never that far."""
    outside = region.outside(float(p[0]), float(p[1]))
    if outside > region.diameter:
        raise refuse(WRONG_POSITION, f"a pose {outside:.3g} m outside S")


def check_control(
    msg: dict[str, Any], sim: str | None, seen: Collection[str], newest: int, stale_limit: int
) -> None:
    """``forged_control`` unless a decoded ``sim/control`` names the simulator this agent
    joined (``sim``: the nonce of the scenario it fetched, ``<pid>-<nonce>-<host>``) and
    whose token ``alive/sim/<sim>`` it has seen (``seen``), and its step k is plausible:
    within [newest - stale_limit, newest + 1] of the newest step the agent has heard of
    (any k >= 0 before it heard one). Blind forgery only: the nonce is readable by anyone
    who can read the tokens (docs/reliability.md)."""
    said = msg.get("sim")
    if sim is None or said != sim or said not in seen:
        raise refuse(FORGED_CONTROL, f"from {said!r}, the simulator is {sim!r}")
    k = msg["k"]
    lo, hi = (newest - stale_limit, newest + 1) if newest >= 0 else (0, math.inf)
    if not lo <= k <= hi:
        raise refuse(FORGED_CONTROL, f"step {k}, the newest is {newest}")


class TokenHolders:
    """Who holds each robot's liveliness token (``alive/<id>/<pid>-<nonce>-<host>``).

    The first holder a robot's token is seen with is its process; while that token is
    alive, a second holder's token for the same robot is a lie (``wrong_token``) and
    its coming and going changes nothing. Once the holder's token is gone, the next
    holder is taken (a robot's process restarted, or a robot back after a cut).
    """

    def __init__(self) -> None:
        self.holder: dict[int, str] = {}  # robot -> holder of its alive token
        self.last: dict[int, str] = {}  # robot -> its latest holder, alive or not
        self.changes = 0  # robots whose token came with a new holder, so far

    def alive(self, rid: int, holder: str) -> None:
        """rid's token appeared with holder; ProtocolError(wrong_token) if rid's token
        is alive with another holder."""
        current = self.holder.get(rid)
        if current is not None and current != holder:
            raise refuse(WRONG_TOKEN, f"robot {rid}: held by {current!r}, not {holder!r}")
        self.changes += current != holder
        self.holder[rid] = self.last[rid] = holder

    def gone(self, rid: int, holder: str) -> bool:
        """rid's token with holder vanished: True if that was rid's own (it is gone)."""
        if self.holder.get(rid) != holder:
            return False
        del self.holder[rid]
        return True

    def check_batch(self, key_id: int, rid: int) -> None:
        """ProtocolError(wrong_sender) if robot rid, an entry of a batch published under
        robot key_id's key, has been held by another process than key_id (their latest
        token holders differ). A robot whose token has not been seen here yet passes: a
        process's tokens and its first batch race each other to a far agent, and what
        the entry says is still checked (the world's members and tiles, the truth)."""
        holder, own = self.last.get(key_id), self.last.get(rid)
        if rid != key_id and holder is not None and own is not None and own != holder:
            raise refuse(WRONG_SENDER, f"robot {rid} in a batch of robot {key_id}'s")

    def check_process(self, key_id: int, process: str) -> None:
        """ProtocolError(wrong_sender) if a sample under a process's key
        (``protocol.process_key``) names another process than robot key_id's latest
        token holder: it would reach the processes that listen to that one. A robot
        whose token has not been seen yet passes, as in ``check_batch``."""
        holder = self.last.get(key_id)
        if holder is not None and holder != process:
            raise refuse(WRONG_SENDER, f"robot {key_id} under process {process!r}'s key")

    def check_bye(self, rid: int, holder: str) -> None:
        """ProtocolError(wrong_token) unless a ``bye`` names rid's latest token holder."""
        if self.last.get(rid) != holder:
            raise refuse(WRONG_TOKEN, f"bye of robot {rid} from {holder!r}")
